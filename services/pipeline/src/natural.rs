//! What the detect and estimate daemons share about the detection path: which one runs, the
//! filter model it implies, and the natural map, loaded and checked against the config's body.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use testbed_config::Config;
use testbed_config::Mode;
use testbed_estimator::estimator::{Model, RepeatNoise, SurveyPoses};
use testbed_estimator::mekf::MekfParams;
use testbed_estimator::shared_off_survey::SharedOffSurvey;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::landmarks::LandmarkMap;
use testbed_scene::map_coverage::SurveyLights;
use testbed_scene::natural_map::NaturalMap;
use testbed_scene::rig::Rig;

/// How landmarks are detected and associated.
#[derive(Debug, Clone, PartialEq)]
pub enum Detection {
    /// ArUco markers: association by marker id.
    Aruco,
    /// ORB + KLT natural features against this map.
    Natural(PathBuf),
}

impl Detection {
    /// From the command line's `--mode` and `--map`, defaulting to `run.mode` and `natural.map`.
    pub fn resolve(config: &Config, mode: Option<Mode>, map: Option<&Path>) -> Detection {
        match mode.unwrap_or(config.run.mode) {
            Mode::Aruco => Detection::Aruco,
            Mode::Natural => Detection::Natural(
                map.map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from(&config.natural.map)),
            ),
        }
    }

    /// The `run.mode` this detection is.
    pub fn mode(&self) -> Mode {
        match self {
            Detection::Aruco => Mode::Aruco,
            Detection::Natural(_) => Mode::Natural,
        }
    }

    /// The filter's parameters on this path: natural landmarks carry their own pixel noise
    /// and need more of them per update (`natural.sigma_px`, `natural.min_accepted`).
    pub fn filter_params(&self, config: &Config) -> MekfParams {
        let mut params = MekfParams::from_config(&config.estimator);
        if let Detection::Natural(_) = self {
            params.sigma_pixel = config.natural.sigma_px;
            params.min_accepted = config.natural.min_accepted;
            // Natural landmarks are no coplanar quads: no flipped pose to refuse.
            params.min_accepted_wide = config.natural.min_accepted;
            params.shared_px = config.natural.shared_px;
        }
        params
    }

    /// The estimator's model on this path: the body's fiducial corners, or the natural map
    /// with its position error in every landmark's noise and its survey's lights.
    pub fn filter_model(&self, config: &Config) -> Result<Model> {
        let (map, map_sigma_m, survey_lights, survey_poses) = match self {
            Detection::Aruco => (
                LandmarkMap::from_body(&Body::from_config(&config.body)?),
                None,
                None,
                SurveyPoses::default(),
            ),
            Detection::Natural(path) => {
                let map = load_map(config, path)?;
                let rig = Rig::from_config(&config.stage.geometry);
                let of_landmark = map.survey_lights();
                let lights = SurveyLights::new(of_landmark, rig, config.light.distance_m);
                let poses = SurveyPoses(map.survey_views());
                let map_sigma_m = Some(config.natural.association.map_sigma_m);
                (map.landmark_map(), map_sigma_m, lights, poses)
            }
        };
        Ok(Model {
            params: self.filter_params(config),
            camera: Camera::from_config(&config.camera),
            map,
            map_sigma_m,
            feed_forward: config.estimator.stage_feed_forward,
            repeat: match self {
                Detection::Aruco => RepeatNoise::from_config(&config.estimator.repeat_noise),
                Detection::Natural(_) => RepeatNoise::natural(&config.natural),
            },
            survey_lights,
            survey_poses,
            shared_off_survey: match self {
                Detection::Aruco => None,
                Detection::Natural(_) => SharedOffSurvey::natural(&config.natural),
            },
        })
    }
}

/// Read a natural map and refuse one built for another body.
pub fn load_map(config: &Config, path: &Path) -> Result<NaturalMap> {
    let map = NaturalMap::read(path).with_context(|| {
        format!(
            "loading the natural map (build one with `testbed map build --from RUN_DIR --out {}`)",
            path.display()
        )
    })?;
    map.check_body(path, config.body.semi_axes_m, config.simulator.render.surface_seed)?;
    Ok(map)
}
