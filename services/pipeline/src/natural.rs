//! What the detect and estimate daemons share on the natural path: which detection mode runs,
//! and the natural map, loaded and checked against the config's body.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use testbed_core::config::Mode;
use testbed_core::mekf::MekfParams;
use testbed_core::natural_map::NaturalMap;
use testbed_core::Config;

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
}

impl Detection {
    /// The filter's parameters on this path: natural landmarks carry their own pixel noise
    /// and need more of them per update (`natural.sigma_px`, `natural.min_accepted`).
    pub fn filter_params(&self, config: &Config) -> MekfParams {
        let mut params = MekfParams::from_config(&config.estimator);
        if let Detection::Natural(_) = self {
            params.sigma_pixel = config.natural.sigma_px;
            params.min_accepted = config.natural.min_accepted;
        }
        params
    }

    /// The same choice as `testbed daemon detect|estimate` arguments.
    pub fn daemon_args(&self) -> Vec<String> {
        match self {
            Detection::Aruco => vec!["--mode".into(), "aruco".into()],
            Detection::Natural(map) => {
                vec!["--mode".into(), "natural".into(), "--map".into(), map.display().to_string()]
            }
        }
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
