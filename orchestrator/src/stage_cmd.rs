//! `testbed stage`: bench work on the stage. Commands go to the stage daemon of a domain (run
//! `testbed daemon stage --backend rpi --domain bench` on the Pi), so the home survives between
//! commands; `--dry-run` runs them on a simulated stage in this process instead and shows
//! what the hardware would do. `budget` needs neither.

use std::time::{Duration, Instant};

use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Subcommand};
use testbed_config::edit;
use testbed_config::Config;
use testbed_ipc_types::*;
use testbed_pipeline::channel::{self, CommandClient, Receiver};
use testbed_pipeline::runner::Runner;
use testbed_stage::{HomingMode, Stage};

#[derive(Args)]
pub struct StageArgs {
    #[command(subcommand)]
    pub action: Action,
    /// The pipeline domain whose stage daemon takes the command (default: ipc.domain).
    #[arg(long, global = true, value_parser = testbed_pipeline::args::domain)]
    pub domain: Option<String>,
    /// Run on a simulated stage in this process (homed first), not on the daemon.
    #[arg(long, global = true)]
    pub dry_run: bool,
    /// With --dry-run: step on the real clock, as the Pi does, and report step timing jitter.
    #[arg(long, global = true, requires = "dry_run")]
    pub real_time: bool,
}

#[derive(Subcommand, Clone, Copy)]
pub enum Action {
    /// Two-speed homing of both axes.
    Home,
    /// Move the rail to a position from home (mm).
    Move {
        #[arg(long)]
        rail_mm: f64,
    },
    /// Turn the table to an angle (degrees).
    Turn {
        #[arg(long)]
        deg: f64,
    },
    /// Set the light's duty cycle (0..1).
    Light {
        #[arg(long)]
        level: f64,
    },
    /// Print the stage state.
    Status,
    /// Print the ground-truth error budget from config.
    Budget,
    /// Home N times from spread positions and print the drivers' phases where the switches
    /// stopped: the trigger phases for stepper-phase homing (`homing.trigger_phase`).
    Phase {
        #[arg(long, default_value_t = 10)]
        homings: u32,
        /// Write the trigger phases into the config file.
        #[arg(long)]
        write: bool,
    },
}

pub fn run(config_path: &Path, config: &Config, args: &StageArgs) -> Result<()> {
    match (args.action, args.dry_run) {
        (Action::Budget, _) => {
            let far = config.run.stations_m.iter().cloned().fold(0.0, f64::max);
            let terms = testbed_stage::budget::terms(config)?;
            print!("{}", testbed_stage::budget::to_table(&terms, far));
            Ok(())
        }
        (Action::Phase { homings, write }, dry_run) => {
            let phases = if dry_run {
                phases_simulated(config, homings)?
            } else {
                let domain = args.domain.as_deref().unwrap_or(&config.ipc.domain);
                phases_on_daemon(config, domain, homings)?
            };
            trigger_phases(config_path, config, &phases, write)
        }
        (action, true) => dry_run(config, action, args.real_time),
        (action, false) => {
            on_daemon(config, action, args.domain.as_deref().unwrap_or(&config.ipc.domain))
        }
    }
}

fn dry_run(config: &Config, action: Action, real_time: bool) -> Result<()> {
    let seed = config.simulator.seed;
    let mut stage = if real_time {
        Stage::simulated_real_time(config, seed)?
    } else {
        Stage::simulated(config, 0.0, seed)?
    };
    let started = Instant::now();
    let clock0 = stage.rail.clock().now();
    stage.home(HomingMode::TwoSpeed)?;
    let homing_s = stage.rail.clock().now() - clock0;
    println!("homed (simulated: {homing_s:.1} s of stage time)");
    stage.take_jitter();
    let (rail, table) = (stage.rail.position(), stage.turntable.position());
    let t0 = (stage.rail.clock().now(), stage.turntable.clock().now());
    match action {
        Action::Move { rail_mm } => stage.move_to(rail_mm * 1e-3, table)?,
        Action::Turn { deg } => stage.move_to(rail, deg.to_radians())?,
        Action::Light { level } => stage.set_light(level)?,
        Action::Home | Action::Status | Action::Budget | Action::Phase { .. } => {}
    }
    let moving = (stage.rail.clock().now() - t0.0).max(stage.turntable.clock().now() - t0.1);
    let rig = testbed_scene::rig::Rig::from_config(&config.stage.geometry);
    let first = config.run.first_light();
    let arm = [first.arm_rad, first.elevation_rad];
    print_status(&testbed_pipeline::stage::state_of(&stage, &rig, 0, arm, true));
    if let Some(sim) = stage.sim() {
        let (r, t) = sim.actual();
        println!(
            "simulated truth: carriage {:.4} mm, table {:.5} deg ({} rail pulses, {} missed); move took {moving:.2} s of stage time, {:.2} s here",
            r * 1e3, t.to_degrees(), sim.rail.truth().pulses, sim.rail.truth().missed, started.elapsed().as_secs_f64()
        );
    }
    if real_time {
        let (r, _) = stage.take_jitter();
        if !r.is_empty() {
            let us = |q: f64| r.value_at_quantile(q) as f64 * 1e-3;
            println!("step lateness over {} rail steps: p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us", r.len(), us(0.5), us(0.99), us(0.999), r.max() as f64 * 1e-3);
        }
    }
    Ok(())
}

fn on_daemon(config: &Config, action: Action, domain: &str) -> Result<()> {
    let runner = Runner::new(channel::node("stage-cli")?)?;
    let states = channel::stage_state(runner.node(), config, domain)?.receiver()?;
    let commands = channel::stage_commands(runner.node(), domain)?;
    if commands.number_of_servers() == 0 {
        bail!(
            "no stage daemon on domain {domain}: start one with `testbed daemon stage --domain \
             {domain} --backend rpi` (or use --dry-run)"
        );
    }
    let state = current_state(&runner, &states, Duration::from_secs(2))?.ok_or_else(|| {
        anyhow!("the stage daemon on domain {domain} published no state within 2 s")
    })?;
    let goto = |rail_m: f64, turntable_rad: f64, light_level: f64| StageCommand {
        kind: STAGE_GOTO,
        station: state.station,
        rail_m,
        turntable_rad,
        light_level,
        // The arm stays where it is: these commands do not move it.
        light_arm_rad: state.light_arm_rad,
        light_elevation_rad: state.light_elevation_rad,
    };
    let cmd = match action {
        Action::Status => {
            print_status(&state);
            return Ok(());
        }
        Action::Home => StageCommand { kind: STAGE_HOME, ..Default::default() },
        Action::Move { rail_mm } => goto(rail_mm * 1e-3, state.turntable_rad, state.light_level),
        Action::Turn { deg } => goto(state.rail_m, deg.to_radians(), state.light_level),
        Action::Light { level } => goto(state.rail_m, state.turntable_rad, level),
        Action::Budget | Action::Phase { .. } => unreachable!("handled before"),
    };
    send_and_wait(&runner, config, &commands.client()?, cmd)?;
    if let Some(s) = current_state(&runner, &states, Duration::from_millis(200))? {
        print_status(&s);
    }
    Ok(())
}

/// Send one command to a stage daemon and wait for its reply: homing from the far end at
/// seek speed takes a minute or so, moves less.
pub fn send_and_wait(
    runner: &Runner,
    config: &Config,
    client: &CommandClient<StageCommand>,
    cmd: StageCommand,
) -> Result<Reply> {
    let _replies = runner.waitset.attach_notification(&client.listener)?;
    let pending = client.send(cmd)?;
    let timeout = Duration::from_secs_f64(
        config.stage.rail.homing.timeout_s.max(config.stage.turntable.homing.timeout_s) + 30.0,
    );
    let reply = runner
        .wait_until(Instant::now() + timeout, timeout, || client.try_reply(&pending))
        .context("the daemon finishes or stops the move on its own")?
        .ok_or_else(|| anyhow!("no reply from the stage daemon within {timeout:?}"))?;
    if reply.code != REPLY_OK {
        bail!("the stage refused: {} (the daemon's log says why)", reply_meaning(reply.code));
    }
    Ok(reply)
}

/// The truth's uncertainty for a run on `config`'s stage: its budget's terms by what they are
/// errors of.
pub fn truth_model(config: &Config) -> Result<testbed_scene::truth::TruthModel> {
    Ok(testbed_stage::budget::truth_model(config, &testbed_stage::budget::terms(config)?))
}

/// The `k`-th of `n` places to home from: spread over both axes' travel.
fn spread(config: &Config, k: u32, n: u32) -> (f64, f64) {
    let f = (k as f64 + 0.5) / n.max(1) as f64;
    (f * config.stage.rail.travel, f * config.stage.turntable.travel)
}

/// `stage phase --dry-run`: the homings on a simulated stage in this process.
fn phases_simulated(config: &Config, homings: u32) -> Result<Vec<HomePhases>> {
    let mut stage = Stage::simulated(config, 0.0, config.simulator.seed)?;
    let mut out = Vec::new();
    for k in 0..homings {
        if stage.is_homed() {
            let (rail, table) = spread(config, k, homings);
            stage.move_to(rail, table)?;
        }
        let (rail, table) = stage.home(HomingMode::TwoSpeed)?;
        out.push(HomePhases { rail: rail.phase, turntable: table.phase });
    }
    Ok(out)
}

/// `stage phase` on a stage daemon: each homing's reply carries the phases.
fn phases_on_daemon(config: &Config, domain: &str, homings: u32) -> Result<Vec<HomePhases>> {
    let runner = Runner::new(channel::node("stage-cli")?)?;
    let commands = channel::stage_commands(runner.node(), domain)?;
    if commands.number_of_servers() == 0 {
        bail!("no stage daemon on domain {domain}: start one with `testbed daemon stage --domain {domain} --backend rpi` (or use --dry-run)");
    }
    let client = commands.client()?;
    let mut out = Vec::new();
    for k in 0..homings {
        if k > 0 {
            let (rail_m, turntable_rad) = spread(config, k, homings);
            let goto =
                StageCommand { kind: STAGE_GOTO, rail_m, turntable_rad, ..Default::default() };
            send_and_wait(&runner, config, &client, goto)?;
        }
        let home = StageCommand { kind: STAGE_HOME, ..Default::default() };
        let reply = send_and_wait(&runner, config, &client, home)?;
        out.push(HomePhases::of_value(reply.value));
        println!("homing {}/{homings}: {:?}", k + 1, out[out.len() - 1]);
    }
    Ok(out)
}

/// Print each axis's phases, the trigger phase they give and its margin; with `write`, set
/// `homing.trigger_phase` in the config file.
fn trigger_phases(
    config_path: &Path,
    config: &Config,
    phases: &[HomePhases],
    write: bool,
) -> Result<()> {
    let mut edits = Vec::new();
    for (axis, c, seen) in [
        ("rail", &config.stage.rail, phases.iter().map(|p| p.rail).collect::<Option<Vec<_>>>()),
        ("turntable", &config.stage.turntable, phases.iter().map(|p| p.turntable).collect()),
    ] {
        let Some(seen) = seen else {
            println!("{axis}: the driver reports no phase (stepper-phase homing needs the TMC2209's UART, stage.{axis}.uart)");
            continue;
        };
        let cycle = 4 * c.microsteps;
        let (trigger, spread) = testbed_stage::motion::trigger_phase(&seen, cycle)
            .ok_or_else(|| anyhow!("{axis}: no homing to take the phase from"))?;
        println!(
            "{axis}: phases {seen:?} of {cycle}: trigger phase {trigger}, the farthest stop {spread} away (zero repeats while every stop is within {})",
            cycle / 2
        );
        if 4 * spread >= cycle {
            bail!("{axis}: the stops scatter by {spread} phases, more than a quarter of a cycle: the switch is too coarse for stepper-phase homing (or it slips); fix it before setting a trigger phase");
        }
        edits.push((format!("stage.{axis}.homing.trigger_phase"), trigger.to_string()));
    }
    if write && !edits.is_empty() {
        let edits: Vec<(&str, String)> =
            edits.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
        edit::set_in_place(config_path, &edits)?;
        println!("wrote the trigger phases into {}", config_path.display());
    }
    Ok(())
}

fn print_status(s: &StageState) {
    println!(
        "homed {} settled {} | rail {:.4} mm | turntable {:.4} deg | light {:.2}, arm {:.1} deg at {:.1} deg elevation | camera in body frame [{:.4}, {:.4}, {:.4}] m",
        s.homed == 1, s.settled == 1, s.rail_m * 1e3, s.turntable_rad.to_degrees(), s.light_level, s.light_arm_rad.to_degrees(), s.light_elevation_rad.to_degrees(), s.truth.p[0], s.truth.p[1], s.truth.p[2]
    );
}

/// The stage's current state for a new subscriber: the stage daemon hands over its history
/// sample when it next connects subscribers (every 50 ms), which raises no event, so this
/// looks every 10 ms up to `timeout`.
pub fn current_state(
    runner: &Runner,
    states: &Receiver<StageState>,
    timeout: Duration,
) -> Result<Option<StageState>> {
    runner.wait_until(Instant::now() + timeout, Duration::from_millis(10), || states.latest())
}
