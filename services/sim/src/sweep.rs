//! The sweep schedule from `run:`: for each light setting (arm azimuth, elevation, level),
//! turntable angle and station, in that nesting, the stage pose and the time the stage needs
//! to get there. The stations run as listed, then back, then as listed again (a serpentine):
//! a sweep never jumps from the last station to the first, a long move whose fed-forward
//! uncertainty (2% of it) the far station's frames would have to undo.

use testbed_config::Light;
use testbed_config::{Approach, AxisConfig, Config};
use testbed_scene::geometry::Pose;
use testbed_scene::rig::Rig;
use testbed_stage::axis::AxisSpec;
use testbed_stage::io::Dir;

#[derive(Debug, Clone, PartialEq)]
pub struct Station {
    /// Index in visiting order.
    pub index: u32,
    pub light: Light,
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
    let forth = &config.run.stations_m;
    let back: Vec<f64> = forth.iter().rev().copied().collect();
    let mut block = 0;
    for light in config.run.lights() {
        for &tt_deg in &config.run.turntable_deg {
            let stations = if block % 2 == 0 { forth } else { &back };
            block += 1;
            for &d in stations {
                let rail = rig.rail_for_standoff(d);
                let tt = tt_deg.to_radians();
                let move_s = out.last().map_or(0.0, |prev| {
                    move_time(config, (prev.rail_m, prev.turntable_rad), (rail, tt))
                });
                out.push(Station {
                    index: out.len() as u32,
                    light,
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

    #[test]
    fn the_arm_is_the_outermost_axis_and_every_station_carries_its_light() {
        let mut c = Config::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config.yaml"
        )))
        .unwrap();
        c.run.light_arm_deg = vec![20.0, 80.0];
        c.run.light_elevation_deg = vec![12.0, 30.0];
        c.run.light_levels = vec![1.0, 0.5];
        c.run.turntable_deg = vec![0.0, 90.0];
        let s = stations(&c);
        let per_light = 2 * c.run.stations_m.len();
        assert_eq!(s.len(), 8 * per_light);
        // The arm changes once, halfway; the elevation twice; the level at every light.
        let changes =
            |f: &dyn Fn(&Station) -> f64| s.windows(2).filter(|w| f(&w[0]) != f(&w[1])).count();
        assert_eq!(changes(&|s| s.light.arm_rad), 1);
        assert_eq!(changes(&|s| s.light.elevation_rad), 3);
        assert_eq!(changes(&|s| s.light.level), 7);
        assert_eq!(s[4 * per_light].light.arm_rad, 80f64.to_radians());
        assert_eq!(s[per_light].light.level, 0.5);
        // A serpentine: every other block runs near to far, so no move jumps the rail back.
        let n = c.run.stations_m.len();
        assert_eq!(s[n - 1].standoff_m, s[n].standoff_m);
        assert_eq!(s[2 * n - 1].standoff_m, c.run.stations_m[0]);
        let longest = s.windows(2).map(|w| (w[1].rail_m - w[0].rail_m).abs()).fold(0.0, f64::max);
        assert!(longest < 0.1 + 1e-9, "a rail move of {longest} m");
        assert!(s.iter().enumerate().all(|(k, st)| st.index as usize == k));
    }
}
