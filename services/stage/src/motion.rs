//! One axis in motion: step generation against a clock, limit monitoring, homing.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use hdrhistogram::Histogram;

use crate::axis::AxisSpec;
use crate::io::{AxisIo, Clock, Dir};
use crate::StageError;

/// What a leg watches the switch for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Watch {
    /// A normal move: the switch closing is a fault (the axis stops and loses its home).
    Fault,
    /// Homing toward the switch: stop when it closes.
    UntilPressed,
    /// Leaving the switch: stop when it opens.
    UntilReleased,
    /// Backing off: ignore it (checked once the leg ends).
    Nothing,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum LegEnd {
    Completed,
    Stopped,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HomingMode {
    /// Fast seek, back off, slow re-approach: zero at the slow trip.
    TwoSpeed,
    /// Zero at the fast trip (for showing what the second pass buys).
    FastOnly,
}

/// Timing of the steps generated since the last `take_jitter`: how late each STEP edge was
/// against its scheduled time (ns).
pub type Jitter = Histogram<u64>;

pub struct Axis {
    pub spec: AxisSpec,
    io: Box<dyn AxisIo>,
    clock: Arc<dyn Clock>,
    position: i64,
    homed: bool,
    last_dir: Option<Dir>,
    jitter: Jitter,
    /// Set from outside (a signal, a disable request) to stop at the next step.
    stop: Arc<AtomicBool>,
}

impl Axis {
    pub fn new(spec: AxisSpec, io: Box<dyn AxisIo>, clock: Arc<dyn Clock>) -> Self {
        Axis {
            spec,
            io,
            clock,
            position: 0,
            homed: false,
            last_dir: None,
            jitter: new_jitter(),
            stop: Arc::new(AtomicBool::new(false)),
        }
    }

    /// Share a stop flag: once set, a move in progress stops at its next step and fails.
    pub fn set_stop_flag(&mut self, stop: Arc<AtomicBool>) {
        self.stop = stop;
    }

    /// Position in steps from 0 (meaningful once homed).
    pub fn position_steps(&self) -> i64 {
        self.position
    }

    pub fn position(&self) -> f64 {
        self.spec.to_units(self.position)
    }

    pub fn is_homed(&self) -> bool {
        self.homed
    }

    pub fn last_direction(&self) -> Option<Dir> {
        self.last_dir
    }

    pub fn clock(&self) -> &Arc<dyn Clock> {
        &self.clock
    }

    pub fn enable(&mut self, on: bool) -> Result<(), StageError> {
        self.io.enable(on).map_err(|e| self.hw(e))?;
        if !on {
            // A released motor can be pushed: the step count no longer says where it is.
            self.homed = false;
        }
        Ok(())
    }

    pub fn take_jitter(&mut self) -> Jitter {
        std::mem::replace(&mut self.jitter, new_jitter())
    }

    /// Move to a commanded position (axis units) by the approach plan.
    pub fn move_to(&mut self, position: f64) -> Result<(), StageError> {
        if !self.homed {
            return Err(StageError::NotHomed { axis: self.spec.name });
        }
        let target = self.spec.target_steps(position)?;
        for leg in self.spec.plan(self.position, self.last_dir, target) {
            self.leg(leg, self.spec.max_speed_sps, Watch::Fault, None)?;
        }
        Ok(())
    }

    /// Home against the switch. Two-speed: the trip point moves with approach speed (the
    /// carriage coasts on through the switch's latency), so the fast pass only finds the
    /// switch and the slow pass defines zero. Ends at position 0, `backoff` beyond the trip,
    /// reached by the approach plan like every other position.
    pub fn home(&mut self, mode: HomingMode) -> Result<(), StageError> {
        let s = self.spec.clone();
        self.homed = false;
        self.enable(true)?;
        let deadline = Some(self.clock.now() + s.timeout_s);
        if self.pressed()? {
            // Starting on the switch: leave it first.
            if self.leg(
                self.position + s.backoff_steps,
                s.seek_sps,
                Watch::UntilReleased,
                deadline,
            )? == LegEnd::Completed
            {
                return Err(StageError::SwitchNeverReleased {
                    axis: s.name,
                    moved: s.config.homing.backoff,
                    unit: s.unit,
                });
            }
        }
        if self.leg(
            self.position - s.max_travel_steps,
            s.seek_sps,
            Watch::UntilPressed,
            deadline,
        )? == LegEnd::Completed
        {
            return Err(StageError::SwitchNeverTripped {
                axis: s.name,
                travelled: s.config.homing.max_travel,
                unit: s.unit,
            });
        }
        if mode == HomingMode::TwoSpeed {
            self.leg(self.position + s.backoff_steps, s.seek_sps, Watch::Nothing, deadline)?;
            if self.pressed()? {
                return Err(StageError::SwitchNeverReleased {
                    axis: s.name,
                    moved: s.config.homing.backoff,
                    unit: s.unit,
                });
            }
            if self.leg(
                self.position - 2 * s.backoff_steps,
                s.slow_sps,
                Watch::UntilPressed,
                deadline,
            )? == LegEnd::Completed
            {
                return Err(StageError::SwitchNeverTripped {
                    axis: s.name,
                    travelled: 2.0 * s.config.homing.backoff,
                    unit: s.unit,
                });
            }
        }
        self.position = -s.backoff_steps;
        self.homed = true;
        self.move_to(0.0)
    }

    fn pressed(&mut self) -> Result<bool, StageError> {
        self.io.limit_pressed().map_err(|e| self.hw(e))
    }

    fn hw(&self, e: crate::io::HwError) -> StageError {
        StageError::Hardware { axis: self.spec.name, message: e.0 }
    }

    /// Step to `to` on a trapezoid at peak `speed` (steps/s), checking the switch before
    /// every step. Homing legs stop when the switch changes; a normal move that sees the
    /// switch close stops, drops the home and fails.
    fn leg(
        &mut self,
        to: i64,
        speed: f64,
        watch: Watch,
        deadline: Option<f64>,
    ) -> Result<LegEnd, StageError> {
        let n = (to - self.position).unsigned_abs();
        if n == 0 {
            return Ok(LegEnd::Completed);
        }
        let dir = if to > self.position { Dir::Positive } else { Dir::Negative };
        self.io.set_direction(dir).map_err(|e| self.hw(e))?;
        self.last_dir = Some(dir);
        let ramp = crate::ramp::Trapezoid::new(n as f64, speed, self.spec.accel_sps2);
        let start = self.clock.now();
        let mut was_pressed = self.pressed()?;
        for k in 1..=n {
            let t = start + ramp.time_at(k as f64);
            self.clock.wait_until(t);
            let late = self.clock.now() - t;
            let _ = self.jitter.record((late.max(0.0) * 1e9) as u64);
            if self.stop.load(Ordering::Relaxed) {
                // Where it stopped is known, but a stop mid-ramp may lose steps.
                self.homed = false;
                return Err(StageError::Stopped {
                    axis: self.spec.name,
                    at: self.position(),
                    unit: self.spec.unit,
                });
            }
            let pressed = self.pressed()?;
            match watch {
                Watch::Fault if pressed && !was_pressed => {
                    self.homed = false;
                    return Err(StageError::UnexpectedLimit {
                        axis: self.spec.name,
                        at: self.position(),
                        unit: self.spec.unit,
                    });
                }
                Watch::UntilPressed if pressed => return Ok(LegEnd::Stopped),
                Watch::UntilReleased if !pressed => return Ok(LegEnd::Stopped),
                _ => {}
            }
            was_pressed = pressed;
            if deadline.is_some_and(|d| t > d) {
                return Err(StageError::HomingTimeout {
                    axis: self.spec.name,
                    timeout_s: self.spec.timeout_s,
                });
            }
            self.io.pulse().map_err(|e| self.hw(e))?;
            self.position += dir.sign();
        }
        Ok(LegEnd::Completed)
    }
}

// 1 ns .. 10 s at 3 significant digits: constant bounds that hdrhistogram accepts (low >= 1,
// high >= 2 low, sigfig <= 5), so this cannot fail.
#[allow(clippy::expect_used)]
fn new_jitter() -> Jitter {
    Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("valid histogram bounds")
}
