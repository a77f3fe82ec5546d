//! Whether a natural map covers a run: what its survey saw against what the run will ask of
//! it, checked before the run starts. A map holds only the features its survey saw, as they
//! looked under its light: a turntable angle the survey never came near shows landmarks the
//! map does not have, a stand-off far outside the survey's sees them at scales it never
//! matched, and another light moves shadows and changes the descriptors. The natural filter
//! then starves or coasts there; the run is told up front.

use nalgebra::Vector3;
use serde_yaml_ng::Value;

use crate::config::RunConfig;
use crate::lighting::{angle, Light};
use crate::rig::Rig;

/// A turntable angle within this of a surveyed one is covered: binary descriptors (ORB) still
/// match over about this much change of viewpoint out of the image plane.
pub const TURNTABLE_TOLERANCE_DEG: f64 = 20.0;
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

/// Where the survey's light came from as the body saw it: each surveyed light (arm setting
/// and turntable angle together) as a direction from the body's centre, as the natural map
/// keeps them ([`crate::natural_map::ByLight`]). A run's light is as far from the survey's as
/// the nearest of these: the same arm at another turntable angle can light the body as the
/// survey did.
#[derive(Debug, Clone, PartialEq)]
pub struct SurveyLights {
    rig: Rig,
    distance_m: f64,
    directions: Vec<Vector3<f64>>,
}

impl SurveyLights {
    /// `None` when the survey did not record its light. A frame's light is placed with the
    /// run's rig geometry and light distance: one rig surveys and runs.
    pub fn new(
        directions: impl IntoIterator<Item = Vector3<f64>>,
        rig: Rig,
        distance_m: f64,
    ) -> Option<SurveyLights> {
        let directions: Vec<_> = directions.into_iter().map(|d| d.normalize()).collect();
        (!directions.is_empty()).then_some(SurveyLights { rig, distance_m, directions })
    }

    /// The angle (deg) between `light` at `turntable_rad` and the nearest surveyed light
    /// direction, seen from the body's centre.
    pub fn angle_deg(&self, light: &Light, turntable_rad: f64) -> f64 {
        let d = self.rig.light_position_body(light, self.distance_m, turntable_rad);
        self.directions.iter().map(|s| angle(&d, s)).fold(f64::INFINITY, f64::min).to_degrees()
    }
}

/// Smallest angle between two turntable settings (deg).
fn apart_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

/// What of `run` lies outside what `survey` saw, one sentence each; empty when covered.
pub fn warnings(survey: &Survey, run: &RunConfig) -> Vec<String> {
    let mut out = Vec::new();
    let list = |v: &[f64]| v.iter().map(|x| format!("{x}")).collect::<Vec<_>>().join(", ");
    let uncovered: Vec<f64> = run
        .turntable_deg
        .iter()
        .copied()
        .filter(|&a| {
            survey.turntable_deg.iter().all(|&s| apart_deg(a, s) > TURNTABLE_TOLERANCE_DEG)
        })
        .collect();
    if !uncovered.is_empty() {
        out.push(format!(
            "turntable {} deg: more than {TURNTABLE_TOLERANCE_DEG} deg from every angle the \
             map's survey saw ({} deg); landmarks that face the camera there may not be in the \
             map (survey those angles with a fiducial run and `testbed map build`)",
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
        let other: Vec<String> = run
            .light_arm_deg
            .iter()
            .flat_map(|&a| run.light_elevation_deg.iter().map(move |&e| (a, e)))
            .filter(|&(a, e)| !near(a, e))
            .map(|(a, e)| format!("{a}/{e}"))
            .collect();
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
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(stations: &[f64], turntable: &[f64], arms: &[f64], elevations: &[f64]) -> RunConfig {
        let mut c = crate::Config::load(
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
        // Between and beside the surveyed angles, the same stand-offs and light: covered.
        let inside = run(&[0.6, 0.2], &[145.0, 220.0, 300.0], &[40.0], &[30.0]);
        assert!(warnings(&survey, &inside).is_empty(), "{:?}", warnings(&survey, &inside));
        // 0 and 60 deg (60 is 100 from 160; 0 is 80 from 280 across 360), 0.1 m, another light.
        let outside = run(&[0.3, 0.1], &[0.0, 60.0, 170.0], &[40.0, 80.0], &[30.0]);
        let w = warnings(&survey, &outside);
        assert_eq!(w.len(), 3, "{w:?}");
        assert!(w[0].starts_with("turntable 0, 60 deg"), "{}", w[0]);
        assert!(w[1].starts_with("stand-off 0.1 m"), "{}", w[1]);
        assert!(w[2].starts_with("light arm/elevation 80/30 deg"), "{}", w[2]);
        // A survey's config from before the light arm was a sweep axis.
        let old = "run: { stations_m: [0.3], turntable_deg: [0] }\nlight: { arm_angle_deg: 20, elevation_deg: 12 }\n";
        assert_eq!(Survey::from_config_yaml(old).unwrap().lights_deg, vec![(20.0, 12.0)]);
        assert_eq!(Survey::from_config_yaml("run: {}"), None);
    }

    #[test]
    fn a_light_is_as_far_from_the_survey_as_the_nearest_surveyed_direction() {
        let config = crate::Config::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml"),
        )
        .unwrap();
        let rig = Rig::from_config(&config.stage.geometry);
        let light = |arm: f64, el: f64| Light {
            level: 0.5,
            arm_rad: arm.to_radians(),
            elevation_rad: el.to_radians(),
        };
        // Surveyed under arm 40 / el 30 at turntable 0 and 90 deg.
        let d = config.light.distance_m;
        let surveyed =
            [0.0, 90f64.to_radians()].map(|t| rig.light_position_body(&light(40.0, 30.0), d, t));
        let lights = SurveyLights::new(surveyed, rig, d).unwrap();
        // The surveyed setting, at either surveyed angle: 0.
        assert!(lights.angle_deg(&light(40.0, 30.0), 0.0) < 1e-6);
        assert!(lights.angle_deg(&light(40.0, 30.0), 90f64.to_radians()) < 1e-6);
        // Lower by 18 deg at the same arm: about 18 deg (the panel is far from the pivot).
        let lower = lights.angle_deg(&light(40.0, 12.0), 0.0);
        assert!((lower - 18.0).abs() < 1.5, "{lower}");
        // The arm moved by the turntable's step lights the body as a surveyed angle did.
        // (The turntable turns the body: a light 90 deg further round at 90 deg sees the
        // body as the surveyed light at 0 did, up to the pivot's offset from the centre.)
        let round = lights.angle_deg(&light(130.0, 30.0), 90f64.to_radians());
        let other = lights.angle_deg(&light(130.0, 30.0), 0.0);
        assert!(round < other, "{round} {other}");
        assert_eq!(SurveyLights::new([], Rig::from_config(&config.stage.geometry), 1.0), None);
    }
}
