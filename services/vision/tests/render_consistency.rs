//! The test that ties renderer, camera model and landmark map together: marker corners
//! detected by OpenCV on rendered frames (distortion on) lie where the landmark map, projected
//! through the camera model, says they are. Any convention error (pixel centre, corner order,
//! distortion sign, frame handedness) fails it.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use testbed_config::Config;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::landmarks::{visibility, LandmarkMap, Visibility};
use testbed_scene::rig::Rig;

use testbed_sim::scene;
use testbed_vision::aruco::{ArucoDetector, DetectedMarker};
use testbed_vision::frame::borrow_mono8;
use testbed_vision::markers::marker_bitmaps;

fn config() -> Config {
    Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap()
}

struct Setup {
    config: Config,
    body: Body,
    map: LandmarkMap,
    camera: Camera,
    rig: Rig,
    renderer: testbed_sim::render::Renderer,
    detector: ArucoDetector,
}

fn setup(edit: impl FnOnce(&mut Config)) -> Setup {
    let mut config = config();
    edit(&mut config);
    let body = Body::from_config(&config.body).unwrap();
    let markers = marker_bitmaps(config.body.marker_dictionary, body.pads.len()).unwrap();
    let renderer = scene::renderer(&config, &body, markers).unwrap();
    let detector = ArucoDetector::new(config.body.marker_dictionary, &config.detector).unwrap();
    Setup {
        map: LandmarkMap::from_body(&body),
        camera: Camera::from_config(&config.camera),
        rig: Rig::from_config(&config.stage.geometry),
        body,
        renderer,
        detector,
        config,
    }
}

impl Setup {
    fn frame(
        &mut self,
        standoff: f64,
        tt_deg: f64,
        level: f64,
        seed: u64,
    ) -> (Vec<u8>, testbed_sim::render::Scene) {
        let rail = self.rig.rail_for_standoff(standoff);
        let light = testbed_config::Light { level, ..self.config.run.first_light() };
        let sc = scene::scene(&self.config, rail, tt_deg.to_radians(), &light, seed, 0);
        let mut px = vec![0u8; self.renderer.width() * self.renderer.height()];
        self.renderer.render(&sc, &mut px).unwrap();
        (px, sc)
    }

    fn detect(&mut self, px: &[u8]) -> Vec<DetectedMarker> {
        let mat = borrow_mono8(px, self.renderer.width(), self.renderer.height()).unwrap();
        let mut out = Vec::new();
        self.detector.detect(&mat, &mut out).unwrap();
        out
    }
}

/// Markers whose four corners all face the camera within `deg` of face-on, inside the image,
/// on a pad the light reaches at least as strongly as cos(70 deg): the ones a detector must find.
fn in_clear_view(s: &Setup, sc: &testbed_sim::render::Scene, deg: f64) -> Vec<u32> {
    s.body
        .pads
        .iter()
        .filter(|p| {
            p.normal.dot(&(sc.light_body - p.center).normalize()) > 70f64.to_radians().cos()
        })
        .map(|p| p.marker_id)
        .filter(|&m| {
            (0..4).all(|k| {
                visibility(
                    &s.camera,
                    &s.body.ellipsoid,
                    &sc.pose,
                    s.map.get(m * 4 + k).unwrap(),
                    deg.to_radians(),
                    5.0,
                )
                .0 == Visibility::Visible
            })
        })
        .collect()
}

#[test]
fn detected_corners_match_the_projected_landmark_map() {
    // Supersampled edges: the test is of geometry, not of aliasing.
    let mut s = setup(|c| {
        c.simulator.render.supersample = 4;
    });
    let (mut sq, mut n, mut worst) = (0.0, 0, 0.0f64);
    let (mut oblique_sq, mut oblique_n) = (0.0, 0);
    for standoff in [0.2, 0.4, 0.6] {
        for tt in [0.0, 25.0, 330.0] {
            let (px, sc) = s.frame(standoff, tt, 1.0, 3);
            let found = s.detect(&px);
            let clear = in_clear_view(&s, &sc, 60.0);
            for d in &found {
                assert!(
                    (d.id as usize) < s.body.pads.len(),
                    "decoded an id that is not on the body: {}",
                    d.id
                );
                for (k, c) in d.corners.iter().enumerate() {
                    let l = s.map.get(d.id * 4 + k as u32).unwrap();
                    let want = s.camera.project(&sc.pose.to_camera(&l.position)).unwrap();
                    let e = (c - want).norm_squared();
                    if clear.contains(&d.id) {
                        sq += e;
                        n += 1;
                        worst = worst.max(e.sqrt());
                    } else {
                        oblique_sq += e;
                        oblique_n += 1;
                    }
                }
            }
            // Nearly every marker in clear view is found.
            let hit = clear.iter().filter(|m| found.iter().any(|d| d.id == **m)).count();
            assert!(
                hit * 10 >= clear.len() * 8,
                "{standoff} m, {tt} deg: found {hit} of {} markers in clear view",
                clear.len()
            );
        }
    }
    let rms = (sq / n as f64).sqrt();
    eprintln!("corner RMS within 60 deg of face-on: {rms:.3} px over {n} corners (worst {worst:.2} px); beyond: {:.3} px over {oblique_n}", (oblique_sq / oblique_n.max(1) as f64).sqrt());
    assert!(n > 100, "too few corners ({n}) for the statistic");
    assert!(rms < 0.2, "corner RMS {rms:.3} px (target 0.3)");
    assert!(worst < 0.6, "worst corner {worst:.2} px");
}

#[test]
fn with_the_light_behind_the_body_no_marker_is_detected() {
    let mut front = setup(|c| c.run.light_arm_deg = vec![20.0]);
    let (px, _) = front.frame(0.4, 0.0, 1.0, 1);
    let lit = front.detect(&px).len();
    assert!(lit >= 6, "front-lit: {lit} markers");
    // The arm on the backdrop side, behind the body: the camera sees the unlit face, ambient
    // fill only.
    let mut back = setup(|c| c.run.light_arm_deg = vec![180.0]);
    let (px, _) = back.frame(0.4, 0.0, 1.0, 1);
    assert_eq!(back.detect(&px).len(), 0);
    // And with the LED off.
    let (px, _) = front.frame(0.4, 0.0, 0.0, 1);
    assert_eq!(front.detect(&px).len(), 0);
}

#[test]
fn the_detector_reads_the_frame_in_place() {
    let mut s = setup(|_| {});
    let (px, _) = s.frame(0.4, 0.0, 1.0, 1);
    let mat = borrow_mono8(&px, s.renderer.width(), s.renderer.height()).unwrap();
    use opencv::prelude::MatTraitConst;
    assert_eq!(mat.data(), px.as_ptr(), "the Mat must borrow the frame, not copy it");
    assert!(borrow_mono8(&px[1..], s.renderer.width(), s.renderer.height()).is_err());
}

/// Mean corner residual (u, v) against the map projected from the rendered pose, its RMS, and
/// the count, over the detected markers `keep` selects, at turntable 0 (seeds 1-3).
fn corner_bias(
    s: &mut Setup,
    standoff: f64,
    keep: impl Fn(bool) -> bool,
) -> (nalgebra::Vector2<f64>, f64, usize) {
    let (mut sum, mut sq, mut n) = (nalgebra::Vector2::zeros(), 0.0, 0usize);
    for seed in 1..4 {
        let (px, sc) = s.frame(standoff, 0.0, 1.0, seed);
        let found = s.detect(&px);
        let clear = in_clear_view(s, &sc, 60.0);
        for d in found.iter().filter(|d| (d.id as usize) < s.body.pads.len()) {
            if !keep(clear.contains(&d.id)) {
                continue;
            }
            for (k, c) in d.corners.iter().enumerate() {
                let l = s.map.get(d.id * 4 + k as u32).unwrap();
                let e = c - s.camera.project(&sc.pose.to_camera(&l.position)).unwrap();
                sum += e;
                sq += e.norm_squared();
                n += 1;
            }
        }
    }
    (sum / n.max(1) as f64, (sq / n.max(1) as f64).sqrt(), n)
}

/// Where the image path's bias lives (BENCHMARKS.md prints this with
/// `cargo test --release -p testbed-vision --test render_consistency corner_bias -- --nocapture`):
/// at the shipped supersampling, corners of markers within 60 deg of face-on are unbiased at
/// every range; the other detected markers' corners are reported beside them.
#[test]
fn corner_bias_face_on_corners_are_unbiased_at_every_range() {
    let mut s = setup(|_| {});
    for standoff in [0.2, 0.3, 0.4, 0.5, 0.6] {
        let (m, rms, n) = corner_bias(&mut s, standoff, |clear| clear);
        let (mo, rmso, no) = corner_bias(&mut s, standoff, |clear| !clear);
        eprintln!(
            "{standoff:.1} m: within 60 deg {n} corners, mean ({:+.3}, {:+.3}) px, RMS {rms:.3} px; \
             the others {no} corners, mean ({:+.3}, {:+.3}) px, RMS {rmso:.3} px",
            m.x, m.y, mo.x, mo.y
        );
        assert!(n >= 24, "{n} face-on corners at {standoff} m");
        assert!(m.norm() < 0.05, "face-on corners biased by {m} px at {standoff} m");
    }
}

/// The corner errors of every detected marker, with its view and light incidence (deg): the
/// probe behind BENCHMARKS.md's detection figures (`cargo test --release -p testbed-vision
/// --test render_consistency corner_errors_per_marker -- --nocapture` prints them). Up to 70
/// deg from face-on every corner stays within half a pixel of the map; with cornerSubPix's
/// window from a marker's mean side, one at 67 deg was off by 4 px.
#[test]
fn corner_errors_per_marker_stay_within_half_a_pixel_up_to_70_deg() {
    let mut s = setup(|_| {});
    for standoff in [0.2, 0.4] {
        let (px, sc) = s.frame(standoff, 0.0, 1.0, 1);
        let found = s.detect(&px);
        let clear = in_clear_view(&s, &sc, 60.0);
        for d in found.iter().filter(|d| (d.id as usize) < s.body.pads.len()) {
            let pad = s.body.pads.iter().find(|p| p.marker_id == d.id).unwrap();
            let cam = sc.pose.p;
            let view = pad.normal.dot(&(cam - pad.center).normalize()).acos().to_degrees();
            let light =
                pad.normal.dot(&(sc.light_body - pad.center).normalize()).acos().to_degrees();
            let errs: Vec<nalgebra::Vector2<f64>> = d
                .corners
                .iter()
                .enumerate()
                .map(|(k, c)| {
                    let l = s.map.get(d.id * 4 + k as u32).unwrap();
                    c - s.camera.project(&sc.pose.to_camera(&l.position)).unwrap()
                })
                .collect();
            let shown: Vec<String> =
                errs.iter().map(|e| format!("({:+.2},{:+.2})", e.x, e.y)).collect();
            let c0 = d.corners[0];
            eprintln!(
                "{standoff} m id {} clear {} view {view:.0} light {light:.0} at ({:.0},{:.0}) {}",
                d.id,
                clear.contains(&d.id),
                c0.x,
                c0.y,
                shown.join(" ")
            );
            if view < 70.0 {
                let worst = errs.iter().map(|e| e.norm()).fold(0.0, f64::max);
                assert!(
                    worst < 0.5,
                    "{standoff} m, marker {} at {view:.0} deg: {worst:.2} px",
                    d.id
                );
            }
        }
    }
}
