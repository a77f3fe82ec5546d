//! The landmark map: body-frame positions and normals of every landmark, and the visibility
//! test. On the fiducial path a landmark is a marker corner, id = marker_id * 4 + corner; on
//! the natural path it is a surface feature of the natural map (`natural_map`), id = its index.

use std::path::Path;

use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::body::Body;
use crate::camera::Camera;
use crate::ellipsoid::Ellipsoid;
use crate::geometry::Pose;

/// Incidence beyond which the noise stops growing (cos = 0.1, 84 deg). Rendered corners of
/// markers seen 77 to 81 deg from face-on are off by 1 to 4 px, as 1 / cos says of 0.7 px
/// (BENCHMARKS.md, "Estimator"); a cap at 4 (75.5 deg) made them count as 2.8 px and pulled
/// the near stations' estimates.
const MIN_COS_INCIDENCE: f64 = 0.1;

/// The noise model's scale for a landmark at `l` with outward normal `n` seen from `c`:
/// 1 / cos(incidence), capped.
pub fn oblique_scale(l: &Vector3<f64>, n: &Vector3<f64>, c: &Vector3<f64>) -> f64 {
    1.0 / n.dot(&(c - l).normalize()).clamp(MIN_COS_INCIDENCE, 1.0)
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landmark {
    pub id: u32,
    /// (marker id, corner in OpenCV's order) for a fiducial corner; `None` for a natural feature.
    pub marker: Option<(u32, u8)>,
    pub position: Vector3<f64>,
    pub normal: Vector3<f64>,
}

/// One row of `landmark_map.csv`.
#[derive(Debug, Serialize, Deserialize)]
struct Row {
    id: u32,
    marker_id: u32,
    corner: u8,
    x_m: f64,
    y_m: f64,
    z_m: f64,
    nx: f64,
    ny: f64,
    nz: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum MapError {
    #[error("{file}: {err}")]
    Csv { file: String, err: csv::Error },
    #[error("{file}: line {line}: landmark id {id} is not marker_id * 4 + corner ({marker_id} * 4 + {corner})")]
    Id { file: String, line: u64, id: u32, marker_id: u32, corner: u8 },
    #[error("{file}: landmark id {0} appears twice", file = .1)]
    Duplicate(u32, String),
}

/// Why a landmark is not visible from a pose (kept apart so "occluded" and "missed" differ).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Visibility {
    Visible,
    /// Faces away from the camera.
    BackFacing,
    /// Faces the camera, but more obliquely than the limit.
    TooOblique,
    Behind,
    OutOfImage,
    /// The body is in the way.
    Occluded,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct LandmarkMap {
    landmarks: Vec<Landmark>,
    /// id -> index into `landmarks`.
    index: Vec<Option<usize>>,
}

impl LandmarkMap {
    pub fn new(landmarks: Vec<Landmark>) -> Result<Self, MapError> {
        let max = landmarks.iter().map(|l| l.id as usize + 1).max().unwrap_or(0);
        let mut index = vec![None; max];
        for (i, l) in landmarks.iter().enumerate() {
            if index[l.id as usize].replace(i).is_some() {
                return Err(MapError::Duplicate(l.id, "(map)".into()));
            }
        }
        Ok(Self { landmarks, index })
    }

    /// Every marker corner of the body.
    pub fn from_body(body: &Body) -> Self {
        let landmarks = body
            .pads
            .iter()
            .flat_map(|pad| {
                pad.corners().into_iter().enumerate().map(move |(c, x)| Landmark {
                    id: pad.marker_id * 4 + c as u32,
                    marker: Some((pad.marker_id, c as u8)),
                    position: x,
                    normal: pad.normal,
                })
            })
            .collect();
        // Ids are unique by construction (one pad per marker id).
        Self::new(landmarks).unwrap_or_default()
    }

    pub fn len(&self) -> usize {
        self.landmarks.len()
    }

    pub fn is_empty(&self) -> bool {
        self.landmarks.is_empty()
    }

    pub fn iter(&self) -> impl Iterator<Item = &Landmark> {
        self.landmarks.iter()
    }

    pub fn get(&self, id: u32) -> Option<&Landmark> {
        self.index.get(id as usize).copied().flatten().map(|i| &self.landmarks[i])
    }

    pub fn write_csv(&self, path: &Path) -> Result<(), MapError> {
        let file = path.display().to_string();
        let err = |err| MapError::Csv { file: file.clone(), err };
        let mut w = csv::Writer::from_path(path).map_err(err)?;
        for l in &self.landmarks {
            // Natural features have no marker: their map is natural_map's binary file.
            let Some((marker_id, corner)) = l.marker else { continue };
            w.serialize(Row {
                id: l.id,
                marker_id,
                corner,
                x_m: l.position.x,
                y_m: l.position.y,
                z_m: l.position.z,
                nx: l.normal.x,
                ny: l.normal.y,
                nz: l.normal.z,
            })
            .map_err(err)?;
        }
        w.flush().map_err(|e| err(e.into()))?;
        Ok(())
    }

    pub fn read_csv(path: &Path) -> Result<Self, MapError> {
        let file = path.display().to_string();
        let mut r = csv::Reader::from_path(path)
            .map_err(|err| MapError::Csv { file: file.clone(), err })?;
        let mut landmarks = Vec::new();
        for (k, row) in r.deserialize::<Row>().enumerate() {
            let row = row.map_err(|err| MapError::Csv { file: file.clone(), err })?;
            if row.id != row.marker_id * 4 + row.corner as u32 || row.corner > 3 {
                return Err(MapError::Id {
                    file,
                    line: k as u64 + 2,
                    id: row.id,
                    marker_id: row.marker_id,
                    corner: row.corner,
                });
            }
            landmarks.push(Landmark {
                id: row.id,
                marker: Some((row.marker_id, row.corner)),
                position: Vector3::new(row.x_m, row.y_m, row.z_m),
                normal: Vector3::new(row.nx, row.ny, row.nz),
            });
        }
        Self::new(landmarks).map_err(|e| match e {
            MapError::Duplicate(id, _) => MapError::Duplicate(id, file),
            e => e,
        })
    }
}

/// The visibility test: the landmark faces the camera within `max_incidence_rad`, projects
/// inside the image `margin_px` in from the edges, and the ellipsoid does not hide it.
pub fn visibility(
    camera: &Camera,
    ellipsoid: &Ellipsoid,
    pose: &Pose,
    l: &Landmark,
    max_incidence_rad: f64,
    margin_px: f64,
) -> (Visibility, Option<Vector2<f64>>) {
    let to_cam = pose.p - l.position;
    let dist = to_cam.norm();
    let facing = l.normal.dot(&to_cam);
    if facing <= 0.0 {
        return (Visibility::BackFacing, None);
    }
    if facing <= max_incidence_rad.cos() * dist {
        return (Visibility::TooOblique, None);
    }
    let x = pose.to_camera(&l.position);
    let Some(pixel) = camera.project(&x) else {
        return (Visibility::Behind, None);
    };
    if !camera.in_image(&pixel, margin_px) {
        return (Visibility::OutOfImage, Some(pixel));
    }
    // A pad corner that faces the camera cannot be hidden by the convex ellipsoid (it lies on
    // a tangent plane), but a surface landmark near the limb can: test the ray. The 1e-6 m
    // slack keeps a point on the surface from hiding itself.
    let dir = -to_cam / dist;
    if let Some(t) = ellipsoid.intersect(&pose.p, &dir) {
        if t < dist - 1e-6 {
            return (Visibility::Occluded, Some(pixel));
        }
    }
    (Visibility::Visible, Some(pixel))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::Rig;
    use testbed_config::Config;

    fn setup() -> (Config, Body, LandmarkMap, Camera) {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml");
        let config = Config::load(&path).unwrap();
        let body = Body::from_config(&config.body).unwrap();
        let map = LandmarkMap::from_body(&body);
        let camera = Camera::from_config(&config.camera);
        (config, body, map, camera)
    }

    #[test]
    fn ids_follow_marker_times_four_plus_corner_and_round_trip_through_csv() {
        let (_, body, map, _) = setup();
        assert_eq!(map.len(), 4 * body.pads.len());
        for l in map.iter() {
            let (marker, corner) = l.marker.unwrap();
            assert_eq!(l.id, marker * 4 + corner as u32);
            assert_eq!(map.get(l.id).unwrap(), l);
            assert_eq!(l.position, body.pads[marker as usize].corners()[corner as usize]);
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.csv");
        map.write_csv(&path).unwrap();
        let back = LandmarkMap::read_csv(&path).unwrap();
        for (a, b) in map.iter().zip(back.iter()) {
            assert_eq!((a.id, a.marker), (b.id, b.marker));
            assert!(
                (a.position - b.position).norm() < 1e-15 && (a.normal - b.normal).norm() < 1e-15
            );
        }
    }

    #[test]
    fn a_map_with_a_wrong_id_is_rejected_with_its_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.csv");
        std::fs::write(
            &path,
            "id,marker_id,corner,x_m,y_m,z_m,nx,ny,nz\n0,0,0,0,0,0,1,0,0\n5,1,2,0,0,0,1,0,0\n",
        )
        .unwrap();
        let e = LandmarkMap::read_csv(&path).unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("landmark id 5"), "{e}");
    }

    #[test]
    fn visibility_separates_back_facing_too_oblique_out_of_image_and_visible() {
        let (config, _, map, camera) = setup();
        let rig = Rig::from_config(&config.stage.geometry);
        let e = crate::ellipsoid::Ellipsoid::new(Vector3::from(config.body.semi_axes_m));
        let pose = rig.camera_pose(rig.rail_for_standoff(0.4), 0.0);
        let mut counts = std::collections::HashMap::new();
        for l in map.iter() {
            let (v, _) = visibility(&camera, &e, &pose, l, 75f64.to_radians(), 0.0);
            *counts.entry(v).or_insert(0) += 1;
            // Back-facing exactly when the normal points away, too oblique beyond 75 deg.
            let cos = l.normal.dot(&(pose.p - l.position).normalize());
            assert_eq!(v == Visibility::BackFacing, cos <= 0.0);
            assert_eq!(v == Visibility::TooOblique, cos > 0.0 && cos <= 75f64.to_radians().cos());
        }
        assert!(counts[&Visibility::Visible] >= 40, "{counts:?}");
        assert!(counts[&Visibility::BackFacing] >= 40, "{counts:?}");
        // Closer in, the same landmarks are seen more obliquely: fewer pass.
        let near = rig.camera_pose(rig.rail_for_standoff(0.2), 0.0);
        let near_visible = map
            .iter()
            .filter(|l| {
                visibility(&camera, &e, &near, l, 75f64.to_radians(), 0.0).0 == Visibility::Visible
            })
            .count();
        assert!(near_visible < counts[&Visibility::Visible], "{near_visible}");
    }

    #[test]
    fn a_surface_point_behind_the_limb_is_occluded() {
        let e = crate::ellipsoid::Ellipsoid::new(Vector3::new(0.08, 0.065, 0.05));
        let (_, _, _, camera) = setup();
        // Camera at +x looking at the origin: rows of R are camera x, y, z in the body frame.
        let r = nalgebra::Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, -1.0, -1.0, 0.0, 0.0);
        let pose =
            Pose::new(Vector3::new(0.4, 0.0, 0.0), nalgebra::UnitQuaternion::from_matrix(&r));
        // A point on the far side with its normal (artificially) toward the camera.
        let l = Landmark {
            id: 0,
            marker: Some((0, 0)),
            position: Vector3::new(-0.08, 0.0, 0.0),
            normal: Vector3::x(),
        };
        assert_eq!(visibility(&camera, &e, &pose, &l, 1.5, 0.0).0, Visibility::Occluded);
    }
}
