//! An axis from config, in steps: conversions, soft limits and the approach plan.

use testbed_config::{Approach, AxisConfig};

use crate::io::{timing, Dir, DriverTiming};
use crate::StageError;

#[derive(Debug, Clone, PartialEq)]
pub struct AxisSpec {
    pub name: &'static str,
    /// Axis units (m or rad) per microstep.
    pub step: f64,
    pub travel_steps: i64,
    pub max_speed_sps: f64,
    pub accel_sps2: f64,
    pub seek_sps: f64,
    pub slow_sps: f64,
    pub backoff_steps: i64,
    pub max_travel_steps: i64,
    pub timeout_s: f64,
    pub approach: Approach,
    pub overshoot_steps: i64,
    pub timing: DriverTiming,
    /// Unit name for messages.
    pub unit: &'static str,
    pub config: AxisConfig,
}

impl AxisSpec {
    pub fn new(name: &'static str, unit: &'static str, c: &AxisConfig) -> Self {
        let step = c.unit_per_rev / (c.steps_per_rev as f64 * c.microsteps as f64);
        let steps = |x: f64| (x / step).round() as i64;
        AxisSpec {
            name,
            step,
            travel_steps: steps(c.travel),
            max_speed_sps: c.max_speed / step,
            accel_sps2: c.acceleration / step,
            seek_sps: c.homing.seek_speed / step,
            slow_sps: c.homing.slow_speed / step,
            backoff_steps: steps(c.homing.backoff),
            max_travel_steps: steps(c.homing.max_travel),
            timeout_s: c.homing.timeout_s,
            approach: c.approach.direction,
            overshoot_steps: steps(c.approach.overshoot),
            timing: timing(c.driver),
            unit,
            config: c.clone(),
        }
    }

    pub fn to_units(&self, steps: i64) -> f64 {
        steps as f64 * self.step
    }

    /// The step count of a commanded position; outside [0, travel] it is refused, never clamped.
    pub fn target_steps(&self, position: f64) -> Result<i64, StageError> {
        let travel = self.to_units(self.travel_steps);
        if !position.is_finite() || position < 0.0 || position > travel + 0.5 * self.step {
            return Err(StageError::OutOfTravel {
                axis: self.name,
                target: position,
                travel,
                unit: self.unit,
            });
        }
        Ok(((position / self.step).round() as i64).min(self.travel_steps))
    }

    /// The legs (end positions in steps) that reach `target` from `current`, the last one in
    /// the approach direction and at least the overshoot long unless the axis already moved
    /// that way (then the backlash is taken up on the right side already).
    pub fn plan(&self, current: i64, last: Option<Dir>, target: i64) -> Vec<i64> {
        let (forward, o) = match self.approach {
            Approach::Direct => return if target == current { vec![] } else { vec![target] },
            Approach::Positive => (Dir::Positive, self.overshoot_steps),
            Approach::Negative => (Dir::Negative, -self.overshoot_steps),
        };
        let ahead = (target - current) * forward.sign();
        if ahead == 0 && last == Some(forward) {
            vec![]
        } else if ahead > 0 && (last == Some(forward) || ahead >= o.abs()) {
            vec![target]
        } else {
            vec![target - o, target]
        }
    }

    /// Duration of a planned move at full speed (for schedules; the stage times every step).
    pub fn move_duration(&self, from: i64, last: Option<Dir>, to: i64) -> f64 {
        let mut at = from;
        let mut total = 0.0;
        for leg in self.plan(from, last, to) {
            total +=
                crate::ramp::Trapezoid::new((leg - at) as f64, self.max_speed_sps, self.accel_sps2)
                    .duration();
            at = leg;
        }
        total
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rail() -> AxisSpec {
        let c = testbed_config::Config::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config.yaml"
        )))
        .unwrap();
        AxisSpec::new("rail", "m", &c.stage.rail)
    }

    #[test]
    fn step_size_and_limits() {
        let r = rail();
        assert!((r.step - 2.5e-6).abs() < 1e-15);
        assert_eq!(r.target_steps(0.1).unwrap(), 40_000);
        let e = r.target_steps(0.61).unwrap_err().to_string();
        assert!(e.contains("rail") && e.contains("0.61") && e.contains("[0, 0.6"), "{e}");
        assert!(r.target_steps(-0.001).is_err());
        assert!(r.target_steps(f64::NAN).is_err());
    }

    #[test]
    fn every_last_leg_runs_the_approach_way() {
        let r = rail();
        let o = r.overshoot_steps;
        // Forward and far enough: one leg.
        assert_eq!(r.plan(0, Some(Dir::Negative), 10_000), vec![10_000]);
        // Backward: overshoot past the target, come back.
        assert_eq!(r.plan(10_000, Some(Dir::Positive), 5_000), vec![5_000 - o, 5_000]);
        // Forward by less than the overshoot right after a backward move: still overshoot.
        assert_eq!(r.plan(5_000, Some(Dir::Negative), 5_010), vec![5_010 - o, 5_010]);
        // ... but not after a forward move.
        assert_eq!(r.plan(5_000, Some(Dir::Positive), 5_010), vec![5_010]);
        // Already there the right way: nothing; there the wrong way: overshoot and return.
        assert!(r.plan(5_000, Some(Dir::Positive), 5_000).is_empty());
        assert_eq!(r.plan(5_000, Some(Dir::Negative), 5_000), vec![5_000 - o, 5_000]);
        let mut direct = r.clone();
        direct.approach = Approach::Direct;
        assert_eq!(direct.plan(10_000, Some(Dir::Positive), 5_000), vec![5_000]);
    }
}
