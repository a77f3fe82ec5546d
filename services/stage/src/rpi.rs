//! The Raspberry Pi backend (rppal): STEP/DIR/ENABLE outputs, the limit input with pull-up and
//! a debounced interrupt, and the light's PWM. It builds on every Linux target; opening it
//! anywhere but a Pi fails with rppal's error.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use rppal::gpio::{Gpio, InputPin, Level, OutputPin, Trigger};
use rppal::pwm::{Polarity, Pwm};
use rppal::uart::{Parity, Queue, Uart};
use testbed_config::{AxisConfig, LightConfig};

use crate::io::{spin_ns, timing, AxisIo, Dir, DriverTiming, HwError};
use crate::light::{find_rp1_pwm_chip, rp1_channel, Light};

fn hw(what: &str, e: impl std::fmt::Display) -> HwError {
    HwError(format!("{what}: {e}"))
}

pub struct RppalAxis {
    step: OutputPin,
    dir: OutputPin,
    enable: OutputPin,
    /// Kept for its interrupt thread.
    _limit: InputPin,
    pressed: Arc<AtomicBool>,
    timing: DriverTiming,
    /// The driver's UART and address, for its microstep phase.
    uart: Option<(Uart, u8)>,
    microsteps: u32,
}

impl RppalAxis {
    pub fn open(gpio: &Gpio, name: &str, c: &AxisConfig) -> Result<Self, HwError> {
        let out = |pin: u8, what: &str| {
            gpio.get(pin)
                .map(|p| p.into_output_high())
                .map_err(|e| hw(&format!("{name} {what} (GPIO {pin})"), e))
        };
        // ENABLE high = driver off until asked.
        let enable = out(c.pins.enable, "enable")?;
        let mut step = out(c.pins.step, "step")?;
        step.set_low();
        let dir = out(c.pins.dir, "dir")?;
        // Normally-open switch to ground, internal pull-up: pressed reads low.
        let mut limit = gpio
            .get(c.pins.limit)
            .map_err(|e| hw(&format!("{name} limit (GPIO {})", c.pins.limit), e))?
            .into_input_pullup();
        let pressed = Arc::new(AtomicBool::new(limit.is_low()));
        let flag = pressed.clone();
        limit
            .set_async_interrupt(
                Trigger::Both,
                Some(Duration::from_secs_f64(c.homing.debounce_s)),
                move |event| {
                    flag.store(event.trigger == Trigger::FallingEdge, Ordering::Release);
                },
            )
            .map_err(|e| hw(&format!("{name} limit interrupt"), e))?;
        let uart = match &c.uart {
            Some(u) => {
                let mut port = Uart::with_path(&u.device, 115_200, Parity::None, 8, 1)
                    .map_err(|e| hw(&format!("{name} driver UART {}", u.device.display()), e))?;
                // Each read returns what arrived, or nothing after 50 ms without a byte (the
                // echo and the reply take about a millisecond at 115200 baud).
                port.set_read_mode(0, Duration::from_millis(50))
                    .map_err(|e| hw(&format!("{name} driver UART"), e))?;
                Some((port, u.address))
            }
            None => None,
        };
        Ok(RppalAxis {
            step,
            dir,
            enable,
            _limit: limit,
            pressed,
            timing: timing(c.driver),
            uart,
            microsteps: c.microsteps,
        })
    }
}

impl AxisIo for RppalAxis {
    fn enable(&mut self, on: bool) -> Result<(), HwError> {
        self.enable.write(if on { Level::Low } else { Level::High });
        Ok(())
    }

    fn set_direction(&mut self, dir: Dir) -> Result<(), HwError> {
        self.dir.write(if dir == Dir::Positive { Level::High } else { Level::Low });
        spin_ns(self.timing.dir_setup_ns);
        Ok(())
    }

    fn pulse(&mut self) -> Result<(), HwError> {
        self.step.set_high();
        spin_ns(self.timing.step_high_ns);
        self.step.set_low();
        spin_ns(self.timing.step_low_ns);
        Ok(())
    }

    fn limit_pressed(&mut self) -> Result<bool, HwError> {
        Ok(self.pressed.load(Ordering::Acquire))
    }

    fn phase(&mut self) -> Result<Option<u32>, HwError> {
        let Some((port, address)) = &mut self.uart else { return Ok(None) };
        let request = crate::tmc::read_request(*address, crate::tmc::MSCNT);
        port.flush(Queue::Input).map_err(|e| hw("driver UART", e))?;
        port.write(&request).map_err(|e| hw("driver UART", e))?;
        let mut wire = [0u8; 12];
        let mut got = 0;
        while got < wire.len() {
            match port.read(&mut wire[got..]).map_err(|e| hw("driver UART", e))? {
                0 => break,
                n => got += n,
            }
        }
        let mscnt = crate::tmc::parse_reply(&request, &wire[..got])
            .map_err(|e| HwError(format!("driver UART (address {address}): {e}")))?;
        Ok(Some(crate::tmc::phase_of_mscnt(mscnt, self.microsteps)))
    }
}

impl Drop for RppalAxis {
    fn drop(&mut self) {
        // Whatever ends the process normally: motor released.
        self.enable.set_high();
    }
}

/// The LED: RP1 hardware PWM found through sysfs, else rppal's software PWM on the same pin
/// (more jitter, still a duty cycle).
pub enum PiLight {
    Hardware { pwm: Pwm, level: f64 },
    Software { pin: OutputPin, frequency: f64, level: f64 },
}

impl PiLight {
    pub fn open(gpio: &Gpio, c: &LightConfig) -> Result<Self, HwError> {
        let hardware = find_rp1_pwm_chip(std::path::Path::new("/sys")).and_then(|chip| {
            let channel = rp1_channel(c.pwm_pin)
                .ok_or_else(|| HwError(format!("GPIO {} has no RP1 PWM channel", c.pwm_pin)))?;
            let pwm = Pwm::with_pwmchip(chip, channel)
                .map_err(|e| hw(&format!("pwmchip{chip} channel {channel}"), e))?;
            pwm.set_frequency(c.pwm_frequency_hz, 0.0).map_err(|e| hw("PWM frequency", e))?;
            pwm.set_polarity(Polarity::Normal).map_err(|e| hw("PWM polarity", e))?;
            pwm.enable().map_err(|e| hw("PWM enable", e))?;
            Ok(pwm)
        });
        match hardware {
            Ok(pwm) => Ok(PiLight::Hardware { pwm, level: 0.0 }),
            Err(e) => {
                tracing::warn!("light on software PWM: {e}");
                let pin = gpio
                    .get(c.pwm_pin)
                    .map_err(|e| hw(&format!("light (GPIO {})", c.pwm_pin), e))?
                    .into_output_low();
                Ok(PiLight::Software { pin, frequency: c.pwm_frequency_hz, level: 0.0 })
            }
        }
    }
}

impl Light for PiLight {
    fn set_level(&mut self, level: f64) -> Result<(), HwError> {
        let duty = level.clamp(0.0, 1.0);
        match self {
            PiLight::Hardware { pwm, level } => {
                pwm.set_duty_cycle(duty).map_err(|e| hw("PWM duty", e))?;
                *level = duty;
            }
            PiLight::Software { pin, frequency, level } => {
                if duty == 0.0 {
                    pin.clear_pwm().map_err(|e| hw("software PWM", e))?;
                    pin.set_low();
                } else {
                    pin.set_pwm_frequency(*frequency, duty).map_err(|e| hw("software PWM", e))?;
                }
                *level = duty;
            }
        }
        Ok(())
    }

    fn level(&self) -> f64 {
        match self {
            PiLight::Hardware { level, .. } | PiLight::Software { level, .. } => *level,
        }
    }
}

/// Open the GPIO chip (fails off a Pi with rppal's reason).
pub fn gpio() -> Result<Gpio, HwError> {
    Gpio::new().map_err(|e| hw("GPIO", e))
}
