//! Whether a natural map covers a run: what its survey saw against what the run will ask of
//! it, checked before the run starts. A map holds only the features its survey saw, as they
//! looked under its light: a turntable angle the survey never came near shows landmarks the
//! map does not have, a stand-off far outside the survey's sees them at scales it never
//! matched, and another light moves shadows and changes the descriptors. The natural filter
//! then starves or coasts there; the run is told up front.

use nalgebra::Vector3;
use serde_yaml_ng::Value;

use crate::natural_map::{SurveyLight, LIGHT_LIMIT_DEG};
use crate::patch_views;
use crate::rig::Rig;
use testbed_config::Light;
use testbed_config::RunConfig;

/// A turntable angle within this of a surveyed one is covered; beyond it the natural path
/// associates nothing and coasts. Measured on `make demo`'s map (surveyed at turntable 0 only),
/// the natural sweep turned by 5 deg stays inside its NEES band, by 10 deg reaches 5 to 7 at
/// some stations, by 15 to 25 deg is 7 to 32 mm off at NEES 7 to 26: confidently wrong, as
/// ORB still matches there (BENCHMARKS.md, "Natural path").
pub const TURNTABLE_TOLERANCE_DEG: f64 = 10.0;
/// A stand-off within this factor of the survey's range is covered: one level of the
/// detector's scale pyramid (`orb.scale_factor` ships at 1.2), rounded up.
pub const STANDOFF_FACTOR: f64 = 1.25;
/// A light setting within this of a surveyed one (arm and elevation) is the same light.
pub const LIGHT_TOLERANCE_DEG: f64 = 5.0;

/// The sweep axes of the run a map was surveyed from, read from its provenance's config.
#[derive(Debug, Clone, PartialEq)]
pub struct Survey {
    pub stations_m: Vec<f64>,
    pub turntable_deg: Vec<f64>,
    /// (arm, elevation) settings; empty when the survey's config did not record them.
    pub lights_deg: Vec<(f64, f64)>,
}

impl Survey {
    /// The survey's axes from its config.yaml; `None` when it does not say (a config from
    /// before `run:` had these fields). A config from before the light arm was a sweep axis
    /// kept one setting as `light.arm_angle_deg` / `light.elevation_deg`.
    pub fn from_config_yaml(text: &str) -> Option<Survey> {
        let v: Value = serde_yaml_ng::from_str(text).ok()?;
        let list = |v: &Value| -> Option<Vec<f64>> {
            v.as_sequence()?.iter().map(Value::as_f64).collect::<Option<Vec<f64>>>()
        };
        let run = &v["run"];
        let arms = list(&run["light_arm_deg"])
            .filter(|l| !l.is_empty())
            .or_else(|| Some(vec![v["light"]["arm_angle_deg"].as_f64()?]));
        let elevations = list(&run["light_elevation_deg"])
            .filter(|l| !l.is_empty())
            .or_else(|| Some(vec![v["light"]["elevation_deg"].as_f64()?]));
        let lights_deg = match (arms, elevations) {
            (Some(a), Some(e)) => a.iter().flat_map(|&a| e.iter().map(move |&e| (a, e))).collect(),
            _ => Vec::new(),
        };
        Some(Survey {
            stations_m: list(&run["stations_m"])?,
            turntable_deg: list(&run["turntable_deg"])?,
            lights_deg,
        })
    }
}

/// The lights each natural landmark's survey saw (directions from the body's centre, body
/// frame: every survey view's under the landmark's light setting, or the one mean light of a
/// map without patches), against which a frame's light is measured: the estimator's light
/// term grows with what an interpolation between them leaves ([`patch_views::off_dirs_deg`]:
/// between two, the residual; beyond, the angle to the nearest; the same arm at another
/// turntable angle can light the body as the survey did).
#[derive(Debug, Clone, PartialEq)]
pub struct SurveyLights {
    rig: Rig,
    distance_m: f64,
    /// The distinct lists of lights, and each landmark's (by id; `None` where the survey did
    /// not record the light).
    lists: Vec<Vec<Vector3<f64>>>,
    of_landmark: Vec<Option<usize>>,
}

impl SurveyLights {
    /// `None` when no landmark's light was recorded. A frame's light is placed with the run's
    /// rig geometry and light distance: one rig surveys and runs.
    pub fn new(
        of_landmark: Vec<Vec<Vector3<f64>>>,
        rig: Rig,
        distance_m: f64,
    ) -> Option<SurveyLights> {
        // Each distinct list once, found by its bits (a map without patches gives every
        // landmark a light of its own: a search through the lists would be quadratic).
        let mut lists: Vec<Vec<Vector3<f64>>> = Vec::new();
        let mut index: std::collections::HashMap<Vec<[u64; 3]>, usize> = Default::default();
        let of_landmark = of_landmark
            .into_iter()
            .map(|ds| {
                let ds: Vec<_> = ds.into_iter().map(|d| d.normalize()).collect();
                let key =
                    ds.iter().map(|d| [d.x.to_bits(), d.y.to_bits(), d.z.to_bits()]).collect();
                (!ds.is_empty()).then(|| {
                    *index.entry(key).or_insert_with(|| {
                        lists.push(ds);
                        lists.len() - 1
                    })
                })
            })
            .collect();
        (!lists.is_empty()).then_some(SurveyLights { rig, distance_m, lists, of_landmark })
    }

    /// Where `light` at `turntable_rad` puts the LED panel in the body frame.
    pub fn frame_light(&self, light: &Light, turntable_rad: f64) -> Vector3<f64> {
        self.rig.light_position_body(light, self.distance_m, turntable_rad)
    }

    /// How far (deg) a frame's light (`frame_light`) is from what landmark `id`'s survey
    /// lights can stand for ([`patch_views::off_dirs_deg`]), seen from the body's centre; 0
    /// where none is known.
    pub fn angle_deg(&self, frame_light: &Vector3<f64>, id: u32) -> f64 {
        match self.of_landmark.get(id as usize).copied().flatten() {
            Some(i) => patch_views::off_dirs_deg(frame_light, &self.lists[i]),
            None => 0.0,
        }
    }

    /// How far (deg) a frame's light is from the nearest of the survey's light settings, as
    /// [`SurveyLights::angle_deg`] measures it: the frame's, not one landmark's.
    pub fn nearest_setting_deg(&self, frame_light: &Vector3<f64>) -> f64 {
        self.lists
            .iter()
            .map(|l| patch_views::off_dirs_deg(frame_light, l))
            .fold(f64::INFINITY, f64::min)
    }
}

/// Smallest angle between two turntable settings (deg).
fn apart_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

/// Whether turntable angle `deg` lies within [`TURNTABLE_TOLERANCE_DEG`] of one of
/// `surveyed` (every angle is, when the survey's angles are not known: an empty list).
pub fn covers_turntable(surveyed: &[f64], deg: f64) -> bool {
    surveyed.is_empty() || surveyed.iter().any(|&s| apart_deg(deg, s) <= TURNTABLE_TOLERANCE_DEG)
}

/// What of `run` lies outside what `survey` saw, one sentence each; empty when covered.
pub fn warnings(survey: &Survey, run: &RunConfig) -> Vec<String> {
    let mut out = Vec::new();
    let list = |v: &[f64]| v.iter().map(|x| format!("{x}")).collect::<Vec<_>>().join(", ");
    let uncovered: Vec<f64> = run
        .turntable_deg
        .iter()
        .copied()
        .filter(|&a| !covers_turntable(&survey.turntable_deg, a))
        .collect();
    if !uncovered.is_empty() {
        out.push(format!(
            "turntable {} deg: more than {TURNTABLE_TOLERANCE_DEG} deg from every angle the \
             map's survey saw ({} deg); the natural path associates nothing there and coasts \
             (survey those angles with a fiducial run and `testbed map build`)",
            list(&uncovered),
            list(&survey.turntable_deg)
        ));
    }
    let (lo, hi) = survey
        .stations_m
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &s| (lo.min(s), hi.max(s)));
    let outside: Vec<f64> = run
        .stations_m
        .iter()
        .copied()
        .filter(|&s| s < lo / STANDOFF_FACTOR || s > hi * STANDOFF_FACTOR)
        .collect();
    if lo.is_finite() && !outside.is_empty() {
        out.push(format!(
            "stand-off {} m: outside the map's survey ({lo} to {hi} m) by more than a factor \
             {STANDOFF_FACTOR}; its features were matched at other scales",
            list(&outside)
        ));
    }
    if !survey.lights_deg.is_empty() {
        let near = |a: f64, e: f64| {
            survey.lights_deg.iter().any(|&(sa, se)| {
                (sa - a).abs() <= LIGHT_TOLERANCE_DEG && (se - e).abs() <= LIGHT_TOLERANCE_DEG
            })
        };
        let lights = run
            .light_arm_deg
            .iter()
            .flat_map(|&a| run.light_elevation_deg.iter().map(move |&e| (a, e)));
        let other: Vec<String> =
            lights.clone().filter(|&(a, e)| !near(a, e)).map(|(a, e)| format!("{a}/{e}")).collect();
        if !other.is_empty() {
            let surveyed: Vec<String> =
                survey.lights_deg.iter().map(|(a, e)| format!("{a}/{e}")).collect();
            out.push(format!(
                "light arm/elevation {} deg: the map was surveyed under {} deg only; shadows \
                 move and descriptors change with the light, so expect fewer matches there",
                other.join(", "),
                surveyed.join(", ")
            ));
        }
        let beyond: Vec<String> = lights
            .filter(|&l| {
                survey
                    .lights_deg
                    .iter()
                    .all(|&s| SurveyLight::setting_angle(s, l).to_degrees() > LIGHT_LIMIT_DEG)
            })
            .map(|(a, e)| format!("{a}/{e}"))
            .collect();
        if !beyond.is_empty() {
            out.push(format!(
                "light arm/elevation {} deg: more than {LIGHT_LIMIT_DEG} deg from every \
                 surveyed light; the natural path uses no landmark there and coasts",
                beyond.join(", ")
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(stations: &[f64], turntable: &[f64], arms: &[f64], elevations: &[f64]) -> RunConfig {
        let mut c = testbed_config::Config::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml"),
        )
        .unwrap()
        .run;
        c.stations_m = stations.to_vec();
        c.turntable_deg = turntable.to_vec();
        c.light_arm_deg = arms.to_vec();
        c.light_elevation_deg = elevations.to_vec();
        c
    }

    #[test]
    fn a_run_inside_its_survey_is_covered_and_one_outside_is_told_where() {
        let text = std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml"),
        )
        .unwrap();
        let text = text.replacen("turntable_deg: [0]", "turntable_deg: [160, 200, 240, 280]", 1);
        let survey = Survey::from_config_yaml(&text).unwrap();
        assert_eq!(survey.turntable_deg, vec![160.0, 200.0, 240.0, 280.0]);
        assert_eq!(survey.lights_deg, vec![(40.0, 30.0)]);
        // Beside the surveyed angles, the same stand-offs and light: covered; 20 deg between
        // two surveyed ones is not.
        let inside = run(&[0.6, 0.2], &[150.0, 208.0, 290.0], &[40.0], &[30.0]);
        assert!(covers_turntable(&survey.turntable_deg, 290.0));
        assert!(!covers_turntable(&survey.turntable_deg, 220.0));
        assert!(covers_turntable(&[], 123.0), "no survey angles known: no refusal");
        assert!(warnings(&survey, &inside).is_empty(), "{:?}", warnings(&survey, &inside));
        // 0 and 60 deg (60 is 100 from 160; 0 is 80 from 280 across 360), 0.1 m, another light.
        let outside = run(&[0.3, 0.1], &[0.0, 60.0, 170.0], &[40.0, 80.0], &[30.0]);
        let w = warnings(&survey, &outside);
        assert_eq!(w.len(), 4, "{w:?}");
        assert!(w[0].starts_with("turntable 0, 60 deg"), "{}", w[0]);
        assert!(w[1].starts_with("stand-off 0.1 m"), "{}", w[1]);
        assert!(w[2].starts_with("light arm/elevation 80/30 deg"), "{}", w[2]);
        // 34 deg from the survey's 40 / 30: beyond the limit, the natural path coasts there.
        assert!(w[3].starts_with("light arm/elevation 80/30 deg: more than 30 deg"), "{}", w[3]);
        let near = run(&[0.3], &[160.0], &[50.0], &[12.0]);
        assert_eq!(warnings(&survey, &near).len(), 1, "20 deg away: fewer matches, not none");
        // A survey's config from before the light arm was a sweep axis.
        let old = "run: { stations_m: [0.3], turntable_deg: [0] }\nlight: { arm_angle_deg: 20, elevation_deg: 12 }\n";
        assert_eq!(Survey::from_config_yaml(old).unwrap().lights_deg, vec![(20.0, 12.0)]);
        assert_eq!(Survey::from_config_yaml("run: {}"), None);
    }

    #[test]
    fn a_landmark_s_light_term_is_the_angle_to_the_light_it_was_surveyed_under() {
        let config = testbed_config::Config::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml"),
        )
        .unwrap();
        let rig = Rig::from_config(&config.stage.geometry);
        let light = |arm: f64, el: f64| Light {
            level: 0.5,
            arm_rad: arm.to_radians(),
            elevation_rad: el.to_radians(),
        };
        // Landmark 0 surveyed under arm 40 / el 30 at turntable 0, landmark 1 at turntable 90;
        // landmark 2's light not recorded.
        let d = config.light.distance_m;
        let at = |l: &Light, t: f64| rig.light_position_body(l, d, t.to_radians());
        let surveyed =
            vec![vec![at(&light(40.0, 30.0), 0.0)], vec![at(&light(40.0, 30.0), 90.0)], vec![]];
        let lights = SurveyLights::new(surveyed, rig.clone(), d).unwrap();
        let frame = |arm: f64, el: f64, t: f64| lights.frame_light(&light(arm, el), t.to_radians());
        // Under its own light: 0, whatever the level.
        assert!(lights.angle_deg(&frame(40.0, 30.0, 0.0), 0) < 1e-6);
        assert!(lights.angle_deg(&frame(40.0, 30.0, 90.0), 1) < 1e-6);
        // Lower by 18 deg at the same arm: about 18 deg (the panel is far from the pivot).
        let lower = lights.angle_deg(&frame(40.0, 12.0, 0.0), 0);
        assert!((lower - 18.0).abs() < 1.5, "{lower}");
        // The arm moved round by the turntable's turn lights the body as the survey at
        // turntable 0 did (up to the pivot's offset from the centre): arm 130 at 90 deg is
        // near landmark 0's light, far from landmark 1's.
        let round = frame(130.0, 30.0, 90.0);
        let (near, far) = (lights.angle_deg(&round, 0), lights.angle_deg(&round, 1));
        assert!(near < 10.0 && far > 60.0, "{near} {far}");
        assert_eq!(lights.angle_deg(&round, 2), 0.0);
        assert_eq!(lights.angle_deg(&round, 7), 0.0);
        // A landmark surveyed under two is as near the frame as the nearer of the two, or
        // nearer where the frame's light lies between them (here: the turntable between two
        // surveyed angles).
        let both = |a: f64| vec![vec![at(&light(40.0, 30.0), 0.0), at(&light(40.0, 30.0), a)]];
        let wide = SurveyLights::new(both(90.0), rig.clone(), d).unwrap();
        assert!(wide.angle_deg(&round, 0) <= near + 1e-9);
        let both = SurveyLights::new(both(20.0), rig.clone(), d).unwrap();
        let halfway = lights.frame_light(&light(40.0, 30.0), 10f64.to_radians());
        let (from_one, from_both) = (lights.angle_deg(&halfway, 0), both.angle_deg(&halfway, 0));
        assert!(from_one > 5.0 && from_both < 0.6 * from_one, "{from_one} {from_both}");
        assert_eq!(SurveyLights::new(vec![vec![], vec![]], rig, 1.0), None);
    }
}
