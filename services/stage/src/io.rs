//! What a backend provides: an axis's pins and a clock. The stepping logic (`motion.rs`) is
//! written once against these; `sim.rs` and `rpi.rs` implement them.

use std::sync::Once;
use std::time::{Duration, Instant};

use testbed_config::Driver;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dir {
    Positive,
    Negative,
}

impl Dir {
    pub fn sign(self) -> i64 {
        match self {
            Dir::Positive => 1,
            Dir::Negative => -1,
        }
    }
}

#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct HwError(pub String);

/// One stepper driver and its home switch.
pub trait AxisIo: Send {
    /// Energize (true) or release the motor (ENABLE is active low on all three drivers).
    fn enable(&mut self, on: bool) -> Result<(), HwError>;
    /// Set DIR and wait the driver's setup time before the next STEP edge.
    fn set_direction(&mut self, dir: Dir) -> Result<(), HwError>;
    /// One STEP pulse with the driver's minimum high and low times.
    fn pulse(&mut self) -> Result<(), HwError>;
    /// The home switch as the input reads it now (debounced).
    fn limit_pressed(&mut self) -> Result<bool, HwError>;
    /// The driver's microstep phase in [0, 4 x microsteps): where in its cycle of four full
    /// steps the motor is. `None` for a driver whose counter cannot be read.
    fn phase(&mut self) -> Result<Option<u32>, HwError> {
        Ok(None)
    }
}

/// Time for the step thread. Simulated clocks may run faster than real time.
pub trait Clock: Send + Sync {
    /// Seconds since the clock's origin.
    fn now(&self) -> f64;
    /// Return once `now() >= t`.
    fn wait_until(&self, t: f64);
    /// True when waits are real (worth real-time priority, and lateness is real jitter).
    fn is_real(&self) -> bool;
}

/// STEP and DIR timing minimums from the datasheets, doubled for margin (ns).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriverTiming {
    pub step_high_ns: u64,
    pub step_low_ns: u64,
    pub dir_setup_ns: u64,
}

pub fn timing(driver: Driver) -> DriverTiming {
    match driver {
        // A4988: tA = tB = 1 us, setup 200 ns.
        Driver::A4988 => DriverTiming { step_high_ns: 2000, step_low_ns: 2000, dir_setup_ns: 400 },
        // DRV8825: 1.9 us high and low, setup 650 ns.
        Driver::Drv8825 => {
            DriverTiming { step_high_ns: 3800, step_low_ns: 3800, dir_setup_ns: 1300 }
        }
        // TMC2209: tSH = tSL > 100 ns, DIR to STEP setup 20 ns.
        Driver::Tmc2209 => DriverTiming { step_high_ns: 200, step_low_ns: 200, dir_setup_ns: 40 },
    }
}

/// CLOCK_MONOTONIC (std's Instant) with a precise wait.
pub struct RealClock {
    origin: Instant,
}

/// The wait sleeps until this long before the step, then spins: a sleep overshoots (timer
/// slack, none for real-time threads), a spin does not. It must stay well below the step
/// period: a SCHED_FIFO thread that never sleeps is throttled by the kernel for 50 ms of
/// every second (sched_rt_runtime_us), which stalled 400 steps at a time (BENCHMARKS.md).
const SPIN: Duration = Duration::from_micros(50);

impl RealClock {
    pub fn new() -> Self {
        RealClock { origin: Instant::now() }
    }
}

impl Default for RealClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for RealClock {
    fn now(&self) -> f64 {
        self.origin.elapsed().as_secs_f64()
    }

    fn wait_until(&self, t: f64) {
        let deadline = self.origin + Duration::from_secs_f64(t.max(0.0));
        loop {
            let now = Instant::now();
            if now >= deadline {
                return;
            }
            let left = deadline - now;
            if left > SPIN {
                std::thread::sleep(left - SPIN);
            } else {
                std::hint::spin_loop();
            }
        }
    }

    fn is_real(&self) -> bool {
        true
    }
}

/// Busy-wait a few hundred nanoseconds (pulse widths; far below any sleep's resolution).
pub fn spin_ns(ns: u64) {
    let end = Instant::now() + Duration::from_nanos(ns);
    while Instant::now() < end {
        std::hint::spin_loop();
    }
}

/// Give the calling thread SCHED_FIFO priority 50 (root, CAP_SYS_NICE, or an rtprio limit).
pub fn try_realtime() -> Result<(), String> {
    use thread_priority::{RealtimeThreadSchedulePolicy, ThreadPriority, ThreadSchedulePolicy};
    let value = 50u8.try_into().map_err(|e| format!("{e:?}"))?;
    let policy = ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo);
    thread_priority::set_thread_priority_and_policy(
        thread_priority::thread_native_id(),
        ThreadPriority::Crossplatform(value),
        policy,
    )
    .map_err(|e| format!("{e:?}"))
}

/// Promote a step thread where permitted; otherwise warn once and step at normal priority
/// (more jitter).
pub fn promote_to_realtime() {
    static WARN: Once = Once::new();
    if let Err(e) = try_realtime() {
        WARN.call_once(|| {
            tracing::warn!("step thread at normal priority (SCHED_FIFO refused: {e}); expect more step jitter. Grant rtprio (limits.conf) or CAP_SYS_NICE");
        });
    }
}
