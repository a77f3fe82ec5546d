//! The natural landmark map: surface features of the body with an ORB descriptor each, built
//! by `testbed map build` from a fiducial run (its poses are good) and read by the natural
//! detect and estimate daemons. Stored as one postcard-encoded file behind a magic, a format
//! version and a CRC-32 of the payload, with its provenance (the run and config it came from,
//! how it checked against the truth), so a map cannot be mistaken for another body's, and a
//! damaged one is refused rather than read. Every value is checked on load (finite, unit
//! normals, non-negative scatter), naming the landmark.
//!
//! A landmark belongs to the light arm setting it was surveyed under ([`ByLight`]): a relief
//! feature's apparent centroid moves with the light, so one feature surveyed under several
//! settings is one landmark per setting, and a frame uses those of the settings near its own.

use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::{sym3, upper3, Pose};
use crate::landmarks::{Landmark, LandmarkMap};
use crate::lighting::angle;
use testbed_config::Light;

/// An ORB descriptor: 256 bits.
pub type Descriptor = [u8; 32];

pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    a.iter().zip(b).map(|(x, y)| (x ^ y).count_ones()).sum()
}

const MAGIC: &[u8; 8] = b"TBNATMAP";
/// 3: a CRC-32 of the payload follows the version. 4: each landmark's survey light.
/// 5: each landmark's surveyed image patches.
const FORMAT: u32 = 5;

/// A surveyed patch's side (px, odd): wide enough for an alignment window of up to 13 px to
/// be warped into it at 1.5 times the survey's scale.
pub const PATCH_PX: usize = 25;
/// Magic, format, checksum.
const HEADER: usize = 16;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NaturalLandmark {
    /// Body frame (m), on the ellipsoid.
    pub position: [f64; 3],
    /// Outward surface normal there.
    pub normal: [f64; 3],
    /// The medoid of the merged observations' descriptors (least total Hamming distance).
    pub descriptor: Descriptor,
    /// Frames and stations it was seen in.
    pub observations: u32,
    pub stations: u32,
    /// RMS distance of the merged surface points from `position` (m).
    pub scatter_m: f64,
    /// Simulator only: distance (m) from the mean of the same keypoints cast from the true
    /// poses. NaN where the truth is not exact (the rig).
    pub truth_error_m: f64,
    /// Whether multi-view triangulation placed it (else it is the ellipsoid point), and how
    /// far outside the ellipsoid that put it along the normal (m).
    pub triangulated: bool,
    pub surface_offset_m: f64,
    /// The light it was surveyed under; `None` when the survey's run did not record it.
    pub survey_light: Option<SurveyLight>,
    /// How it looked: one patch per survey station that saw it (empty for a map built without
    /// its frames), for direct alignment (`testbed_vision::patch`).
    pub patches: Vec<Patch>,
}

/// The image around a landmark in one survey view: `PATCH_PX` x `PATCH_PX` pixels, row-major,
/// centred on the landmark's projection from `camera_p`/`camera_q` (sampled there, so the
/// centre pixel is the landmark itself), the mean over the station's frames that saw it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Patch {
    /// The survey camera's pose in the body frame, as the survey estimated it: its centre (m)
    /// and its rotation body -> camera (unit quaternion w, x, y, z).
    pub camera_p: [f64; 3],
    pub camera_q: [f64; 4],
    /// The survey's covariance of that pose (m^2, rad^2; upper triangles xx xy xz yy yz zz, of
    /// the position and of the attitude error), as its run reported it: every landmark this
    /// patch places shares that pose's error, and a natural estimate at this view repeats it.
    pub cov_p: [f64; 6],
    pub cov_th: [f64; 6],
    /// Where the LED panel was in that view as the body saw it (unit direction from the body's
    /// centre, body frame); `None` when the survey's run did not record its light.
    pub light: Option<[f64; 3]>,
    pub pixels: Vec<u8>,
}

/// A survey camera pose's covariance: position (m^2, body frame) and attitude error (rad^2),
/// as the filter reports them (their cross term is not in run.csv).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PoseCov {
    pub p: Matrix3<f64>,
    pub th: Matrix3<f64>,
}

impl Patch {
    /// The survey camera's pose.
    pub fn camera(&self) -> Pose {
        Pose::from_arrays(self.camera_p, self.camera_q)
    }

    /// The survey's covariance of [`Patch::camera`].
    pub fn camera_cov(&self) -> PoseCov {
        PoseCov { p: sym3(self.cov_p), th: sym3(self.cov_th) }
    }

    pub fn new(
        camera: &Pose,
        cov: &PoseCov,
        light: Option<&Vector3<f64>>,
        pixels: Vec<u8>,
    ) -> Patch {
        let (camera_p, camera_q) = camera.to_arrays();
        Patch {
            camera_p,
            camera_q,
            cov_p: upper3(&cov.p),
            cov_th: upper3(&cov.th),
            light: light.map(|d| d.normalize().into()),
            pixels,
        }
    }
}

/// The light a landmark was surveyed under.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SurveyLight {
    /// The arm's setting (deg): the survey's frames under one setting merge, at whatever
    /// turntable angle (a turntable survey's neighbouring angles see a feature alike, and
    /// give the parallax; settings are apart by tens of degrees).
    pub arm_deg: f64,
    pub elevation_deg: f64,
    /// Where that light was as the body saw it, over the landmark's observations: the mean of
    /// the unit directions from the body's centre toward the LED panel (body frame; the
    /// turntable's angle turns it), normalized.
    pub direction: [f64; 3],
}

impl SurveyLight {
    /// The angle between two arm settings, seen from the pivot.
    pub fn setting_angle(a: (f64, f64), b: (f64, f64)) -> f64 {
        let unit = |(arm, el): (f64, f64)| {
            let (arm, el) = (arm.to_radians(), el.to_radians());
            Vector3::new(el.cos() * arm.cos(), el.cos() * arm.sin(), el.sin())
        };
        angle(&unit(a), &unit(b))
    }
}

/// Where a map came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// The run directory and frames directory it was built from, as given.
    pub run: String,
    pub frames: String,
    /// The run's config.yaml, verbatim.
    pub config_yaml: String,
    pub built: String,
    pub testbed_version: String,
    pub frames_used: u32,
    pub frames_skipped: u32,
    /// The body it belongs to: a map is refused by a config whose body differs.
    pub semi_axes_m: [f64; 3],
    /// The simulated surface's seed (the rendered texture), `None` for a map built on the rig.
    pub surface_seed: Option<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NaturalMap {
    pub provenance: Provenance,
    /// A landmark's id is its index here.
    pub landmarks: Vec<NaturalLandmark>,
}

#[derive(Debug, thiserror::Error)]
pub enum NaturalMapError {
    #[error("{file}: {err}")]
    Io { file: String, err: std::io::Error },
    #[error("{file}: not a natural map (no {magic:?} header); build one with `testbed map build`", magic = String::from_utf8_lossy(MAGIC))]
    Magic { file: String },
    #[error("{file}: natural map format {found}, this build reads {FORMAT}; rebuild it with `testbed map build`")]
    Format { file: String, found: u32 },
    #[error("{file}: corrupt natural map: {err}")]
    Decode { file: String, err: postcard::Error },
    #[error("{file}: corrupt natural map: checksum {found:08x}, the header says {expected:08x}")]
    Checksum { file: String, found: u32, expected: u32 },
    #[error("{file}: landmark {id}: {what}")]
    Landmark { file: String, id: usize, what: String },
    #[error("encoding the natural map: {0}")]
    Encode(postcard::Error),
    #[error("{file}: built for {what} {map}, but the config has {config}")]
    Body { file: String, what: &'static str, map: String, config: String },
    #[error("{file}: holds {count} landmarks; ids are u32 and the map must not be empty")]
    Size { file: String, count: usize },
}

impl NaturalMap {
    pub fn write(&self, path: &Path) -> Result<(), NaturalMapError> {
        let payload = postcard::to_stdvec(self).map_err(NaturalMapError::Encode)?;
        let mut bytes = MAGIC.to_vec();
        bytes.extend_from_slice(&FORMAT.to_le_bytes());
        bytes.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        bytes.extend(payload);
        std::fs::write(path, bytes)
            .map_err(|err| NaturalMapError::Io { file: path.display().to_string(), err })
    }

    pub fn read(path: &Path) -> Result<Self, NaturalMapError> {
        let file = path.display().to_string();
        let bytes =
            std::fs::read(path).map_err(|err| NaturalMapError::Io { file: file.clone(), err })?;
        if bytes.len() < 12 || &bytes[..8] != MAGIC {
            return Err(NaturalMapError::Magic { file });
        }
        let word =
            |k: usize| u32::from_le_bytes([bytes[k], bytes[k + 1], bytes[k + 2], bytes[k + 3]]);
        let found = word(8);
        if found != FORMAT {
            return Err(NaturalMapError::Format { file, found });
        }
        if bytes.len() < HEADER {
            return Err(NaturalMapError::Checksum { file, found: 0, expected: 0 });
        }
        let (expected, found) = (word(12), crc32fast::hash(&bytes[HEADER..]));
        if found != expected {
            return Err(NaturalMapError::Checksum { file, found, expected });
        }
        let map: NaturalMap = postcard::from_bytes(&bytes[HEADER..])
            .map_err(|err| NaturalMapError::Decode { file: file.clone(), err })?;
        if map.landmarks.is_empty() || map.landmarks.len() > u32::MAX as usize {
            return Err(NaturalMapError::Size { file, count: map.landmarks.len() });
        }
        map.check_values(&file)?;
        Ok(map)
    }

    /// Every landmark's values usable by the filter: finite positions, unit normals, a
    /// non-negative scatter (a map written by a buggy build, or edited, says which landmark).
    fn check_values(&self, file: &str) -> Result<(), NaturalMapError> {
        let bad =
            |id: usize, what: String| NaturalMapError::Landmark { file: file.into(), id, what };
        for (id, l) in self.landmarks.iter().enumerate() {
            if !l.position.iter().all(|x| x.is_finite()) {
                return Err(bad(id, format!("position {:?} is not finite", l.position)));
            }
            let n = Vector3::from(l.normal).norm();
            if !n.is_finite() || (n - 1.0).abs() > 1e-6 {
                return Err(bad(id, format!("normal {:?} is not a unit vector", l.normal)));
            }
            if !(l.scatter_m >= 0.0 && l.scatter_m.is_finite()) {
                return Err(bad(
                    id,
                    format!("scatter_m {} is not a non-negative length", l.scatter_m),
                ));
            }
            if let Some(sl) = l.survey_light {
                let n = Vector3::from(sl.direction).norm();
                if !n.is_finite() || (n - 1.0).abs() > 1e-6 {
                    return Err(bad(
                        id,
                        format!("survey_light.direction {:?} is not a unit vector", sl.direction),
                    ));
                }
                if !(sl.arm_deg.is_finite() && sl.elevation_deg.is_finite()) {
                    return Err(bad(
                        id,
                        format!(
                            "survey_light setting {} / {} deg is not finite",
                            sl.arm_deg, sl.elevation_deg
                        ),
                    ));
                }
            }
            for (k, patch) in l.patches.iter().enumerate() {
                let q = patch.camera_q.iter().map(|x| x * x).sum::<f64>();
                if patch.pixels.len() != PATCH_PX * PATCH_PX {
                    let n = patch.pixels.len();
                    return Err(bad(
                        id,
                        format!("patch {k}: {n} pixels, not {PATCH_PX} x {PATCH_PX}"),
                    ));
                }
                let cov = patch.cov_p.iter().chain(&patch.cov_th);
                let diagonal =
                    [0, 3, 5].iter().all(|&i| patch.cov_p[i] >= 0.0 && patch.cov_th[i] >= 0.0);
                if !cov.clone().all(|x| x.is_finite()) || !diagonal {
                    return Err(bad(id, format!("patch {k}: camera covariance {:?} {:?} is not finite or has a negative variance", patch.cov_p, patch.cov_th)));
                }
                let unit = (q - 1.0).abs() <= 1e-6; // false for NaN too
                let light = patch.light.map_or(1.0, |d| Vector3::from(d).norm());
                let unit_light = (light - 1.0).abs() <= 1e-6; // false for NaN too
                if !unit_light {
                    return Err(bad(
                        id,
                        format!("patch {k}: light {:?} is not a unit vector", patch.light),
                    ));
                }
                if !patch.camera_p.iter().all(|x| x.is_finite()) || !unit {
                    return Err(bad(id, format!("patch {k}: camera pose {:?} {:?} is not finite or not a unit quaternion", patch.camera_p, patch.camera_q)));
                }
            }
            if !l.surface_offset_m.is_finite() {
                return Err(bad(
                    id,
                    format!("surface_offset_m {} is not finite", l.surface_offset_m),
                ));
            }
        }
        Ok(())
    }

    /// Refuse a map made for another body: other semi-axes, or (simulated surfaces) another
    /// texture seed.
    pub fn check_body(
        &self,
        file: &Path,
        semi_axes_m: [f64; 3],
        surface_seed: u64,
    ) -> Result<(), NaturalMapError> {
        let p = &self.provenance;
        let file = file.display().to_string();
        if p.semi_axes_m.iter().zip(&semi_axes_m).any(|(a, b)| (a - b).abs() > 1e-9) {
            return Err(NaturalMapError::Body {
                file,
                what: "semi-axes",
                map: format!("{:?}", p.semi_axes_m),
                config: format!("{semi_axes_m:?}"),
            });
        }
        match p.surface_seed {
            Some(s) if s != surface_seed => Err(NaturalMapError::Body {
                file,
                what: "simulator.render.surface_seed",
                map: s.to_string(),
                config: surface_seed.to_string(),
            }),
            _ => Ok(()),
        }
    }

    /// The survey views the map's patches were taken from, each once, with their covariance.
    pub fn survey_views(&self) -> Vec<(Pose, PoseCov)> {
        let mut views: Vec<&Patch> = Vec::new();
        for p in self.landmarks.iter().flat_map(|l| &l.patches) {
            if !views.iter().any(|v| v.camera_p == p.camera_p && v.camera_q == p.camera_q) {
                views.push(p);
            }
        }
        views.iter().map(|p| (p.camera(), p.camera_cov())).collect()
    }

    /// By landmark (id = index): the lights every survey view saw under the landmark's light
    /// setting (unit directions from the body's centre, body frame; `map_coverage::SurveyLights`),
    /// or its own mean light where the map keeps no patches; empty where the survey did not
    /// record its light.
    pub fn survey_lights(&self) -> Vec<Vec<Vector3<f64>>> {
        let setting = |l: &NaturalLandmark| l.survey_light.map(|s| (s.arm_deg, s.elevation_deg));
        // The settings in the order first seen, and the distinct lights of each one's views.
        let (mut settings, mut lights) = (Vec::new(), Vec::<Vec<Vector3<f64>>>::new());
        for l in &self.landmarks {
            let Some(key) = setting(l) else { continue };
            let at = settings.iter().position(|k| *k == key).unwrap_or_else(|| {
                settings.push(key);
                lights.push(Vec::new());
                settings.len() - 1
            });
            for d in l.patches.iter().filter_map(|p| p.light).map(Vector3::from) {
                if !lights[at].contains(&d) {
                    lights[at].push(d);
                }
            }
        }
        self.landmarks
            .iter()
            .map(|l| {
                let at = setting(l).and_then(|key| settings.iter().position(|k| *k == key));
                match at.map(|i| &lights[i]).filter(|v| !v.is_empty()) {
                    Some(v) => v.clone(),
                    None => l.survey_light.map(|s| s.direction.into()).into_iter().collect(),
                }
            })
            .collect()
    }

    /// The positions and normals, for the filter (id = index).
    pub fn landmark_map(&self) -> LandmarkMap {
        let landmarks = self
            .landmarks
            .iter()
            .enumerate()
            .map(|(i, l)| Landmark {
                id: i as u32,
                marker: None,
                position: Vector3::from(l.position),
                normal: Vector3::from(l.normal),
            })
            .collect();
        // Ids are indices: unique by construction.
        LandmarkMap::new(landmarks).unwrap_or_default()
    }
}

/// A map's landmarks kept apart by the light arm setting they were surveyed under, one
/// sub-map per setting (ids are the whole map's).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ByLight {
    all: LandmarkMap,
    /// Each surveyed setting (arm, elevation; deg) and its landmarks.
    settings: Vec<((f64, f64), LandmarkMap)>,
    /// Landmarks whose light was not recorded: every frame uses them.
    untagged: LandmarkMap,
}

impl ByLight {
    pub fn new(map: &NaturalMap) -> ByLight {
        let all = map.landmark_map();
        let setting = |l: &NaturalLandmark| l.survey_light.map(|s| (s.arm_deg, s.elevation_deg));
        let mut settings: Vec<(f64, f64)> = Vec::new();
        for s in map.landmarks.iter().filter_map(setting) {
            if !settings.contains(&s) {
                settings.push(s);
            }
        }
        let of = |s: Option<(f64, f64)>| {
            let members = all
                .iter()
                .zip(&map.landmarks)
                .filter(|(_, l)| setting(l) == s)
                .map(|(x, _)| *x)
                .collect();
            // A subset of a map with unique ids has unique ids.
            LandmarkMap::new(members).unwrap_or_default()
        };
        let settings = settings.into_iter().map(|s| (s, of(Some(s)))).collect();
        ByLight { untagged: of(None), all, settings }
    }

    /// Every landmark.
    pub fn all(&self) -> &LandmarkMap {
        &self.all
    }

    /// Each surveyed setting (arm, elevation; deg) and its landmarks; none when the survey did
    /// not record its light.
    pub fn settings(&self) -> impl Iterator<Item = ((f64, f64), &LandmarkMap)> {
        self.settings.iter().map(|(s, m)| (*s, m))
    }

    /// The landmarks for a frame lit with the arm at `light` (deg), nearest setting first:
    /// those of the nearest surveyed setting and of every other within [`LIGHT_REACH_DEG`],
    /// then those whose light was not recorded; none of a setting beyond [`LIGHT_LIMIT_DEG`];
    /// every landmark when the frame's light is unknown or the survey's was not recorded.
    pub fn for_light(&self, light: Option<&Light>) -> Vec<&LandmarkMap> {
        let Some(light) = light.filter(|l| l.arm_rad.is_finite() && l.elevation_rad.is_finite())
        else {
            return vec![&self.all];
        };
        if self.settings.is_empty() {
            return vec![&self.all];
        }
        let at = (light.arm_rad.to_degrees(), light.elevation_rad.to_degrees());
        let mut by_angle: Vec<(f64, &LandmarkMap)> =
            self.settings.iter().map(|(s, m)| (SurveyLight::setting_angle(*s, at), m)).collect();
        by_angle.sort_by(|a, b| a.0.total_cmp(&b.0));
        let reach =
            by_angle[0].0.max(LIGHT_REACH_DEG.to_radians()).min(LIGHT_LIMIT_DEG.to_radians());
        let near = by_angle.into_iter().take_while(|(a, _)| *a <= reach).map(|(_, m)| m);
        near.chain((!self.untagged.is_empty()).then_some(&self.untagged)).collect()
    }
}

/// A frame uses the landmarks of every surveyed arm setting within this of its own, each
/// trusted by its own angle (the estimator's light term), and the nearest setting's when
/// that is farther, up to [`LIGHT_LIMIT_DEG`].
/// It takes in another elevation 18 deg off, not an arm 30 deg round: beyond about 30 deg few
/// features still match (BENCHMARKS.md, `light_shift_probe`: some 1400 pairs at the survey's
/// light, 7 to 40 past 30 deg).
pub const LIGHT_REACH_DEG: f64 = 25.0;

/// No surveyed setting serves a frame whose light is farther than this from it: the map
/// cannot support an estimate there, so the natural filter gets no landmark and coasts, and
/// says so (`coasted` in run.csv), rather than fit the few that still match. Measured: past
/// 30 deg some 1.5% of the features still pair (`light_shift_probe`) and a PnP from them is
/// millimetres off; in the realistic case (BENCHMARKS.md, "Natural path"), re-acquired under 41
/// deg, 6 to 10 of a station's 17 to 22 accepted landmarks were wrong, 63 mm off at NEES 26.
/// At 26 deg a map still serves (NEES 1.7 to 2.7, a survey under 50 / 30 lit from 20 and 80 / 30).
pub const LIGHT_LIMIT_DEG: f64 = 30.0;

#[cfg(test)]
mod tests {
    use super::*;

    fn map() -> NaturalMap {
        NaturalMap {
            provenance: Provenance {
                run: "runs/a".into(),
                frames: "runs/a/frames".into(),
                config_yaml: "body: {}\n".into(),
                built: "2026-12-13T00:00:00Z".into(),
                testbed_version: "0.1.0".into(),
                frames_used: 3,
                frames_skipped: 1,
                semi_axes_m: [0.08, 0.065, 0.05],
                surface_seed: Some(5),
            },
            landmarks: (0..3)
                .map(|i| NaturalLandmark {
                    position: [0.08, 0.0, i as f64 * 1e-3],
                    normal: [1.0, 0.0, 0.0],
                    descriptor: [i as u8; 32],
                    observations: 4,
                    stations: 2,
                    scatter_m: 1e-4,
                    truth_error_m: f64::NAN,
                    triangulated: false,
                    surface_offset_m: 0.0,
                    survey_light: None,
                    patches: Vec::new(),
                })
                .collect(),
        }
    }

    #[test]
    fn round_trips_and_refuses_other_files_and_bodies() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.bin");
        let m = map();
        m.write(&path).unwrap();
        let back = NaturalMap::read(&path).unwrap();
        assert_eq!(back.provenance, m.provenance);
        assert_eq!(back.landmarks[2].descriptor, m.landmarks[2].descriptor);
        assert_eq!(back.landmark_map().get(2).unwrap().position.z, 2e-3);
        assert!(back.check_body(&path, [0.08, 0.065, 0.05], 5).is_ok());
        assert!(matches!(
            back.check_body(&path, [0.08, 0.065, 0.051], 5),
            Err(NaturalMapError::Body { what: "semi-axes", .. })
        ));
        assert!(matches!(
            back.check_body(&path, [0.08, 0.065, 0.05], 6),
            Err(NaturalMapError::Body { .. })
        ));

        std::fs::write(&path, b"id,x,y\n").unwrap();
        assert!(matches!(NaturalMap::read(&path), Err(NaturalMapError::Magic { .. })));
        let mut bytes = MAGIC.to_vec();
        bytes.extend_from_slice(&7u32.to_le_bytes());
        std::fs::write(&path, &bytes).unwrap();
        assert!(matches!(NaturalMap::read(&path), Err(NaturalMapError::Format { found: 7, .. })));
        bytes.truncate(8);
        bytes.extend_from_slice(&FORMAT.to_le_bytes());
        bytes.extend_from_slice(&crc32fast::hash(&[0xff; 5]).to_le_bytes());
        bytes.extend_from_slice(&[0xff; 5]);
        std::fs::write(&path, &bytes).unwrap();
        assert!(matches!(NaturalMap::read(&path), Err(NaturalMapError::Decode { .. })));
    }

    #[test]
    fn a_changed_byte_or_a_nan_landmark_is_refused_naming_what() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.bin");
        map().write(&path).unwrap();
        // Four bytes changed in the payload: the checksum no longer matches.
        let mut bytes = std::fs::read(&path).unwrap();
        let k = bytes.len() - 40;
        for b in &mut bytes[k..k + 4] {
            *b ^= 0x5a;
        }
        std::fs::write(&path, &bytes).unwrap();
        let e = NaturalMap::read(&path).unwrap_err();
        assert!(matches!(e, NaturalMapError::Checksum { .. }), "{e}");
        // A well-formed file whose landmarks are not usable: the first bad one is named.
        let mut m = map();
        m.landmarks[1].position[0] = f64::NAN;
        m.write(&path).unwrap();
        let e = NaturalMap::read(&path).unwrap_err().to_string();
        assert!(e.contains("landmark 1: position") && e.contains("not finite"), "{e}");
        let mut m = map();
        m.landmarks[2].normal = [0.5, 0.0, 0.0];
        m.write(&path).unwrap();
        let e = NaturalMap::read(&path).unwrap_err().to_string();
        assert!(e.contains("landmark 2: normal"), "{e}");
        // Patches: their size, their pose, their covariance; one that is whole round-trips.
        let pose = Pose::new(Vector3::new(0.0, 0.0, 0.5), nalgebra::UnitQuaternion::identity());
        let cov = PoseCov { p: Matrix3::identity() * 1e-8, th: Matrix3::identity() * 1e-9 };
        let whole = Patch::new(&pose, &cov, Some(&Vector3::x()), vec![7; PATCH_PX * PATCH_PX]);
        let mut m = map();
        m.landmarks[0].patches.push(whole.clone());
        m.write(&path).unwrap();
        let back = NaturalMap::read(&path).unwrap();
        assert_eq!(back.landmarks[0].patches, vec![whole.clone()]);
        assert_eq!(back.survey_views(), vec![(pose, cov)]);
        let broken = [
            Patch { pixels: vec![7; 24 * 24], ..whole.clone() },
            Patch { camera_q: [0.9, 0.0, 0.0, 0.0], ..whole.clone() },
            Patch { cov_th: [-1e-9, 0.0, 0.0, 1e-9, 0.0, 1e-9], ..whole.clone() },
            Patch { light: Some([0.5, 0.0, 0.0]), ..whole.clone() },
        ];
        let what = ["pixels", "unit quaternion", "negative", "light"];
        for (patch, what) in broken.into_iter().zip(what) {
            let mut m = map();
            m.landmarks[1].patches = vec![whole.clone(), patch];
            m.write(&path).unwrap();
            let e = NaturalMap::read(&path).unwrap_err().to_string();
            assert!(e.contains("landmark 1: patch 1") && e.contains(what), "{e}");
        }
    }

    #[test]
    fn a_frame_uses_the_landmarks_of_the_surveyed_settings_near_its_own() {
        let mut m = map();
        m.landmarks.push(NaturalLandmark { position: [0.08, 0.0, 3e-3], ..m.landmarks[0].clone() });
        let tag = |arm: f64, el: f64| {
            Some(SurveyLight { arm_deg: arm, elevation_deg: el, direction: [1.0, 0.0, 0.0] })
        };
        // Arm settings 20 / 12, 20 / 30 (18 deg higher) and 50 / 12 (29 deg round);
        // landmark 2's light was not recorded.
        m.landmarks[0].survey_light = tag(20.0, 12.0);
        m.landmarks[1].survey_light = tag(50.0, 12.0);
        m.landmarks[3].survey_light = tag(20.0, 30.0);
        let by = ByLight::new(&m);
        assert_eq!(by.settings().count(), 3);
        let ids = |maps: Vec<&LandmarkMap>| {
            maps.iter().map(|l| l.iter().map(|x| x.id).collect::<Vec<_>>()).collect::<Vec<_>>()
        };
        let light = |arm: f64, el: f64| Light {
            level: 0.3,
            arm_rad: arm.to_radians(),
            elevation_rad: el.to_radians(),
        };
        // Under 20 / 12: its own landmarks, then 20 / 30's (within the reach), not 50 / 12's.
        assert_eq!(ids(by.for_light(Some(&light(20.0, 12.0)))), vec![vec![0], vec![3], vec![2]]);
        // Under 70 / 12, nothing within the reach: the nearest setting's alone (20 deg round).
        assert_eq!(ids(by.for_light(Some(&light(70.0, 12.0)))), vec![vec![1], vec![2]]);
        // Under 90 / 12, 40 deg from the nearest: no setting serves, only the untagged.
        assert_eq!(ids(by.for_light(Some(&light(90.0, 12.0)))), vec![vec![2]]);
        assert_eq!(ids(by.for_light(None)), vec![vec![0, 1, 2, 3]]);
        assert_eq!(ids(by.for_light(Some(&light(f64::NAN, 12.0)))), vec![vec![0, 1, 2, 3]]);
        let apart = SurveyLight::setting_angle((20.0, 12.0), (50.0, 12.0)).to_degrees();
        assert!((apart - 29.3).abs() < 0.1, "{apart}");
        // A survey that recorded no light: every frame uses every landmark.
        let untagged = ByLight::new(&map());
        assert_eq!(untagged.settings().count(), 0);
        assert_eq!(ids(untagged.for_light(Some(&light(20.0, 12.0)))), vec![vec![0, 1, 2]]);
        // A direction that is not a unit vector is refused on load, naming the landmark.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.bin");
        m.landmarks[1].survey_light =
            Some(SurveyLight { direction: [0.0, 2.0, 0.0], ..tag(50.0, 12.0).unwrap() });
        m.write(&path).unwrap();
        let e = NaturalMap::read(&path).unwrap_err().to_string();
        assert!(e.contains("landmark 1: survey_light.direction"), "{e}");
    }

    /// A landmark's lights are every survey view's under its own setting, whichever views saw
    /// it; without patches, its own mean light; none where it was not recorded.
    #[test]
    fn each_landmark_is_given_the_lights_of_its_settings_survey_views() {
        let mut m = map();
        m.landmarks.push(m.landmarks[0].clone());
        let tag = |arm: f64| {
            Some(SurveyLight { arm_deg: arm, elevation_deg: 30.0, direction: [1.0, 0.0, 0.0] })
        };
        let patch = |light: [f64; 3]| {
            let identity = Pose::new(Vector3::zeros(), nalgebra::UnitQuaternion::identity());
            Patch::new(
                &identity,
                &PoseCov::default(),
                Some(&light.into()),
                vec![0; PATCH_PX * PATCH_PX],
            )
        };
        let (a, b, c) = ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]);
        // Landmarks 0 and 1 under arm 40, seen in views lit from a and b; 3 under arm 60, lit
        // from c; 2 not recorded.
        m.landmarks[0].survey_light = tag(40.0);
        m.landmarks[0].patches = vec![patch(a)];
        m.landmarks[1].survey_light = tag(40.0);
        m.landmarks[1].patches = vec![patch(b), patch(a)];
        m.landmarks[3].survey_light = tag(60.0);
        m.landmarks[3].patches = vec![patch(c)];
        let lights = m.survey_lights();
        let v = |d: [f64; 3]| Vector3::from(d);
        assert_eq!(lights[0], vec![v(a), v(b)]);
        assert_eq!(lights[1], vec![v(a), v(b)]);
        assert!(lights[2].is_empty());
        assert_eq!(lights[3], vec![v(c)]);
        // Without patches: the landmark's own mean light.
        m.landmarks[3].patches.clear();
        m.landmarks[3].survey_light = Some(SurveyLight { direction: b, ..tag(60.0).unwrap() });
        assert_eq!(m.survey_lights()[3], vec![v(b)]);
    }

    #[test]
    fn hamming_counts_differing_bits() {
        let mut a = [0u8; 32];
        let b = [0xffu8; 32];
        assert_eq!(hamming(&a, &b), 256);
        a[3] = 0b1010_0000;
        assert_eq!(hamming(&a, &[0u8; 32]), 2);
    }
}
