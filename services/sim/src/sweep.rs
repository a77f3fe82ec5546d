//! The sweep schedule from `run:`: for each light level, turntable angle and station, in that
//! nesting, the stage pose and the time the stage needs to get there.

use testbed_core::config::{Approach, AxisConfig, Config};
use testbed_core::geometry::Pose;
use testbed_core::rig::Rig;
use testbed_stage::axis::AxisSpec;
use testbed_stage::io::Dir;

#[derive(Debug, Clone, PartialEq)]
pub struct Station {
    /// Index in visiting order.
    pub index: u32,
    pub light_level: f64,
    pub turntable_rad: f64,
    pub standoff_m: f64,
    pub rail_m: f64,
    /// The camera pose the stage commands (truth for a perfect stage).
    pub pose: Pose,
    /// Where the camera really is (`simulator.as_built`): what the simulator observes from.
    pub actual: Pose,
    /// Time to move here from the previous station and settle (s); 0 for the first.
    pub move_s: f64,
}

/// Duration of a move on one axis by the stage's own plan (unidirectional approach included),
/// the last move having run in the approach direction (as every station's does).
fn axis_time(axis: &AxisConfig, name: &'static str, from: f64, to: f64) -> f64 {
    let spec = AxisSpec::new(name, "", axis);
    let steps = |x: f64| (x / spec.step).round() as i64;
    let last = match axis.approach.direction {
        Approach::Negative => Dir::Negative,
        Approach::Positive | Approach::Direct => Dir::Positive,
    };
    spec.move_duration(steps(from), Some(last), steps(to))
}

/// Time to move the stage between (rail m, turntable rad) readings, both axes at once, and
/// settle.
pub fn move_time(config: &Config, from: (f64, f64), to: (f64, f64)) -> f64 {
    let rail_t = axis_time(&config.stage.rail, "rail", from.0, to.0);
    let tt_t = axis_time(&config.stage.turntable, "turntable", from.1, to.1);
    rail_t.max(tt_t) + config.stage.settle_s
}

pub fn stations(config: &Config) -> Vec<Station> {
    let rig = Rig::from_config(&config.stage.geometry);
    let built = Rig::from_config(&config.true_geometry());
    let mut out: Vec<Station> = Vec::new();
    for &light in &config.run.light_levels {
        for &tt_deg in &config.run.turntable_deg {
            for &d in &config.run.stations_m {
                let rail = rig.rail_for_standoff(d);
                let tt = tt_deg.to_radians();
                let move_s = out.last().map_or(0.0, |prev| {
                    move_time(config, (prev.rail_m, prev.turntable_rad), (rail, tt))
                });
                out.push(Station {
                    index: out.len() as u32,
                    light_level: light,
                    turntable_rad: tt,
                    standoff_m: d,
                    rail_m: rail,
                    pose: rig.camera_pose(rail, tt),
                    actual: built.camera_pose(rail, tt),
                    move_s,
                });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moves_toward_the_body_take_one_trapezoid() {
        let c = Config::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config.yaml"
        )))
        .unwrap();
        let s = stations(&c);
        // 0.6 m -> 0.5 m stand-off: the rail advances 0.1 m in the approach direction,
        // 0.1/0.02 + 0.02/0.05 = 5.4 s, plus the settle time.
        assert!((s[1].move_s - (5.4 + c.stage.settle_s)).abs() < 1e-6, "{}", s[1].move_s);
        assert_eq!(s[0].move_s, 0.0);
    }
}
