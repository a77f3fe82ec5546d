//! Stage control: the rail and turntable steppers and the light.
//!
//! - `axis`: an axis from config in steps: soft limits and the unidirectional approach plan.
//! - `ramp`: exact trapezoidal step times.
//! - `motion`: step generation against a clock, limit monitoring, two-speed homing.
//! - `io`: the backend traits (pins, clock), driver timing, the real-time clock.
//! - `sim`: the simulated backend (backlash, speed-dependent switch trip, missed steps).
//! - `rpi`: the Raspberry Pi backend (rppal).
//! - `stage`: both axes and the light, moved together.
//! - `budget`: the ground-truth error budget from config.
//! - `tmc`: the TMC2209's UART datagrams (the microstep phase for stepper-phase homing).

pub mod axis;
pub mod budget;
pub mod io;
pub mod light;
pub mod motion;
pub mod ramp;
pub mod rpi;
pub mod sim;
pub mod stage;
pub mod tmc;

pub use motion::{Homed, HomingMode};
pub use stage::Stage;

#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error("{axis}: target {target} {unit} is outside the travel [0, {travel}] {unit}; refused, not clamped")]
    OutOfTravel { axis: &'static str, target: f64, travel: f64, unit: &'static str },
    #[error(
        "{axis}: not homed (home first; disabling the drivers or a limit fault loses the home)"
    )]
    NotHomed { axis: &'static str },
    #[error("{axis}: the home switch never tripped within {travelled} {unit} (check the switch wiring: normally open to ground, pull-up enabled; or homing.max_travel)")]
    SwitchNeverTripped { axis: &'static str, travelled: f64, unit: &'static str },
    #[error("{axis}: the home switch is still pressed after backing off {moved} {unit} (stuck lever, or the input shorted to ground)")]
    SwitchNeverReleased { axis: &'static str, moved: f64, unit: &'static str },
    #[error("{axis}: homing took longer than homing.timeout_s = {timeout_s} s")]
    HomingTimeout { axis: &'static str, timeout_s: f64 },
    #[error("{axis}: the limit switch closed during a move at {at} {unit}; the axis stopped and must be homed again")]
    UnexpectedLimit { axis: &'static str, at: f64, unit: &'static str },
    #[error("{axis}: stopped on request at {at} {unit}; home again before the next move")]
    Stopped { axis: &'static str, at: f64, unit: &'static str },
    #[error("light level {0} is outside [0, 1]")]
    LightLevel(f64),
    #[error("{axis}: stepper-phase homing: {message}")]
    Phase { axis: &'static str, message: String },
    #[error("{axis}: {message}")]
    Hardware { axis: &'static str, message: String },
}

impl StageError {
    /// True for the homing failures (the others are refusals or faults of a move).
    pub fn is_homing(&self) -> bool {
        matches!(
            self,
            StageError::SwitchNeverTripped { .. }
                | StageError::SwitchNeverReleased { .. }
                | StageError::HomingTimeout { .. }
                | StageError::Phase { .. }
        )
    }
}
