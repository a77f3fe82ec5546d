//! The sweep schedule from `run:`: for each light level, turntable angle and station, in that
//! nesting, the stage pose and the time the stage needs to get there.

use testbed_core::config::{AxisConfig, Config};
use testbed_core::geometry::Pose;
use testbed_core::rig::Rig;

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
    /// Time to move here from the previous station and settle (s); 0 for the first.
    pub move_s: f64,
}

/// Duration of a trapezoidal (or, when too short to reach `v`, triangular) move.
pub fn move_duration(distance: f64, v: f64, a: f64) -> f64 {
    let d = distance.abs();
    if d == 0.0 {
        0.0
    } else if d >= v * v / a {
        d / v + v / a
    } else {
        2.0 * (d / a).sqrt()
    }
}

fn axis_time(axis: &AxisConfig, from: f64, to: f64) -> f64 {
    // Unidirectional approach: a move against the approach direction overshoots and returns.
    let forward = match axis.approach.direction {
        testbed_core::config::Direction::Positive => to >= from,
        testbed_core::config::Direction::Negative => to <= from,
    };
    if forward {
        move_duration(to - from, axis.max_speed, axis.acceleration)
    } else {
        let o = axis.approach.overshoot;
        move_duration((to - from).abs() + o, axis.max_speed, axis.acceleration) + move_duration(o, axis.max_speed, axis.acceleration)
    }
}

pub fn stations(config: &Config) -> Vec<Station> {
    let rig = Rig::from_config(&config.stage.geometry);
    let mut out: Vec<Station> = Vec::new();
    for &light in &config.run.light_levels {
        for &tt_deg in &config.run.turntable_deg {
            for &d in &config.run.stations_m {
                let rail = rig.rail_for_standoff(d);
                let tt = tt_deg.to_radians();
                let move_s = out.last().map_or(0.0, |prev| {
                    let rail_t = axis_time(&config.stage.rail, prev.rail_m, rail);
                    let tt_t = axis_time(&config.stage.turntable, prev.turntable_rad, tt);
                    rail_t.max(tt_t) + config.stage.settle_s
                });
                out.push(Station {
                    index: out.len() as u32,
                    light_level: light,
                    turntable_rad: tt,
                    standoff_m: d,
                    rail_m: rail,
                    pose: rig.camera_pose(rail, tt),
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
    fn trapezoid_and_triangle_durations() {
        // 0.1 m at 0.02 m/s, 0.05 m/s^2: 0.4 s ramps, 4.6 s cruise... d/v + v/a = 5.4 s.
        assert!((move_duration(0.1, 0.02, 0.05) - 5.4).abs() < 1e-12);
        // Too short to reach cruise speed: accelerate half way, decelerate the rest.
        assert!((move_duration(0.004, 0.02, 0.05) - 2.0 * (0.004f64 / 0.05).sqrt()).abs() < 1e-12);
        assert_eq!(move_duration(0.0, 0.02, 0.05), 0.0);
    }
}
