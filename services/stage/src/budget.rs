//! The ground-truth error budget from config: what each term of the stage contributes to the
//! camera pose the CSV calls truth. The drive's repeatable errors come from the design's
//! expectations in config (`stage.<axis>.drive_error`, measured on the rig); homing
//! repeatability and residual backlash are measured on the simulated stage built from the same
//! config (on the rig, measure them with a dial indicator: README, "The stage and its truth").
//!
//! Every term is a 1-sigma of one of four things, which is how it enters the truth's
//! covariance (`testbed_scene::truth::TruthModel`): the camera's position along the rail, the
//! table's angle, and the rig geometry's position and attitude.

use std::f64::consts::SQRT_2;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use testbed_config::Approach;
use testbed_config::Config;
use testbed_scene::truth::TruthModel;

use crate::axis::AxisSpec;
use crate::motion::HomingMode;
use crate::Stage;

/// What a term is an error of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Enters {
    /// The camera's position along the rail (m).
    Rail,
    /// The table's angle (rad): at the camera, a lateral error of angle x stand-off.
    Table,
    /// The camera's position from the rig geometry (m, RSS over three axes).
    GeometryPosition,
    /// The camera's attitude from the rig geometry (rad, RSS over three axes).
    GeometryAttitude,
    /// Shown for comparison, in the rail's metres; in no total.
    Comparison,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Term {
    pub source: String,
    /// 1-sigma in the unit of `enters` (m or rad); a geometry position's at the farthest
    /// station.
    pub sigma: f64,
    /// A geometry position's 1-sigma at the nearest station, where it is smaller.
    pub near: Option<f64>,
    pub enters: Enters,
    pub how: String,
}

/// Carriage positions at commanded rail position `at` after each of `n` homings, each
/// started from a random place on the rail (motor released and the carriage pushed there),
/// each with its own draws of the switch.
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
    let seed = config.simulator.stage.seed;
    let mut stage = Stage::simulated(config, 0.0, seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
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

/// Largest difference between the positions reached at the same commanded position coming
/// from below and from above, over a few positions, with the given approach.
pub fn approach_spread(
    config: &Config,
    approach: Approach,
    table: bool,
) -> Result<f64, crate::StageError> {
    let mut c = config.clone();
    let axis_config = if table { &mut c.stage.turntable } else { &mut c.stage.rail };
    axis_config.approach.direction = approach;
    let overshoot = 2.0 * axis_config.approach.overshoot;
    let mut stage = Stage::simulated(&c, 0.0, c.simulator.stage.seed)?;
    let (axis, travel) = if table {
        (&mut stage.turntable, c.stage.turntable.travel)
    } else {
        (&mut stage.rail, c.stage.rail.travel)
    };
    axis.home(HomingMode::TwoSpeed)?;
    let mut worst: f64 = 0.0;
    for k in 1..=5 {
        let target = travel * k as f64 / 6.0;
        let mut reached = [0.0; 2];
        for (i, from) in [target - overshoot, target + overshoot].into_iter().enumerate() {
            axis.move_to(from)?;
            axis.move_to(target)?;
            reached[i] = stage.sim.as_ref().map_or(f64::NAN, |s| {
                if table {
                    s.turntable.truth().carriage
                } else {
                    s.rail.truth().carriage
                }
            });
        }
        worst = worst.max((reached[0] - reached[1]).abs());
    }
    Ok(worst)
}

fn std_dev(x: &[f64]) -> f64 {
    let m = x.iter().sum::<f64>() / x.len() as f64;
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() as f64 - 1.0).max(1.0)).sqrt()
}

/// The homing the config asks for, in words.
fn homing_kind(c: &testbed_config::AxisConfig) -> String {
    match c.homing.trigger_phase {
        Some(p) => format!("stepper-phase, trigger phase {p} of {}", 4 * c.microsteps),
        None => "the switch alone".into(),
    }
}

pub fn terms(config: &Config) -> Result<Vec<Term>, crate::StageError> {
    let (near, far) = stand_offs(config);
    let (r, t) = (&config.stage.rail, &config.stage.turntable);
    let rail = AxisSpec::new("rail", "m", r);
    let table = AxisSpec::new("turntable", "rad", t);
    let full = |spec: &AxisSpec| spec.step * spec.config.microsteps as f64;
    let n = 20;
    let mut out = vec![
        Term {
            source: "rail step resolution".into(),
            sigma: rail.step,
            near: None,
            enters: Enters::Comparison,
            how: format!(
                "one microstep ({} x {}, {} mm per rev); the truth uses the step count: not in \
                 the total",
                r.steps_per_rev,
                r.microsteps,
                r.unit_per_rev * 1e3
            ),
        },
        Term {
            source: "rail homing repeatability".into(),
            sigma: std_dev(&homing_positions(config, HomingMode::TwoSpeed, n, 0.1)?),
            near: None,
            enters: Enters::Rail,
            how: format!(
                "simulated: {n} homings from random places, each its own switch draw ({})",
                homing_kind(r)
            ),
        },
        Term {
            source: "rail homing, fast pass only".into(),
            sigma: std_dev(&homing_positions(config, HomingMode::FastOnly, n, 0.1)?),
            near: None,
            enters: Enters::Comparison,
            how: "simulated, for comparison: not in the total".into(),
        },
        Term {
            source: "rail residual backlash after unidirectional approach".into(),
            sigma: approach_spread(config, r.approach.direction, false)?,
            near: None,
            enters: Enters::Rail,
            how: format!(
                "simulated, worst of 5 positions approached from both sides (backlash {} um)",
                config.simulator.stage.rail.backlash * 1e6
            ),
        },
        Term {
            source: "rail microstep accuracy".into(),
            sigma: r.drive_error.microstep * full(&rail) / SQRT_2,
            near: None,
            enters: Enters::Rail,
            how: format!(
                "stage.rail.drive_error.microstep = {} of a {:.0} um full step, RMS over positions",
                r.drive_error.microstep,
                full(&rail) * 1e6
            ),
        },
        Term {
            source: "rail screw, once per motor revolution".into(),
            sigma: r.drive_error.per_motor_rev / SQRT_2,
            near: None,
            enters: Enters::Rail,
            how: format!(
                "stage.rail.drive_error.per_motor_rev = {} um amplitude, RMS over positions",
                r.drive_error.per_motor_rev * 1e6
            ),
        },
        Term {
            source: "turntable homing repeatability".into(),
            sigma: std_dev(&turntable_homing_positions(config, n, 0.0)?),
            near: None,
            enters: Enters::Table,
            how: format!(
                "simulated: {n} homings from random places ({}; a microstep is {:.5} deg)",
                homing_kind(t),
                table.step.to_degrees()
            ),
        },
        Term {
            source: "turntable residual backlash after unidirectional approach".into(),
            sigma: approach_spread(config, t.approach.direction, true)?,
            near: None,
            enters: Enters::Table,
            how: format!(
                "simulated, worst of 5 angles approached from both sides (backlash {:.3} deg)",
                config.simulator.stage.turntable.backlash.to_degrees()
            ),
        },
        Term {
            source: "turntable microstep accuracy".into(),
            sigma: t.drive_error.microstep * full(&table) / SQRT_2,
            near: None,
            enters: Enters::Table,
            how: format!(
                "stage.turntable.drive_error.microstep = {} of a {:.4} deg full step at the \
                 table, RMS over angles",
                t.drive_error.microstep,
                full(&table).to_degrees()
            ),
        },
        Term {
            source: "turntable reduction, once per motor revolution".into(),
            sigma: t.drive_error.per_motor_rev / SQRT_2,
            near: None,
            enters: Enters::Table,
            how: format!(
                "stage.turntable.drive_error.per_motor_rev = {:.5} deg amplitude (the worm), \
                 RMS over angles",
                t.drive_error.per_motor_rev.to_degrees()
            ),
        },
    ];
    let g = &config.stage.geometry;
    match &g.calibrated {
        Some(c) => {
            out.push(Term {
                source: "rig geometry, calibrated: position".into(),
                sigma: c.position_sigma_m,
                near: None,
                enters: Enters::GeometryPosition,
                how: format!(
                    "calibrate rig at {} ({}): largest camera-position 1-sigma over its views \
                     and the run's stations (the table's once-per-turn error included)",
                    c.at, c.views
                ),
            });
            out.push(Term {
                source: "rig geometry, calibrated: attitude".into(),
                sigma: c.attitude_sigma_deg.to_radians(),
                near: None,
                enters: Enters::GeometryAttitude,
                how: "the same, the camera's attitude (not in the position total)".into(),
            });
        }
        None => {
            let angle = g.angle_sigma_deg.to_radians();
            out.push(Term {
                source: "rig angles by hand: attitude".into(),
                // The camera's mounting (three axes) and the rail's direction (two), which
                // the camera's axes follow.
                sigma: angle * 5f64.sqrt(),
                near: None,
                enters: Enters::GeometryAttitude,
                how: format!(
                    "stage.geometry.angle_sigma_deg = {} per axis: the mounting's three and the \
                     rail's two (not in the position total)",
                    g.angle_sigma_deg
                ),
            });
            out.push(Term {
                source: "rail direction by hand: lateral at the farthest station".into(),
                sigma: angle * 2f64.sqrt() * far,
                near: Some(angle * 2f64.sqrt() * near),
                enters: Enters::GeometryPosition,
                how: format!("its two angles x {far} m"),
            });
            out.push(Term {
                source: "mount offset".into(),
                sigma: g.mount_offset_sigma_m * 3f64.sqrt(),
                near: None,
                enters: Enters::GeometryPosition,
                how: format!(
                    "stage.geometry.mount_offset_sigma_m = {} per axis, all three (measured by \
                     hand; `testbed calibrate rig` measures the geometry from the body)",
                    g.mount_offset_sigma_m
                ),
            });
            out.push(Term {
                source: "turntable, once per table revolution".into(),
                sigma: g.turntable_error_sigma_deg.to_radians(),
                near: None,
                enters: Enters::Table,
                how: format!(
                    "stage.geometry.turntable_error_sigma_deg = {} (the wheel off its bearing's \
                     centre; `calibrate rig` fits it)",
                    g.turntable_error_sigma_deg
                ),
            });
        }
    }
    Ok(out)
}

/// The run's nearest and farthest stand-offs (m).
fn stand_offs(config: &Config) -> (f64, f64) {
    let s = &config.run.stations_m;
    (s.iter().cloned().fold(f64::MAX, f64::min), s.iter().cloned().fold(0.0, f64::max))
}

/// The terms' root-sum-squares per kind: what the analysis adds to the estimate's covariance.
pub fn truth_model(config: &Config, terms: &[Term]) -> TruthModel {
    let rss = |kind: Enters, near: bool| {
        terms
            .iter()
            .filter(|t| t.enters == kind)
            .map(|t| if near { t.near.unwrap_or(t.sigma) } else { t.sigma }.powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let (near, far) = stand_offs(config);
    TruthModel {
        rail_sigma_m: rss(Enters::Rail, false),
        table_sigma_rad: rss(Enters::Table, false),
        geometry_position_sigma_m: [
            rss(Enters::GeometryPosition, true),
            rss(Enters::GeometryPosition, false),
        ],
        standoffs_m: [near, far],
        geometry_attitude_sigma_rad: rss(Enters::GeometryAttitude, false),
    }
}

/// The terms as a table of camera-position 1-sigmas at stand-off `far` (the table's angle
/// times it), with their root-sum-square total.
pub fn to_table(terms: &[Term], far: f64) -> String {
    let mut s = format!("{:<56} {:>10}  {}\n", "source", "um", "how");
    let mut total = 0.0;
    for t in terms {
        let at_camera = match t.enters {
            Enters::Table => t.sigma * far,
            Enters::GeometryAttitude => {
                s += &format!(
                    "{:<56} {:>10}  {} ({:.5} deg)\n",
                    t.source,
                    "-",
                    t.how,
                    t.sigma.to_degrees()
                );
                continue;
            }
            _ => t.sigma,
        };
        s += &format!("{:<56} {:>10.2}  {}\n", t.source, at_camera * 1e6, t.how);
        if t.enters != Enters::Comparison {
            total += at_camera * at_camera;
        }
    }
    s += &format!(
        "{:<56} {:>10.2}  root sum square at the farthest station, {far} m (table angles x {far} m)\n",
        "total",
        total.sqrt() * 1e6
    );
    s
}
