//! The stage's two error-budget choices, proven on the simulated backend: two-speed homing and
//! unidirectional approach; plus ramps, soft limits and switch faults.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::sync::{Arc, Mutex};

use testbed_config::Approach;
use testbed_config::Config;
use testbed_stage::axis::AxisSpec;
use testbed_stage::budget::{approach_spread, homing_positions, turntable_homing_positions};
use testbed_stage::io::{AxisIo, Clock, Dir, HwError};
use testbed_stage::motion::Axis;
use testbed_stage::sim::{SimAxis, SimClock, SimFaults};
use testbed_stage::{HomingMode, Stage, StageError};

fn config() -> Config {
    Config::load(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config.yaml"))).unwrap()
}

/// The shipped config with both axes homed on the switch alone (no stepper phase).
fn switch_only() -> Config {
    let mut c = config();
    c.stage.rail.homing.trigger_phase = None;
    c.stage.turntable.homing.trigger_phase = None;
    c
}

/// A run's simulated stage.
fn sim_stage(c: &Config) -> Stage {
    Stage::simulated(c, 0.0, 1).unwrap()
}

fn range(x: &[f64]) -> f64 {
    x.iter().cloned().fold(f64::MIN, f64::max) - x.iter().cloned().fold(f64::MAX, f64::min)
}

#[test]
fn two_speed_homing_repeats_within_10_um_and_fast_only_is_worse() {
    let c = switch_only();
    let two = homing_positions(&c, HomingMode::TwoSpeed, 20, 0.1).unwrap();
    let fast = homing_positions(&c, HomingMode::FastOnly, 20, 0.1).unwrap();
    let (r2, rf) = (range(&two), range(&fast));
    println!("20 homings: two-speed spread {:.2} um, fast only {:.2} um", r2 * 1e6, rf * 1e6);
    assert!(r2 < 10e-6, "two-speed homing spread {:.2} um", r2 * 1e6);
    assert!(
        rf > 3.0 * r2,
        "fast-only {:.2} um is not measurably worse than {:.2} um",
        rf * 1e6,
        r2 * 1e6
    );
    // The fast pass also trips late by speed x latency: zero moves by tenths of a millimetre.
    let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
    let shift = mean(&two) - mean(&fast);
    let expected = c.simulator.stage.switch_latency_s
        * (c.stage.rail.homing.seek_speed - c.stage.rail.homing.slow_speed);
    assert!(
        (shift - expected).abs() < 0.1 * expected,
        "zero shifts {:.1} um between modes, expected {:.1}",
        shift * 1e6,
        expected * 1e6
    );
}

#[test]
fn unidirectional_approach_removes_the_backlash() {
    let c = config();
    let step = AxisSpec::new("rail", "m", &c.stage.rail).step;
    let with = approach_spread(&c, Approach::Positive, false).unwrap();
    let without = approach_spread(&c, Approach::Direct, false).unwrap();
    let b = c.simulator.stage.rail.backlash;
    println!(
        "from both sides: {:.2} um with the approach, {:.2} um without (backlash {:.0} um)",
        with * 1e6,
        without * 1e6,
        b * 1e6
    );
    assert!(with < step, "{:.2} um with the approach, more than one step", with * 1e6);
    assert!(
        (without - b).abs() < 0.1 * b,
        "{:.2} um without it, expected about the backlash {:.0} um",
        without * 1e6,
        b * 1e6
    );
    // The negative approach works the same way.
    assert!(approach_spread(&c, Approach::Negative, false).unwrap() < step);
    // The turntable's worm likewise.
    let table_step = AxisSpec::new("turntable", "rad", &c.stage.turntable).step;
    assert!(approach_spread(&c, Approach::Positive, true).unwrap() < table_step);
    let b = c.simulator.stage.turntable.backlash;
    assert!((approach_spread(&c, Approach::Direct, true).unwrap() - b).abs() < 0.1 * b);
}

/// The motor's microsteps are fixed to its stator, so a switch that scatters by about a
/// microstep stops the axis on one microstep or the next from homing to homing; stepper-phase
/// homing takes zero from the driver's phase instead, and repeats exactly.
#[test]
fn stepper_phase_homing_repeats_exactly_where_the_switch_alone_scatters_by_a_microstep() {
    let table_step = AxisSpec::new("turntable", "rad", &config().stage.turntable).step;
    let phased = turntable_homing_positions(&config(), 20, 0.0).unwrap();
    let alone = turntable_homing_positions(&switch_only(), 20, 0.0).unwrap();
    println!(
        "20 turntable homings: stepper phase spread {:.2e} deg, switch alone {:.5} deg (a \
         microstep is {:.5})",
        range(&phased).to_degrees(),
        range(&alone).to_degrees(),
        table_step.to_degrees()
    );
    assert!(range(&phased) < 1e-12, "{phased:?}");
    assert!(range(&alone) > 0.99 * table_step, "{alone:?}");
    let rail = homing_positions(&config(), HomingMode::TwoSpeed, 20, 0.1).unwrap();
    assert!(range(&rail) < 1e-12, "{rail:?}");
}

/// On a rig built exactly as believed, a homed stage's truth is exact: the simulated zero is
/// where the noise-free axis homes, and stepper-phase homing lands there whatever the run
/// drew. Every run its own seed.
#[test]
fn a_perfect_rig_homed_by_its_stepper_phase_is_where_it_says_in_every_run() {
    let mut c = config();
    c.simulator.as_built = None;
    for seed in [1, 2, 3, 40, 500] {
        let mut stage = Stage::simulated(&c, 0.0, seed).unwrap();
        stage.home(HomingMode::TwoSpeed).unwrap();
        for (rail, table) in [(0.3, 0.5), (0.1, 0.2), (0.45, 1.0), (0.05, 3.0)] {
            stage.move_to(rail, table).unwrap();
            let (r, t) = stage.sim().unwrap().actual();
            assert!((r - stage.rail.position()).abs() < 1e-12, "seed {seed}: rail {r}");
            assert!((t - stage.turntable.position()).abs() < 1e-12, "seed {seed}: table {t}");
        }
    }
}

/// A driver wired to count its phase down, or set to another microstep resolution than
/// config says: the first homes exactly as one counting up, the second is refused by name.
#[test]
fn the_phase_counter_s_direction_is_found_and_a_wrong_resolution_refused() {
    let c = config();
    let spec = AxisSpec::new("turntable", "rad", &c.stage.turntable);
    let cycle = 4 * c.stage.turntable.microsteps;
    let home = |scale: i64, trigger: u32| {
        let clock: Arc<dyn Clock> = Arc::new(SimClock::new(0.0));
        let built = c.built_drives();
        let sim = SimAxis::new(
            &spec,
            &c.simulator.stage.turntable,
            &built.turntable,
            &c.simulator.stage,
            7,
            clock.clone(),
        );
        let mut s = spec.clone();
        s.config.homing.trigger_phase = Some(trigger);
        let io = Phased { inner: sim.clone(), scale, cycle };
        let mut axis = Axis::new(s, Box::new(io), clock);
        axis.home(HomingMode::TwoSpeed).map(|_| sim.truth().carriage)
    };
    let trigger = c.stage.turntable.homing.trigger_phase.unwrap();
    let up = home(1, trigger).unwrap();
    let down = home(-1, (cycle - trigger) % cycle).unwrap();
    assert!((up - down).abs() < 1e-12, "{up} {down}");
    let e = home(2, trigger).unwrap_err().to_string();
    assert!(e.contains("turntable") && e.contains("microsteps = 16"), "{e}");
}

/// A driver whose phase counter runs `scale` phases per step.
struct Phased {
    inner: SimAxis,
    scale: i64,
    cycle: u32,
}

impl AxisIo for Phased {
    fn enable(&mut self, on: bool) -> Result<(), HwError> {
        self.inner.enable(on)
    }
    fn set_direction(&mut self, dir: Dir) -> Result<(), HwError> {
        self.inner.set_direction(dir)
    }
    fn pulse(&mut self) -> Result<(), HwError> {
        self.inner.pulse()
    }
    fn limit_pressed(&mut self) -> Result<bool, HwError> {
        self.inner.limit_pressed()
    }
    fn phase(&mut self) -> Result<Option<u32>, HwError> {
        let k = self.inner.truth().microstep;
        Ok(Some((self.scale * k).rem_euclid(self.cycle as i64) as u32))
    }
}

#[test]
fn positions_are_where_the_calibration_says() {
    // After homing, the simulated carriage sits where the stage reports it, to a few steps,
    // whatever the previous direction.
    let c = config();
    let mut stage = sim_stage(&c);
    stage.home(HomingMode::TwoSpeed).unwrap();
    for (rail, table) in [(0.3, 0.5), (0.1, 0.2), (0.45, 1.0), (0.45, 0.0), (0.05, 3.0)] {
        stage.move_to(rail, table).unwrap();
        let (r, t) = stage.sim().unwrap().actual();
        assert!(
            (r - stage.rail.position()).abs() < 5e-6,
            "rail at {r}, reported {}",
            stage.rail.position()
        );
        assert!(
            (t - stage.turntable.position()).abs() < 1e-4,
            "table at {t}, reported {}",
            stage.turntable.position()
        );
        assert!((stage.rail.position() - rail).abs() <= 0.5 * stage.rail.spec.step + 1e-12);
    }
}

/// Records when each STEP pulse happens, on the axis's clock.
struct Recording {
    inner: SimAxis,
    clock: Arc<SimClock>,
    times: Arc<Mutex<Vec<(f64, i64)>>>,
    dir: i64,
}

impl AxisIo for Recording {
    fn enable(&mut self, on: bool) -> Result<(), HwError> {
        self.inner.enable(on)
    }
    fn set_direction(&mut self, dir: Dir) -> Result<(), HwError> {
        self.dir = dir.sign();
        self.inner.set_direction(dir)
    }
    fn pulse(&mut self) -> Result<(), HwError> {
        self.times.lock().unwrap().push((self.clock.now(), self.dir));
        self.inner.pulse()
    }
    fn limit_pressed(&mut self) -> Result<bool, HwError> {
        self.inner.limit_pressed()
    }
    fn phase(&mut self) -> Result<Option<u32>, HwError> {
        self.inner.phase()
    }
}

#[test]
fn moves_never_exceed_the_configured_speed_and_acceleration() {
    let c = config();
    let spec = AxisSpec::new("rail", "m", &c.stage.rail);
    let clock = Arc::new(SimClock::new(0.0));
    let sim = SimAxis::new(
        &spec,
        &c.simulator.stage.rail,
        &c.built_drives().rail,
        &c.simulator.stage,
        1,
        clock.clone() as Arc<dyn Clock>,
    );
    let times = Arc::new(Mutex::new(Vec::new()));
    let io = Recording { inner: sim, clock: clock.clone(), times: times.clone(), dir: 1 };
    let mut axis = Axis::new(spec.clone(), Box::new(io), clock);
    axis.home(HomingMode::TwoSpeed).unwrap();
    times.lock().unwrap().clear();
    // Forward (one leg), backward (overshoot and return), a short hop (triangular).
    for target in [0.4, 0.1, 0.1005] {
        axis.move_to(target).unwrap();
    }
    let t = times.lock().unwrap().clone();
    let step = spec.step;
    let (mut vmax, mut amax): (f64, f64) = (0.0, 0.0);
    // Speeds over each interval between pulses of the same leg; accelerations between the
    // midpoints of consecutive intervals. A leg starts from rest half an interval before its
    // first pulse's interval, so a direction change is a new leg.
    let mut prev: Option<(f64, f64)> = None; // (midpoint time, speed)
    for w in t.windows(2) {
        if w[0].1 != w[1].1 {
            prev = None;
            continue;
        }
        let dt = w[1].0 - w[0].0;
        let v = step / dt;
        let mid = 0.5 * (w[0].0 + w[1].0);
        vmax = vmax.max(v);
        if let Some((m0, v0)) = prev {
            // Between legs of the same direction the axis stops: skip that gap.
            if mid - m0 < 0.5 {
                amax = amax.max(((v - v0) / (mid - m0)).abs());
            }
        }
        prev = Some((mid, v));
    }
    println!("peak {:.5} m/s, {:.5} m/s^2 over {} pulses", vmax, amax, t.len());
    assert!(t.len() > 100_000);
    assert!(vmax <= c.stage.rail.max_speed * (1.0 + 1e-6), "{vmax} m/s");
    assert!(vmax > 0.99 * c.stage.rail.max_speed, "never reached cruise: {vmax}");
    assert!(amax <= c.stage.rail.acceleration * (1.0 + 1e-3), "{amax} m/s^2");
}

#[test]
fn soft_limits_refuse_without_moving() {
    let c = config();
    let mut stage = sim_stage(&c);
    assert!(matches!(stage.move_to(0.1, 0.0), Err(StageError::NotHomed { axis: "rail" })));
    stage.home(HomingMode::TwoSpeed).unwrap();
    stage.move_to(0.2, 0.0).unwrap();
    let pulses =
        (stage.sim().unwrap().rail.truth().pulses, stage.sim().unwrap().turntable.truth().pulses);
    let e = stage.move_to(0.3, 7.0).unwrap_err();
    assert!(matches!(e, StageError::OutOfTravel { axis: "turntable", .. }), "{e}");
    let e = stage.move_to(0.65, 0.0).unwrap_err().to_string();
    assert!(e.contains("rail") && e.contains("0.65") && e.contains("refused"), "{e}");
    // Neither axis moved: the rail was not sent toward 0.3 before the table was refused.
    assert_eq!(
        pulses,
        (stage.sim().unwrap().rail.truth().pulses, stage.sim().unwrap().turntable.truth().pulses)
    );
    assert!((stage.rail.position() - 0.2).abs() < 1e-9);
    assert!(matches!(stage.set_light(1.5), Err(StageError::LightLevel(_))));
}

#[test]
fn a_switch_closing_mid_move_stops_the_axis() {
    let c = config();
    let mut stage = sim_stage(&c);
    stage.home(HomingMode::TwoSpeed).unwrap();
    stage.move_to(0.05, 0.0).unwrap();
    let sim = stage.sim().unwrap().clone();
    let at = sim.rail.truth().carriage + 0.1;
    sim.rail
        .set_faults(SimFaults { pressed_between: Some((at, at + 0.001)), ..Default::default() });
    let e = stage.move_to(0.4, 0.0).unwrap_err();
    let StageError::UnexpectedLimit { axis: "rail", at: stopped, .. } = e else { panic!("{e}") };
    // It stopped within the switch latency of the snag, far short of the target.
    let coast = c.simulator.stage.switch_latency_s * 1.5 * c.stage.rail.max_speed;
    assert!(stopped > 0.15 - 0.001 && stopped < 0.15 + coast, "stopped at {stopped}");
    assert!((sim.rail.truth().carriage - at) < coast + 0.001);
    // The home is gone until the next homing.
    assert!(matches!(stage.move_to(0.1, 0.0), Err(StageError::NotHomed { .. })));
    sim.rail.set_faults(SimFaults::default());
    stage.home(HomingMode::TwoSpeed).unwrap();
    stage.move_to(0.4, 0.0).unwrap();
}

#[test]
fn homing_faults_are_named() {
    let c = config();
    let mut stage = sim_stage(&c);
    stage.sim().unwrap().rail.set_faults(SimFaults { switch_dead: true, ..Default::default() });
    let e = stage.home(HomingMode::TwoSpeed).unwrap_err();
    assert!(matches!(e, StageError::SwitchNeverTripped { axis: "rail", .. }), "{e}");
    assert!(e.to_string().contains("never tripped within 0.65 m"), "{e}");

    let mut stage = sim_stage(&c);
    stage
        .sim()
        .unwrap()
        .turntable
        .set_faults(SimFaults { switch_stuck: true, ..Default::default() });
    let e = stage.home(HomingMode::TwoSpeed).unwrap_err();
    assert!(matches!(e, StageError::SwitchNeverReleased { axis: "turntable", .. }), "{e}");

    // A timeout shorter than the seek: the clock is simulated, the limit is not skipped.
    let mut slow = c.clone();
    slow.stage.rail.homing.timeout_s = 5.0;
    let mut stage = sim_stage(&slow);
    stage.sim().unwrap().rail.push(0.5);
    assert!(matches!(
        stage.home(HomingMode::TwoSpeed),
        Err(StageError::HomingTimeout { axis: "rail", .. })
    ));
}

#[test]
fn missed_steps_show_up_as_position_error() {
    let mut c = config();
    c.simulator.stage.missed_step_probability = 1e-3;
    // A drive without repeatable errors, so the only error is the missed steps'.
    c.simulator.as_built = None;
    let mut stage = sim_stage(&c);
    stage.home(HomingMode::TwoSpeed).unwrap();
    let sim = stage.sim().unwrap().clone();
    let before = (sim.rail.truth().missed, sim.actual().0 - stage.rail.position());
    stage.move_to(0.4, 0.0).unwrap();
    let missed = sim.rail.truth().missed - before.0;
    let error = sim.actual().0 - stage.rail.position() - before.1;
    assert!(missed > 50, "{missed} missed of 160000");
    // Each missed step leaves the carriage one step short of the count.
    assert!(
        (error + missed as f64 * stage.rail.spec.step).abs() < 1e-9,
        "error {error}, {missed} missed"
    );
}
