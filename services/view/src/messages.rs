//! Pure conversions from the testbed's records to Foxglove's well-known messages and to the
//! JSON records of the time series. Nothing here logs or does I/O.
//!
//! Frames: `body` is the filter's world (the body frame); `camera_estimate` and
//! `camera_truth` are the camera as estimated and as the stage reports it (OpenCV axes: x
//! right, y down, z forward); `rig` is the rail's frame, turned against the body by the
//! turntable.

use foxglove::messages::{
    points_annotation, Color, FrameTransform, ImageAnnotations, Point2, PointsAnnotation, Pose,
    PoseInFrame, Quaternion, RawImage, SceneEntity, SceneUpdate, SpherePrimitive, Timestamp,
    Vector3 as FgVector3,
};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::Serialize;
use testbed_estimator::record::{RunRow, Stamps};
use testbed_scene::geometry::Pose as ScenePose;

pub const BODY: &str = "body";
pub const CAMERA_ESTIMATE: &str = "camera_estimate";
pub const CAMERA_TRUTH: &str = "camera_truth";
pub const RIG: &str = "rig";

/// A CLOCK_MONOTONIC stamp as a Foxglove timestamp: every message of a frame carries its
/// capture stamp, live and in a recording alike.
pub fn stamp(ns: u64) -> Timestamp {
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

pub fn point(v: &Vector3<f64>) -> FgVector3 {
    FgVector3 { x: v.x, y: v.y, z: v.z }
}

pub fn quaternion(q: &UnitQuaternion<f64>) -> Quaternion {
    Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }
}

/// A testbed pose (`q` maps body to camera) as the camera frame's pose in the body frame.
pub fn camera_in_body(p: &ScenePose) -> Pose {
    Pose { position: Some(point(&p.p)), orientation: Some(quaternion(&p.q.inverse())) }
}

pub fn camera_transform(p: &ScenePose, child: &str, t: Timestamp) -> FrameTransform {
    let pose = camera_in_body(p);
    FrameTransform {
        timestamp: Some(t),
        parent_frame_id: BODY.into(),
        child_frame_id: child.into(),
        translation: pose.position,
        rotation: pose.orientation,
    }
}

pub fn pose_in_body(p: &ScenePose, t: Timestamp) -> PoseInFrame {
    PoseInFrame { timestamp: Some(t), frame_id: BODY.into(), pose: Some(camera_in_body(p)) }
}

/// The 3-sigma ellipsoid of a position covariance centred at `at`: a sphere primitive
/// scaled along the principal axes (its `size` is the diameter along each).
pub fn covariance_ellipsoid(
    at: &Vector3<f64>,
    cov: &Matrix3<f64>,
    t: Timestamp,
) -> Option<SceneEntity> {
    let eig = cov.symmetric_eigen();
    let mut axes = eig.eigenvectors;
    if axes.determinant() < 0.0 {
        axes.set_column(2, &-axes.column(2));
    }
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(axes));
    let size = eig.eigenvalues.map(|l| 6.0 * l.max(0.0).sqrt());
    size.iter().all(|s| s.is_finite()).then(|| SceneEntity {
        timestamp: Some(t),
        frame_id: BODY.into(),
        id: "position_3sigma".into(),
        spheres: vec![SpherePrimitive {
            pose: Some(Pose { position: Some(point(at)), orientation: Some(quaternion(&q)) }),
            size: Some(point(&size)),
            color: Some(rgba(0.3, 0.6, 1.0, 0.5)),
        }],
        ..Default::default()
    })
}

pub fn scene(entities: Vec<SceneEntity>) -> SceneUpdate {
    SceneUpdate { deletions: vec![], entities }
}

pub fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

/// A Mono8 frame averaged over `k` x `k` blocks (k = 1: as it is). The edge rows and columns
/// that do not fill a block are left out.
pub fn downsampled(pixels: &[u8], width: usize, height: usize, k: usize, t: Timestamp) -> RawImage {
    let k = k.max(1);
    let (w, h) = (width / k, height / k);
    let mut data = Vec::with_capacity(w * h);
    let mut row = vec![0u32; w];
    for by in 0..h {
        row.iter_mut().for_each(|s| *s = 0);
        for y in by * k..(by + 1) * k {
            let line = &pixels[y * width..y * width + w * k];
            for (s, block) in row.iter_mut().zip(line.chunks_exact(k)) {
                *s += block.iter().map(|&p| p as u32).sum::<u32>();
            }
        }
        let n = (k * k) as u32;
        data.extend(row.iter().map(|s| ((s + n / 2) / n) as u8));
    }
    RawImage {
        timestamp: Some(t),
        frame_id: "camera".into(),
        width: w as u32,
        height: h as u32,
        encoding: "mono8".into(),
        step: w as u32,
        data: data.into(),
    }
}

/// How a landmark fared on a frame, as the annotations colour it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fate {
    /// Observed and used by the update.
    Accepted,
    /// Observed and left out by the gate.
    Gated,
    /// Predicted in view, not observed, and lit.
    Missed,
    /// Predicted in view, not observed, and in the light's shadow.
    Shadowed,
}

impl Fate {
    pub const ALL: [Fate; 4] = [Fate::Accepted, Fate::Gated, Fate::Missed, Fate::Shadowed];

    pub fn color(self) -> Color {
        match self {
            Fate::Accepted => rgba(0.2, 0.9, 0.2, 1.0),
            Fate::Gated => rgba(1.0, 0.2, 0.2, 1.0),
            Fate::Missed => rgba(1.0, 0.85, 0.1, 1.0),
            Fate::Shadowed => rgba(0.6, 0.4, 1.0, 1.0),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Fate::Accepted => "accepted",
            Fate::Gated => "gated",
            Fate::Missed => "missed",
            Fate::Shadowed => "shadowed",
        }
    }
}

/// One landmark to draw: where it was seen (or, missed, predicted) and where the prior put it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Drawn {
    pub fate: Fate,
    pub pixel: [f64; 2],
    pub predicted: Option<[f64; 2]>,
}

/// The colour of the prior's predictions (small dots beside each observed landmark).
pub fn predicted_color() -> Color {
    rgba(0.2, 0.8, 1.0, 1.0)
}

/// A full-resolution pixel (the testbed's convention: (0, 0) the centre of the top-left pixel)
/// on an image downsampled by `k`, in the same convention.
pub fn scaled(p: [f64; 2], k: usize) -> Point2 {
    let k = k.max(1) as f64;
    Point2 { x: (p[0] + 0.5) / k - 0.5, y: (p[1] + 0.5) / k - 0.5 }
}

/// One points annotation per fate (in [`Fate::ALL`]'s order, empty ones too, so a panel's
/// legend is stable), then the predictions; pixels scaled to an image downsampled by `k`.
pub fn annotations(drawn: &[Drawn], k: usize, t: Timestamp) -> ImageAnnotations {
    let points = |pts: Vec<Point2>, color: Color, size: f64| PointsAnnotation {
        timestamp: Some(t),
        r#type: points_annotation::Type::Points as i32,
        points: pts,
        outline_color: Some(color),
        fill_color: Some(color),
        thickness: size,
        ..Default::default()
    };
    let mut out: Vec<PointsAnnotation> = Fate::ALL
        .iter()
        .map(|&f| {
            let pts = drawn.iter().filter(|d| d.fate == f).map(|d| scaled(d.pixel, k)).collect();
            points(pts, f.color(), 5.0)
        })
        .collect();
    let predicted = drawn
        .iter()
        .filter(|d| matches!(d.fate, Fate::Accepted | Fate::Gated))
        .filter_map(|d| d.predicted.map(|p| scaled(p, k)))
        .collect();
    out.push(points(predicted, predicted_color(), 2.0));
    ImageAnnotations { timestamp: Some(t), points: out, ..Default::default() }
}

/// Per-stage latency of a frame (us), from its stamps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Latency {
    pub capture_to_publish_us: f64,
    pub frames_transport_us: f64,
    pub detect_us: f64,
    pub observations_transport_us: f64,
    pub estimate_us: f64,
    pub capture_to_estimate_us: f64,
}

impl Latency {
    pub fn of(s: &Stamps) -> Self {
        let [a, b, c, d, e, f] = s.spans().map(|ns| ns as f64 * 1e-3);
        Latency {
            capture_to_publish_us: a,
            frames_transport_us: b,
            detect_us: c,
            observations_transport_us: d,
            estimate_us: e,
            capture_to_estimate_us: f,
        }
    }
}

/// A frame's figures for the time series: error against the filter's own 3 sigma, NIS,
/// landmark counts and latency. Errors are estimate minus truth, in the body frame.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FrameFigures {
    pub frame_seq: u64,
    pub station: u32,
    pub attempt: u32,
    pub range_m: f64,
    pub position_error_mm: f64,
    /// 3 sqrt(trace P_position).
    pub position_3sigma_mm: f64,
    pub error_x_mm: f64,
    pub error_y_mm: f64,
    pub error_z_mm: f64,
    pub sigma3_x_mm: f64,
    pub sigma3_y_mm: f64,
    pub sigma3_z_mm: f64,
    pub attitude_error_deg: f64,
    /// 3 sqrt(trace P_attitude).
    pub attitude_3sigma_deg: f64,
    pub nis: f64,
    pub nis_dof: u32,
    pub n_obs: u32,
    pub n_accepted: u32,
    pub n_gated: u32,
    pub starvation: u32,
    pub coasted: u32,
    pub lit_in_view: u32,
    pub shadowed_in_view: u32,
    pub latency: Latency,
}

impl FrameFigures {
    pub fn of(r: &RunRow) -> Self {
        let (est, truth) = (r.estimate(), r.truth());
        let e = (est.p - truth.p) * 1e3;
        let att = (truth.q * est.q.inverse()).angle().to_degrees();
        let s3 = |s: f64| 3.0 * s * 1e3;
        let tr_p = r.sig_px.powi(2) + r.sig_py.powi(2) + r.sig_pz.powi(2);
        let tr_th = r.sig_thx.powi(2) + r.sig_thy.powi(2) + r.sig_thz.powi(2);
        FrameFigures {
            frame_seq: r.frame_seq,
            station: r.station,
            attempt: r.attempt,
            range_m: r.range_m,
            position_error_mm: e.norm(),
            position_3sigma_mm: s3(tr_p.sqrt()),
            error_x_mm: e.x,
            error_y_mm: e.y,
            error_z_mm: e.z,
            sigma3_x_mm: s3(r.sig_px),
            sigma3_y_mm: s3(r.sig_py),
            sigma3_z_mm: s3(r.sig_pz),
            attitude_error_deg: att,
            attitude_3sigma_deg: 3.0 * tr_th.sqrt().to_degrees(),
            nis: r.nis,
            nis_dof: r.nis_dof,
            n_obs: r.n_obs,
            n_accepted: r.n_accepted,
            n_gated: r.n_gated,
            starvation: r.starvation,
            coasted: r.coasted,
            lit_in_view: r.lit_in_view,
            shadowed_in_view: r.shadowed_in_view,
            latency: Latency::of(&r.stamps()),
        }
    }
}

/// The stage and the sweep's progress, for the state panel.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StageFigures {
    pub station: u32,
    pub rail_m: f64,
    pub turntable_deg: f64,
    pub light_level: f64,
    pub light_arm_deg: f64,
    pub light_elevation_deg: f64,
    pub homed: bool,
    pub settled: bool,
    pub enabled: bool,
    /// Stations of the sweep begun so far, of `stations_total`.
    pub stations_begun: u32,
    pub stations_total: u32,
    pub estimates: u64,
}

/// A JSON schema naming every field of `sample` with its JSON type, so that Foxglove's plot
/// and state panels offer each (derived from the value, never written twice).
pub fn json_schema(title: &str, sample: &impl Serialize) -> Vec<u8> {
    fn of(v: &serde_json::Value) -> serde_json::Value {
        use serde_json::{json, Value};
        match v {
            Value::Object(m) => json!({
                "type": "object",
                "properties": m.iter().map(|(k, v)| (k.clone(), of(v))).collect::<serde_json::Map<_, _>>(),
            }),
            Value::Bool(_) => json!({ "type": "boolean" }),
            Value::Number(_) => json!({ "type": "number" }),
            Value::String(_) => json!({ "type": "string" }),
            _ => json!({}),
        }
    }
    let mut s = of(&serde_json::to_value(sample).unwrap_or_default());
    if let Some(m) = s.as_object_mut() {
        m.insert("title".into(), title.into());
    }
    s.to_string().into_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_camera_pose_becomes_the_camera_frame_in_the_body_frame() {
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let p = ScenePose::new(Vector3::new(0.4, -0.1, 0.05), q);
        let pose = camera_in_body(&p);
        let o = pose.orientation.unwrap();
        let r = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(o.w, o.x, o.y, o.z));
        // The camera's optical axis (z), carried into the body frame, is R^T z.
        let z_body = r * Vector3::z();
        assert!((z_body - q.inverse() * Vector3::z()).norm() < 1e-12);
        // A body point expressed in the camera frame through the transform equals to_camera.
        let x = Vector3::new(0.01, 0.02, -0.03);
        let pos = pose.position.unwrap();
        let x_cam = r.inverse() * (x - Vector3::new(pos.x, pos.y, pos.z));
        assert!((x_cam - p.to_camera(&x)).norm() < 1e-12);
    }

    #[test]
    fn the_ellipsoid_spans_three_sigma_along_each_principal_axis() {
        // Variances 1, 4, 9 um^2 along a rotated basis.
        let r = Rotation3::from_euler_angles(0.4, 0.1, -0.7).into_inner();
        let d = Matrix3::from_diagonal(&Vector3::new(1.0, 4.0, 9.0)) * 1e-12;
        let cov = r * d * r.transpose();
        let e = covariance_ellipsoid(&Vector3::zeros(), &cov, stamp(0)).unwrap();
        let s = &e.spheres[0];
        let size = s.size.unwrap();
        let mut got = [size.x, size.y, size.z];
        got.sort_by(f64::total_cmp);
        for (g, want) in got.iter().zip([6e-6, 12e-6, 18e-6]) {
            assert!((g - want).abs() < 1e-12, "{got:?}");
        }
        // Each axis of the primitive, carried by its orientation, is a principal axis.
        let o = s.pose.unwrap().orientation.unwrap();
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(o.w, o.x, o.y, o.z));
        for (axis, len) in [(Vector3::x(), size.x), (Vector3::y(), size.y), (Vector3::z(), size.z)]
        {
            let v = q * axis;
            let var = (v.transpose() * cov * v)[0];
            assert!((6.0 * var.sqrt() - len).abs() < 1e-12);
        }
    }

    #[test]
    fn downsampling_averages_blocks_and_keeps_the_pixel_convention() {
        // 4 x 2 image, k = 2: two blocks.
        let px = [0u8, 2, 10, 10, 4, 6, 10, 30];
        let img = downsampled(&px, 4, 2, 2, stamp(1_500_000_000));
        assert_eq!((img.width, img.height, img.step), (2, 1, 2));
        assert_eq!(&img.data[..], &[3, 15]);
        assert_eq!(img.timestamp.unwrap().sec(), 1);
        // The centre of a 2 x 2 block (full-res 0.5, 0.5) is the centre of its pixel (0, 0).
        let p = scaled([0.5, 0.5], 2);
        assert!((p.x, p.y) == (0.0, 0.0));
        let same = downsampled(&px, 4, 2, 1, stamp(0));
        assert_eq!(&same.data[..], &px);
    }

    #[test]
    fn annotations_group_landmarks_by_fate_with_the_predictions_last() {
        let d = |fate, x: f64| Drawn { fate, pixel: [x, 1.0], predicted: Some([x + 1.0, 1.0]) };
        let drawn = [
            d(Fate::Accepted, 1.0),
            d(Fate::Gated, 2.0),
            d(Fate::Accepted, 3.0),
            d(Fate::Shadowed, 4.0),
        ];
        let a = annotations(&drawn, 1, stamp(0));
        let counts: Vec<usize> = a.points.iter().map(|p| p.points.len()).collect();
        // accepted, gated, missed, shadowed, then predictions of the three observed.
        assert_eq!(counts, [2, 1, 0, 1, 3]);
        assert_eq!(a.points[1].outline_color, Some(Fate::Gated.color()));
    }

    #[test]
    fn figures_measure_the_error_and_the_three_sigma_of_a_row() {
        let r = RunRow {
            true_qw: 1.0,
            est_qw: 1.0,
            est_px: 3e-4,
            est_py: -4e-4,
            sig_px: 1e-4,
            sig_py: 2e-4,
            sig_pz: 2e-4,
            ..RunRow::default()
        };
        let f = FrameFigures::of(&r);
        assert!((f.position_error_mm - 0.5).abs() < 1e-12);
        assert!((f.position_3sigma_mm - 0.9).abs() < 1e-12);
        assert!((f.error_y_mm + 0.4).abs() < 1e-12 && f.attitude_error_deg.abs() < 1e-12);
        let schema: serde_json::Value = serde_json::from_slice(&json_schema("frame", &f)).unwrap();
        assert_eq!(schema["properties"]["latency"]["properties"]["detect_us"]["type"], "number");
    }
}
