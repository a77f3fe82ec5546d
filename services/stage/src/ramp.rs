//! Trapezoidal motion, timed exactly.
//!
//! A move of length `d` at peak speed `v` and acceleration `a` accelerates for `v/a`, cruises,
//! and decelerates for `v/a`; when `d < v^2/a` it never reaches `v` (triangular, peak
//! `sqrt(a d)`). Step `k` is emitted at the instant the profile's position reaches `k` steps,
//! found by inverting the position law of the phase it falls in.
//!
//! Why not ramp-maker: its trapezoidal profile (0.2) uses Leib's recurrence, whose first
//! delay `1/sqrt(2a)` is half the exact `sqrt(2/a)`, so the first step runs at four times the
//! configured acceleration, and the recurrence then drifts from the profile. Inverting the
//! profile is exact and no more work per step.

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trapezoid {
    distance: f64,
    accel: f64,
    peak: f64,
    /// Length of the acceleration (and of the deceleration) phase.
    ramp: f64,
    duration: f64,
}

impl Trapezoid {
    /// `distance`, `v_max`, `accel` in any consistent units (steps, steps/s, steps/s^2, or m).
    pub fn new(distance: f64, v_max: f64, accel: f64) -> Self {
        let d = distance.abs();
        let peak = v_max.min((accel * d).sqrt());
        let ramp = peak * peak / (2.0 * accel);
        let duration = if d == 0.0 { 0.0 } else { 2.0 * peak / accel + (d - 2.0 * ramp) / peak };
        Trapezoid { distance: d, accel, peak, ramp, duration }
    }

    pub fn duration(&self) -> f64 {
        self.duration
    }

    pub fn peak_speed(&self) -> f64 {
        self.peak
    }

    /// Time from the start at which the position reaches `x` (0 <= x <= distance).
    pub fn time_at(&self, x: f64) -> f64 {
        let x = x.clamp(0.0, self.distance);
        let t_ramp = self.peak / self.accel;
        if x <= self.ramp {
            (2.0 * x / self.accel).sqrt()
        } else if x <= self.distance - self.ramp {
            t_ramp + (x - self.ramp) / self.peak
        } else {
            self.duration - (2.0 * (self.distance - x) / self.accel).sqrt()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Speeds over each step interval and accelerations between consecutive intervals (the
    /// mean speed over an interval is the speed at its midpoint under constant acceleration).
    fn kinematics(t: &Trapezoid, steps: u64) -> (Vec<f64>, Vec<f64>) {
        let times: Vec<f64> = (0..=steps).map(|k| t.time_at(k as f64)).collect();
        let v: Vec<f64> = times.windows(2).map(|w| 1.0 / (w[1] - w[0])).collect();
        let mid: Vec<f64> = times.windows(2).map(|w| 0.5 * (w[0] + w[1])).collect();
        let a = (1..v.len()).map(|i| (v[i] - v[i - 1]) / (mid[i] - mid[i - 1])).collect();
        (v, a)
    }

    #[test]
    fn steps_never_exceed_speed_or_acceleration() {
        // Trapezoidal (reaches v) and triangular (does not), in steps.
        for (steps, v, a) in
            [(20_000u64, 8000.0, 20_000.0), (500, 8000.0, 20_000.0), (3, 1000.0, 50.0)]
        {
            let t = Trapezoid::new(steps as f64, v, a);
            let (speeds, accels) = kinematics(&t, steps);
            let vmax = speeds.iter().cloned().fold(0.0, f64::max);
            let amax = accels.iter().map(|x| x.abs()).fold(0.0, f64::max);
            assert!(vmax <= v * (1.0 + 1e-9), "{steps} steps: {vmax} steps/s > {v}");
            assert!(amax <= a * (1.0 + 1e-6), "{steps} steps: {amax} steps/s^2 > {a}");
            // And it uses what it may: the first interval accelerates at exactly `a`.
            let first = speeds[0] / (0.5 * t.time_at(1.0));
            assert!((first - a).abs() < 1e-6 * a, "first step accelerates at {first}, not {a}");
        }
    }

    #[test]
    fn duration_matches_the_closed_form() {
        let t = Trapezoid::new(0.4, 0.02, 0.05);
        assert!((t.duration() - (0.4 / 0.02 + 0.02 / 0.05)).abs() < 1e-12);
        let short = Trapezoid::new(0.001, 0.02, 0.05);
        assert!((short.duration() - 2.0 * (0.001f64 / 0.05).sqrt()).abs() < 1e-12);
        assert!((short.time_at(0.001) - short.duration()).abs() < 1e-12);
        assert_eq!(Trapezoid::new(0.0, 1.0, 1.0).duration(), 0.0);
    }
}
