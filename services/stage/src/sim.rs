//! The simulated stage: a physical model behind the same `AxisIo` the Pi drives.
//!
//! Per axis: a motor whose positions are its microsteps (fixed to the stator: every energized
//! rest is one of them), a carriage coupled to it through a backlash dead band, and a home
//! switch. Coordinates are the axis's units, carriage positions measured from the switch's
//! nominal actuation point.
//!
//! - The motor: microstep `k` sits at `(k - microstep_phase) step`, plus the drive's
//!   repeatable errors as built (`simulator.as_built.drive`: a fraction of a full step that
//!   repeats every full step, the reduction's error that repeats every motor turn). The
//!   driver's phase is `k` modulo four full steps. A pulse moves it one microstep (unless
//!   missed); a motor pushed by hand while released settles, once energized, on the nearest
//!   microstep of the driver's phase.
//! - Backlash: the carriage follows the motor only once the gap `motor - carriage` reaches
//!   `b/2` on the side it is pushed from.
//! - Switch: actuates when the carriage reaches its trip point (nominal 0 plus a draw of
//!   `switch_repeatability` at each actuation) and releases `switch_hysteresis` beyond it.
//!   The input reads a change only `switch_latency_s` (plus jitter) after it happens, so the
//!   carriage coasts on by speed x latency: tenths of a millimetre at seek speed, micrometres
//!   at slow speed. That is what two-speed homing is for.
//! - Randomness: what the rig as built fixes (the phase at the switch, the drive's errors)
//!   comes from config; where the axis starts and every draw of its switch, its latency and
//!   its missed steps come from the run's seed, so every run homes anew, as a rig does.
//! - Clock: virtual; waits return at once (`scale` 0) or after `scale` real seconds per
//!   simulated second.

use std::f64::consts::TAU;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use testbed_config::{BuiltDrive, SimAxisConfig, SimStageConfig};

use crate::axis::AxisSpec;
use crate::io::{AxisIo, Clock, Dir, HwError};

pub struct SimClock {
    scale: f64,
    /// Seconds as f64 bits: for non-negative floats the bit patterns order like the values,
    /// so `fetch_max` on them is a max on time. (Integer nanoseconds would quantize step
    /// intervals of ~100 us by 1e-5, enough to fake a 3% acceleration error.)
    now: AtomicU64,
    origin: Instant,
}

impl SimClock {
    /// `scale`: real seconds per simulated second (0: as fast as possible).
    pub fn new(scale: f64) -> Self {
        SimClock { scale, now: AtomicU64::new(0f64.to_bits()), origin: Instant::now() }
    }
}

impl Clock for SimClock {
    fn now(&self) -> f64 {
        f64::from_bits(self.now.load(Ordering::Relaxed))
    }

    fn wait_until(&self, t: f64) {
        self.now.fetch_max(t.max(0.0).to_bits(), Ordering::Relaxed);
        if self.scale > 0.0 {
            // Sleep only once the real clock is a few ms behind: per-step sleeps would cost
            // far more than the steps.
            let real = self.origin + Duration::from_secs_f64(t * self.scale);
            if let Some(ahead) = real.checked_duration_since(Instant::now()) {
                if ahead > Duration::from_millis(2) {
                    std::thread::sleep(ahead);
                }
            }
        }
    }

    fn is_real(&self) -> bool {
        false
    }
}

/// Faults to inject.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SimFaults {
    /// The switch never actuates (broken wire on a normally-open switch).
    pub switch_dead: bool,
    /// The switch never releases (stuck lever, or a short to ground).
    pub switch_stuck: bool,
    /// The input reads pressed while the carriage is in this range (a snagged cable).
    pub pressed_between: Option<(f64, f64)>,
}

/// What the simulated world knows and the rig never would.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SimTruth {
    pub motor: f64,
    pub carriage: f64,
    pub pulses: u64,
    pub missed: u64,
    /// The motor's microstep on its stator (the driver's phase is this modulo four full steps).
    pub microstep: i64,
}

/// The drive's geometry: where microstep `k` puts the motor (axis units).
#[derive(Debug, Clone, PartialEq)]
struct Drive {
    step: f64,
    /// Microsteps per full step, and per phase cycle (four full steps).
    microsteps: i64,
    cycle: i64,
    unit_per_rev: f64,
    phase: f64,
    errors: BuiltDrive,
}

impl Drive {
    fn motor(&self, k: i64) -> f64 {
        let nominal = (k as f64 - self.phase) * self.step;
        let within_step = TAU * k.rem_euclid(self.microsteps) as f64 / self.microsteps as f64;
        let turn = TAU * nominal / self.unit_per_rev;
        let [ma, mb] = self.errors.microstep;
        let [ra, rb] = self.errors.per_motor_rev;
        nominal
            + self.step * self.microsteps as f64 * (ma * within_step.cos() + mb * within_step.sin())
            + ra * turn.cos()
            + rb * turn.sin()
    }

    /// The microstep of the driver's phase (that of `k`) nearest `x`.
    fn settle(&self, k: i64, x: f64) -> i64 {
        let wanted = x / self.step + self.phase;
        k + self.cycle * ((wanted - k as f64) / self.cycle as f64).round() as i64
    }
}

struct Model {
    p: SimAxisConfig,
    drive: Drive,
    latency: f64,
    latency_jitter: f64,
    missed_probability: f64,
    rng: ChaCha8Rng,
    k: i64,
    carriage: f64,
    dir: Dir,
    enabled: bool,
    pulses: u64,
    missed: u64,
    /// The switch's mechanical state, its trip point for this actuation, and when the input
    /// will read the last change.
    actuated: bool,
    trip: f64,
    reads_change_at: f64,
    reads: bool,
    faults: SimFaults,
}

impl Model {
    fn draw(&mut self, sigma: f64) -> f64 {
        Normal::new(0.0, sigma).map_or(0.0, |n| n.sample(&mut self.rng))
    }

    fn motor(&self) -> f64 {
        self.drive.motor(self.k)
    }

    fn update_switch(&mut self, now: f64) {
        let actuated = !self.faults.switch_dead
            && (self.faults.switch_stuck
                || if self.actuated {
                    self.carriage <= self.trip + self.p.switch_hysteresis
                } else {
                    self.carriage <= self.trip
                }
                || self
                    .faults
                    .pressed_between
                    .is_some_and(|(a, b)| (a..=b).contains(&self.carriage)));
        if actuated != self.actuated {
            self.actuated = actuated;
            let latency = (self.latency + self.draw(self.latency_jitter)).max(0.0);
            self.reads_change_at = now + latency;
            if !actuated {
                self.trip = self.draw(self.p.switch_repeatability);
            }
        }
    }
}

/// One simulated axis; clone the handle to look at its truth from outside.
#[derive(Clone)]
pub struct SimAxis {
    model: Arc<Mutex<Model>>,
    clock: Arc<dyn Clock>,
}

impl SimAxis {
    /// The axis as built (`p`, `drive`, `s`), its run's draws from `seed`: where it starts
    /// (anywhere on its travel, as the last run left it) and every actuation of its switch.
    pub fn new(
        spec: &AxisSpec,
        p: &SimAxisConfig,
        drive: &BuiltDrive,
        s: &SimStageConfig,
        seed: u64,
        clock: Arc<dyn Clock>,
    ) -> Self {
        let microsteps = spec.config.microsteps as i64;
        let drive = Drive {
            step: spec.step,
            microsteps,
            cycle: 4 * microsteps,
            unit_per_rev: spec.config.unit_per_rev,
            phase: p.microstep_phase,
            errors: drive.clone(),
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let travel = spec.config.travel;
        let start = rng.random_range(0.05 * travel..0.95 * travel);
        let k = (start / spec.step + p.microstep_phase).round() as i64;
        let mut model = Model {
            p: p.clone(),
            carriage: drive.motor(k),
            drive,
            latency: s.switch_latency_s,
            latency_jitter: s.switch_latency_jitter_s,
            missed_probability: s.missed_step_probability,
            rng,
            k,
            dir: Dir::Positive,
            enabled: false,
            pulses: 0,
            missed: 0,
            actuated: false,
            trip: 0.0,
            reads_change_at: 0.0,
            reads: false,
            faults: SimFaults::default(),
        };
        model.trip = model.draw(p.switch_repeatability);
        model.update_switch(0.0);
        model.reads = model.actuated;
        SimAxis { model: Arc::new(Mutex::new(model)), clock }
    }

    /// The same axis with nothing random left in it (switch, latency, missed steps), started
    /// a few backoffs from the switch: where it homes is where a perfect calibration puts
    /// position 0 (from anywhere else too: the motor's microsteps are fixed to its stator).
    pub fn noiseless(
        spec: &AxisSpec,
        p: &SimAxisConfig,
        drive: &BuiltDrive,
        s: &SimStageConfig,
        clock: Arc<dyn Clock>,
    ) -> Self {
        let p = SimAxisConfig { switch_repeatability: 0.0, ..p.clone() };
        let s = SimStageConfig {
            switch_latency_jitter_s: 0.0,
            missed_step_probability: 0.0,
            ..s.clone()
        };
        let axis = SimAxis::new(spec, &p, drive, &s, 0, clock);
        axis.push(4.0 * spec.config.homing.backoff);
        axis
    }

    fn with<T>(&self, f: impl FnOnce(&mut Model) -> T) -> T {
        // A poisoned lock means a test thread panicked mid-step; the model is still valid.
        let mut m = self.model.lock().unwrap_or_else(|p| p.into_inner());
        f(&mut m)
    }

    pub fn truth(&self) -> SimTruth {
        self.with(|m| SimTruth {
            motor: m.motor(),
            carriage: m.carriage,
            pulses: m.pulses,
            missed: m.missed,
            microstep: m.k,
        })
    }

    pub fn set_faults(&self, faults: SimFaults) {
        let now = self.clock.now();
        self.with(|m| {
            m.faults = faults;
            m.update_switch(now);
        });
    }

    /// Push the carriage by hand (motor released): the step count no longer knows where it
    /// is. Energized again, the motor settles on the nearest microstep of the driver's phase.
    pub fn push(&self, to: f64) {
        let now = self.clock.now();
        self.with(|m| {
            m.k = m.drive.settle(m.k, to);
            m.carriage = m.motor();
            m.update_switch(now);
        });
    }
}

impl AxisIo for SimAxis {
    fn enable(&mut self, on: bool) -> Result<(), HwError> {
        self.with(|m| m.enabled = on);
        Ok(())
    }

    fn set_direction(&mut self, dir: Dir) -> Result<(), HwError> {
        self.with(|m| m.dir = dir);
        Ok(())
    }

    fn pulse(&mut self) -> Result<(), HwError> {
        let now = self.clock.now();
        self.with(|m| {
            m.pulses += 1;
            if !m.enabled {
                return;
            }
            if m.missed_probability > 0.0 && m.rng.random::<f64>() < m.missed_probability {
                m.missed += 1;
                return;
            }
            m.k += m.dir.sign();
            let (motor, half) = (m.motor(), 0.5 * m.p.backlash);
            m.carriage = m.carriage.clamp(motor - half, motor + half);
            m.update_switch(now);
        });
        Ok(())
    }

    fn limit_pressed(&mut self) -> Result<bool, HwError> {
        let now = self.clock.now();
        Ok(self.with(|m| {
            if now >= m.reads_change_at {
                m.reads = m.actuated;
            }
            m.reads
        }))
    }

    fn phase(&mut self) -> Result<Option<u32>, HwError> {
        Ok(Some(self.with(|m| m.k.rem_euclid(m.drive.cycle) as u32)))
    }
}

/// The light, simulated: it remembers its level.
#[derive(Debug, Default)]
pub struct SimLight {
    level: f64,
}

impl crate::light::Light for SimLight {
    fn set_level(&mut self, level: f64) -> Result<(), HwError> {
        self.level = level;
        Ok(())
    }

    fn level(&self) -> f64 {
        self.level
    }
}
