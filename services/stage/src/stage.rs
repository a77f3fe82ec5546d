//! Both axes and the light. Moves of the two axes run at the same time, each on its own step
//! thread (real-time priority where permitted).

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use testbed_config::Config;

use crate::axis::AxisSpec;
use crate::io::{promote_to_realtime, Clock, RealClock};
use crate::light::Light;
use crate::motion::{Axis, Homed, HomingMode, Jitter};
use crate::sim::{SimAxis, SimClock, SimLight};
use crate::StageError;
use testbed_config::{BuiltDrive, SimAxisConfig, SimStageConfig};

pub struct Stage {
    pub rail: Axis,
    pub turntable: Axis,
    light: Box<dyn Light>,
    pub(crate) sim: Option<SimWorld>,
}

/// The simulated axes seen from outside, with where a perfect calibration puts position 0.
#[derive(Clone)]
pub struct SimWorld {
    pub rail: SimAxis,
    pub turntable: SimAxis,
    rail_zero: f64,
    turntable_zero: f64,
}

impl SimWorld {
    /// Where the carriage and the table really are, in commanded coordinates.
    pub fn actual(&self) -> (f64, f64) {
        (
            self.rail.truth().carriage - self.rail_zero,
            self.turntable.truth().carriage - self.turntable_zero,
        )
    }
}

impl Stage {
    /// The simulated stage; `time_scale` real seconds per simulated second (0: instant).
    /// `seed` is the run's: where the axes start and every draw of their switches.
    pub fn simulated(config: &Config, time_scale: f64, seed: u64) -> Result<Stage, StageError> {
        Self::simulated_on(config, seed, &|| Arc::new(SimClock::new(time_scale)))
    }

    /// The simulated stage stepping on the real clock (sleep, spin, real-time priority) exactly
    /// as on the Pi, but for the GPIO writes: for measuring step timing jitter.
    pub fn simulated_real_time(config: &Config, seed: u64) -> Result<Stage, StageError> {
        Self::simulated_on(config, seed, &|| Arc::new(RealClock::new()))
    }

    fn simulated_on(
        config: &Config,
        seed: u64,
        new_clock: &dyn Fn() -> Arc<dyn Clock>,
    ) -> Result<Stage, StageError> {
        let s = &config.simulator.stage;
        let drives = config.built_drives();
        let axis = |name, unit, c, p, drive, stream| -> Result<_, StageError> {
            let spec = AxisSpec::new(name, unit, c);
            let clock = new_clock();
            let sim = SimAxis::new(&spec, p, drive, s, run_stream(seed, stream), clock.clone());
            let zero = calibrated_zero(&spec, p, drive, s)?;
            Ok((Axis::new(spec, Box::new(sim.clone()), clock), sim, zero))
        };
        let (rail, rail_sim, rail_zero) =
            axis("rail", "m", &config.stage.rail, &s.rail, &drives.rail, 0)?;
        let (turntable, tt_sim, turntable_zero) =
            axis("turntable", "rad", &config.stage.turntable, &s.turntable, &drives.turntable, 1)?;
        Ok(Stage {
            rail,
            turntable,
            light: Box::new(SimLight::default()),
            sim: Some(SimWorld { rail: rail_sim, turntable: tt_sim, rail_zero, turntable_zero }),
        })
    }

    /// The rig (rppal); fails off a Pi.
    pub fn raspberry_pi(config: &Config) -> Result<Stage, StageError> {
        let hw = |axis: &'static str| {
            move |e: crate::io::HwError| StageError::Hardware { axis, message: e.0 }
        };
        let gpio = crate::rpi::gpio().map_err(hw("gpio"))?;
        let clock: Arc<dyn Clock> = Arc::new(RealClock::new());
        let rail =
            crate::rpi::RppalAxis::open(&gpio, "rail", &config.stage.rail).map_err(hw("rail"))?;
        let turntable = crate::rpi::RppalAxis::open(&gpio, "turntable", &config.stage.turntable)
            .map_err(hw("turntable"))?;
        let light = crate::rpi::PiLight::open(&gpio, &config.light).map_err(hw("light"))?;
        Ok(Stage {
            rail: Axis::new(
                AxisSpec::new("rail", "m", &config.stage.rail),
                Box::new(rail),
                clock.clone(),
            ),
            turntable: Axis::new(
                AxisSpec::new("turntable", "rad", &config.stage.turntable),
                Box::new(turntable),
                clock,
            ),
            light: Box::new(light),
            sim: None,
        })
    }

    /// Once `stop` is set, a move in progress stops at the next step (both axes).
    pub fn set_stop_flag(&mut self, stop: Arc<AtomicBool>) {
        self.rail.set_stop_flag(stop.clone());
        self.turntable.set_stop_flag(stop);
    }

    pub fn sim(&self) -> Option<&SimWorld> {
        self.sim.as_ref()
    }

    pub fn is_homed(&self) -> bool {
        self.rail.is_homed() && self.turntable.is_homed()
    }

    /// Home both axes; what each homing found, rail first.
    pub fn home(&mut self, mode: HomingMode) -> Result<(Homed, Homed), StageError> {
        let mut found = (None, None);
        let (r, t) = (&mut found.0, &mut found.1);
        both(
            &mut self.rail,
            &mut self.turntable,
            |a| a.home(mode).map(|h| *r = Some(h)),
            |a| a.home(mode).map(|h| *t = Some(h)),
        )?;
        let none = Homed { phase: None, offset_steps: 0 };
        Ok((found.0.unwrap_or(none), found.1.unwrap_or(none)))
    }

    /// Both targets are checked before either axis moves.
    pub fn move_to(&mut self, rail_m: f64, turntable_rad: f64) -> Result<(), StageError> {
        self.rail.spec.target_steps(rail_m)?;
        self.turntable.spec.target_steps(turntable_rad)?;
        both(
            &mut self.rail,
            &mut self.turntable,
            |a| a.move_to(rail_m),
            |a| a.move_to(turntable_rad),
        )
    }

    pub fn set_light(&mut self, level: f64) -> Result<(), StageError> {
        if !(0.0..=1.0).contains(&level) {
            return Err(StageError::LightLevel(level));
        }
        self.light
            .set_level(level)
            .map_err(|e| StageError::Hardware { axis: "light", message: e.0 })
    }

    pub fn light_level(&self) -> f64 {
        self.light.level()
    }

    /// Drivers off and light off, as far as the hardware lets us (errors are logged: this
    /// runs on the way out).
    pub fn disable(&mut self) {
        for r in [self.rail.enable(false), self.turntable.enable(false), self.set_light(0.0)] {
            if let Err(e) = r {
                tracing::error!("while disabling the stage: {e}");
            }
        }
    }

    pub fn take_jitter(&mut self) -> (Jitter, Jitter) {
        (self.rail.take_jitter(), self.turntable.take_jitter())
    }
}

/// A run's seed split into one stream per axis (splitmix64 of the pair), so the rail's draws
/// and the turntable's never coincide and neighbouring run seeds share nothing.
fn run_stream(seed: u64, axis: u64) -> u64 {
    let mut z = seed.wrapping_add(axis.wrapping_mul(0x9E37_79B9_7F4A_7C15)).wrapping_add(1);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Where a perfect calibration of this axis puts commanded position 0, as a carriage
/// position: where the same axis with nothing random in it ends its homing (the phase at the
/// switch, the drive's errors, the speeds and the latency all as built). A rig that is what it
/// believes is off this only by what its run drew.
pub fn calibrated_zero(
    spec: &AxisSpec,
    p: &SimAxisConfig,
    drive: &BuiltDrive,
    s: &SimStageConfig,
) -> Result<f64, StageError> {
    let clock: Arc<dyn Clock> = Arc::new(SimClock::new(0.0));
    let sim = SimAxis::noiseless(spec, p, drive, s, clock.clone());
    // Without a timeout: a config too slow for its own timeout fails at homing, by name.
    let spec = AxisSpec { timeout_s: f64::INFINITY, ..spec.clone() };
    let mut axis = Axis::new(spec, Box::new(sim.clone()), clock);
    axis.home(HomingMode::TwoSpeed)?;
    Ok(sim.truth().carriage - axis.position())
}

/// Run `on_rail` and `on_table` at once, each on a step thread of its own; the rail's error
/// first.
fn both(
    rail: &mut Axis,
    turntable: &mut Axis,
    on_rail: impl FnOnce(&mut Axis) -> Result<(), StageError> + Send,
    on_table: impl FnOnce(&mut Axis) -> Result<(), StageError> + Send,
) -> Result<(), StageError> {
    fn run(
        a: &mut Axis,
        f: impl FnOnce(&mut Axis) -> Result<(), StageError>,
    ) -> Result<(), StageError> {
        if a.clock().is_real() {
            promote_to_realtime();
        }
        f(a)
    }
    let panicked =
        |axis| move |_| Err(StageError::Hardware { axis, message: "step thread panicked".into() });
    let (r, t) = std::thread::scope(|s| {
        let r = s.spawn(|| run(rail, on_rail));
        let t = s.spawn(|| run(turntable, on_table));
        (r.join().unwrap_or_else(panicked("rail")), t.join().unwrap_or_else(panicked("turntable")))
    });
    match (r, t) {
        (Err(e), other) => {
            if let Err(o) = other {
                tracing::error!("{o}");
            }
            Err(e)
        }
        (Ok(()), t) => t,
    }
}
