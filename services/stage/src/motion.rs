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

/// What a homing found: the driver's phase where the slow pass stopped (what `testbed stage
/// phase` collects) and how far stepper-phase homing moved zero from that stop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Homed {
    pub phase: Option<u32>,
    pub offset_steps: i64,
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
    /// switch and the slow pass defines zero. With `homing.trigger_phase`, zero is the
    /// microstep of that driver phase nearest the stop (stepper-phase homing): the switch
    /// then only has to pick one cycle of four full steps, and its scatter, far below that,
    /// no longer moves zero at all. Ends at position 0, `backoff` beyond the reference,
    /// reached by the approach plan like every other position.
    pub fn home(&mut self, mode: HomingMode) -> Result<Homed, StageError> {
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
        let phase = self.io.phase().map_err(|e| self.hw(e))?;
        let offset = match s.config.homing.trigger_phase {
            Some(trigger) => self.phase_offset(trigger, phase)?,
            None => 0,
        };
        self.position = -s.backoff_steps + offset;
        self.homed = true;
        self.move_to(0.0)?;
        Ok(Homed { phase, offset_steps: offset })
    }

    /// Steps from the microstep of phase `trigger` nearest the stop to the stop, in (-cycle/2,
    /// cycle/2]. One step forward and back first tells which way the driver's counter runs
    /// (its wiring decides) and that it runs one phase per step (the microsteps agree).
    fn phase_offset(&mut self, trigger: u32, at: Option<u32>) -> Result<i64, StageError> {
        let axis = self.spec.name;
        let no_phase = || StageError::Phase {
            axis,
            message: "homing.trigger_phase is set but the driver reports no microstep phase \
                      (the TMC2209's UART, stage.<axis>.uart)"
                .into(),
        };
        let at = at.ok_or_else(no_phase)? as i64;
        let cycle = 4 * self.spec.config.microsteps as i64;
        self.leg(self.position + 1, self.spec.slow_sps, Watch::Nothing, None)?;
        let ahead = self.io.phase().map_err(|e| self.hw(e))?.ok_or_else(no_phase)? as i64;
        self.leg(self.position - 1, self.spec.slow_sps, Watch::Nothing, None)?;
        let sign = match (ahead - at).rem_euclid(cycle) {
            1 => 1,
            d if d == cycle - 1 => -1,
            d => {
                return Err(StageError::Phase {
                    axis,
                    message: format!(
                        "one step moved the driver's phase by {d} of {cycle}, not one: is the \
                         driver set to stage.{axis}.microsteps = {}?",
                        self.spec.config.microsteps
                    ),
                })
            }
        };
        let d = (sign * (at - trigger as i64)).rem_euclid(cycle);
        Ok(if d > cycle / 2 { d - cycle } else { d })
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

/// The trigger phase for homings that stopped at `phases` (of a cycle of `cycle`): their
/// circular mean, rounded, and how far the farthest homing stopped from it (phases). Zero
/// repeats as long as every stop lies within half a cycle of the trigger phase.
pub fn trigger_phase(phases: &[u32], cycle: u32) -> Option<(u32, u32)> {
    if phases.is_empty() || cycle == 0 {
        return None;
    }
    let angle = |p: u32| std::f64::consts::TAU * p as f64 / cycle as f64;
    let (s, c) =
        phases.iter().fold((0.0, 0.0), |(s, c), &p| (s + angle(p).sin(), c + angle(p).cos()));
    let mean = s.atan2(c).rem_euclid(std::f64::consts::TAU) / std::f64::consts::TAU;
    let trigger = ((mean * cycle as f64).round() as u32) % cycle;
    let distance = |p: u32| {
        let d = (p as i64 - trigger as i64).rem_euclid(cycle as i64) as u32;
        d.min(cycle - d)
    };
    Some((trigger, phases.iter().map(|&p| distance(p)).max().unwrap_or(0)))
}

// 1 ns .. 10 s at 3 significant digits: constant bounds that hdrhistogram accepts (low >= 1,
// high >= 2 low, sigfig <= 5), so this cannot fail.
#[allow(clippy::expect_used)]
fn new_jitter() -> Jitter {
    Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("valid histogram bounds")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_trigger_phase_is_the_circular_mean_of_the_stops() {
        assert_eq!(trigger_phase(&[20, 21, 21, 22], 64), Some((21, 1)));
        // Across the wrap: 62, 63, 0, 1 centre on 63.5 -> 0 (rounded), farthest 2 away.
        assert_eq!(trigger_phase(&[62, 63, 0, 1], 64), Some((0, 2)));
        assert_eq!(trigger_phase(&[], 64), None);
    }
}
