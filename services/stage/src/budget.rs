//! The ground-truth error budget from config: what each term of the stage contributes to the
//! camera position the CSV calls truth. Step resolution and the mount offset come straight
//! from config; homing repeatability and residual backlash are measured on the simulated
//! stage built from the same config (on the rig, measure them with a dial indicator).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use testbed_core::config::Approach;
use testbed_core::Config;

use crate::motion::HomingMode;
use crate::Stage;

#[derive(Debug, Clone, PartialEq)]
pub struct Term {
    pub source: String,
    /// 1-sigma, or the bound where `how` says so (m, at the camera).
    pub value_m: f64,
    pub how: String,
}

/// Carriage positions at commanded rail position `at` after each of `n` homings, each
/// started from a random place on the rail (motor released and the carriage pushed there).
pub fn homing_positions(
    config: &Config,
    mode: HomingMode,
    n: usize,
    at: f64,
) -> Result<Vec<f64>, crate::StageError> {
    homings(config, mode, n, at, false)
}

/// The same for the turntable (angles).
pub fn turntable_homing_positions(
    config: &Config,
    n: usize,
    at: f64,
) -> Result<Vec<f64>, crate::StageError> {
    homings(config, HomingMode::TwoSpeed, n, at, true)
}

fn homings(
    config: &Config,
    mode: HomingMode,
    n: usize,
    at: f64,
    table: bool,
) -> Result<Vec<f64>, crate::StageError> {
    let mut stage = Stage::simulated(config, 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(config.simulator.stage.seed);
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        stage.disable();
        let (axis, travel) = if table {
            (&mut stage.turntable, config.stage.turntable.travel)
        } else {
            (&mut stage.rail, config.stage.rail.travel)
        };
        let start = rng.random_range(0.01 * travel..travel);
        if let Some(sim) = &stage.sim {
            if table {
                sim.turntable.push(start)
            } else {
                sim.rail.push(start)
            }
        }
        axis.home(mode)?;
        axis.move_to(at)?;
        out.push(stage.sim().map_or(f64::NAN, |s| {
            if table {
                s.turntable.truth().carriage
            } else {
                s.rail.truth().carriage
            }
        }));
    }
    Ok(out)
}

/// Largest difference between the carriage positions reached at the same commanded position
/// coming from below and from above, over a few positions, with the given approach.
pub fn approach_spread(config: &Config, approach: Approach) -> Result<f64, crate::StageError> {
    let mut c = config.clone();
    c.stage.rail.approach.direction = approach;
    let mut stage = Stage::simulated(&c, 0.0);
    stage.rail.home(HomingMode::TwoSpeed)?;
    let travel = c.stage.rail.travel;
    let mut worst: f64 = 0.0;
    for k in 1..=5 {
        let target = travel * k as f64 / 6.0;
        let mut reached = [0.0; 2];
        for (i, from) in [target - 0.05, target + 0.05].into_iter().enumerate() {
            stage.rail.move_to(from)?;
            stage.rail.move_to(target)?;
            reached[i] = stage.sim().map_or(f64::NAN, |s| s.rail.truth().carriage);
        }
        worst = worst.max((reached[0] - reached[1]).abs());
    }
    Ok(worst)
}

fn std_dev(x: &[f64]) -> f64 {
    let m = x.iter().sum::<f64>() / x.len() as f64;
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() as f64 - 1.0).max(1.0)).sqrt()
}

pub fn terms(config: &Config) -> Result<Vec<Term>, crate::StageError> {
    let rail = crate::axis::AxisSpec::new("rail", "m", &config.stage.rail);
    let table = crate::axis::AxisSpec::new("turntable", "rad", &config.stage.turntable);
    let far = config.run.stations_m.iter().cloned().fold(0.0, f64::max);
    let r = &config.stage.rail;
    let mut out = vec![
        Term {
            source: "rail step resolution".into(),
            value_m: rail.step,
            how: format!(
                "one microstep ({} x {}, {} mm per rev); the truth uses the step count",
                r.steps_per_rev,
                r.microsteps,
                r.unit_per_rev * 1e3
            ),
        },
        Term {
            source: "turntable step, lateral at the farthest station".into(),
            value_m: table.step * far,
            how: format!("{:.4} deg per microstep x {far} m", table.step.to_degrees()),
        },
    ];
    let two = homing_positions(config, HomingMode::TwoSpeed, 20, 0.1)?;
    let fast = homing_positions(config, HomingMode::FastOnly, 20, 0.1)?;
    out.push(Term {
        source: "homing repeatability, two-speed".into(),
        value_m: std_dev(&two),
        how: "simulated: 20 homings from random places (measure on the rig)".into(),
    });
    let table_homes = turntable_homing_positions(config, 20, 0.0)?;
    out.push(Term {
        source: "turntable homing repeatability, lateral".into(),
        value_m: std_dev(&table_homes) * far,
        how: format!(
            "simulated: 20 homings, {:.4} deg x {far} m (a microstep is {:.4} deg)",
            std_dev(&table_homes).to_degrees(),
            table.step.to_degrees()
        ),
    });
    out.push(Term {
        source: "homing repeatability, fast pass only".into(),
        value_m: std_dev(&fast),
        how: "simulated, for comparison (not in the total)".into(),
    });
    out.push(Term {
        source: "residual backlash after unidirectional approach".into(),
        value_m: approach_spread(config, config.stage.rail.approach.direction)?,
        how: format!(
            "simulated, worst of 5 positions approached from both sides (backlash {} um)",
            config.simulator.stage.rail.backlash * 1e6
        ),
    });
    out.push(match &config.stage.geometry.calibrated {
        Some(c) => Term {
            source: "rig geometry, calibrated".into(),
            value_m: c.position_sigma_m,
            how: format!(
                "calibrate rig at {} ({}): largest camera-position 1-sigma over its views and \
                 the run's stations",
                c.at, c.views
            ),
        },
        None => Term {
            source: "mount offset".into(),
            value_m: config.stage.geometry.mount_offset_sigma_m * 3f64.sqrt(),
            how: format!(
                "stage.geometry.mount_offset_sigma_m = {} per axis, all three (measured by \
                 hand; `testbed calibrate rig` measures the geometry from the body)",
                config.stage.geometry.mount_offset_sigma_m
            ),
        },
    });
    Ok(out)
}

/// The terms as a table with their root-sum-square total (comparison rows excluded).
pub fn to_table(terms: &[Term]) -> String {
    let mut s = format!("{:<50} {:>10}  {}\n", "source", "um", "how");
    let mut total = 0.0;
    for t in terms {
        s += &format!("{:<50} {:>10.2}  {}\n", t.source, t.value_m * 1e6, t.how);
        if !t.how.contains("not in the total") {
            total += t.value_m * t.value_m;
        }
    }
    s += &format!("{:<50} {:>10.2}  root sum square\n", "total", total.sqrt() * 1e6);
    s
}
