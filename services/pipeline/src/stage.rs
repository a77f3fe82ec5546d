//! The stage daemon: serves `stage/command` with the stage library (simulated or rppal
//! backend) and publishes `stage/state`. Commands run on a worker thread so the daemon keeps
//! watching for SIGINT and SIGTERM (the supervisor's death arrives as SIGTERM too): a signal
//! stops a move at its next step, and the drivers and the light are switched off on the way out.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Result;
use iceoryx2::port::update_connections::UpdateConnections;
use testbed_config::Config;
use testbed_estimator::record::monotonic_ns;
use testbed_ipc_types::*;
use testbed_scene::rig::Rig;
use testbed_stage::{HomingMode, Stage, StageError};

pub use crate::args::Backend;
use crate::args::StageArgs;
use crate::channel;
use crate::runner::{self, Runner};
use crate::wire;

/// How often the state publisher connects subscribers that arrived since (a bench tool gets
/// the history sample then), and how often a running command checks for a stop signal.
const CONNECT_INTERVAL: Duration = Duration::from_millis(50);
const SIGNAL_CHECK: Duration = Duration::from_millis(10);

pub fn run(config: &Config, args: &StageArgs) -> Result<()> {
    let (backend, time_scale) = (args.backend, args.time_scale);
    let mut stage = match backend {
        Backend::Sim => Stage::simulated(config, time_scale, args.seed)?,
        Backend::Rpi => Stage::raspberry_pi(config)?,
    };
    let settle = Duration::from_secs_f64(
        config.stage.settle_s * if backend == Backend::Sim { time_scale } else { 1.0 },
    );
    let stop = Arc::new(AtomicBool::new(false));
    stage.set_stop_flag(stop.clone());

    let runner = Runner::new(channel::node("stage")?)?;
    let node = runner.node();
    let states = channel::stage_state(node, config, &args.domain)?.sender()?;
    let server = channel::stage_commands(node, &args.domain)?.server()?;
    let _requests = runner.waitset.attach_notification(&server.listener)?;
    let _connect = runner.waitset.attach_interval(CONNECT_INTERVAL)?;
    let rig = Rig::from_config(&config.stage.geometry);
    let mut station = 0u32;
    // The light arm has no motor: the daemon records where the last move command says it is
    // (on the rig the supervisor had the operator set it first).
    let first = config.run.first_light();
    let mut arm = [first.arm_rad, first.elevation_rad];
    let publish = |stage: &Stage, station: u32, arm: [f64; 2], settled: bool| -> Result<()> {
        states.send(state_of(stage, &rig, station, arm, settled))
    };
    publish(&stage, station, arm, false)?;
    tracing::info!(
        "stage ({backend:?}) ready on {}",
        names::service(&args.domain, names::STAGE_COMMAND)
    );

    let mut interrupted = false;
    let result = runner.run(|_| {
        states.publisher.update_connections()?;
        while let Some(request) = server.receive()? {
            let cmd = *request.payload();
            publish(&stage, station, arm, false)?;
            // The command runs on its own thread; this one watches for SIGINT and SIGTERM
            // meanwhile (a signal stops a move at its next step).
            let result = std::thread::scope(|s| {
                let worker = s.spawn(|| execute(&mut stage, &cmd));
                while !worker.is_finished() {
                    if !runner::sleep(node, SIGNAL_CHECK) && !stop.swap(true, Ordering::Relaxed) {
                        tracing::warn!("signal: stopping the move");
                        interrupted = true;
                    }
                }
                worker.join().unwrap_or_else(|_| {
                    Err(StageError::Hardware {
                        axis: "stage",
                        message: "command thread panicked".into(),
                    })
                })
            });
            let reply = match result {
                Ok(value) => {
                    if cmd.kind == STAGE_GOTO {
                        station = cmd.station;
                        arm = [cmd.light_arm_rad, cmd.light_elevation_rad];
                    }
                    if cmd.kind != STAGE_DISABLE {
                        std::thread::sleep(settle);
                    }
                    publish(&stage, station, arm, cmd.kind != STAGE_DISABLE)?;
                    Reply { code: REPLY_OK, value: value.unwrap_or(station as u64) }
                }
                Err(e) => {
                    tracing::error!("{e}");
                    publish(&stage, station, arm, false)?;
                    Reply { code: reply_code(&e), value: 0 }
                }
            };
            server.reply(request, reply)?;
            if interrupted {
                return Err(Interrupted.into());
            }
        }
        Ok(())
    });
    stage.disable();
    publish(&stage, station, arm, false)?;
    tracing::info!("stage disabled: drivers off, light off");
    match result {
        Err(e) if e.is::<Interrupted>() => Ok(()),
        other => other,
    }
}

/// A signal stopped a command: the daemon stops after replying.
#[derive(Debug, thiserror::Error)]
#[error("interrupted")]
struct Interrupted;

/// The wire state of a stage: positions from the step counts, the truth pose derived from
/// them, (simulated only) where the carriage really is, and the light arm's `[azimuth,
/// elevation]` (rad).
pub fn state_of(
    stage: &Stage,
    rig: &Rig,
    station: u32,
    arm: [f64; 2],
    settled: bool,
) -> StageState {
    let (rail, table) = (stage.rail.position(), stage.turntable.position());
    let (sim_rail_m, sim_turntable_rad) = stage.sim().map_or((f64::NAN, f64::NAN), |s| s.actual());
    StageState {
        station,
        settled: settled as u32,
        homed: stage.is_homed() as u32,
        // Homed implies energized: disabling (or a fault) drops the home.
        enabled: stage.is_homed() as u32,
        rail_m: rail,
        turntable_rad: table,
        light_level: stage.light_level(),
        truth: wire::to_wire(&rig.camera_pose(rail, table)),
        stamp_ns: monotonic_ns(),
        sim_rail_m,
        sim_turntable_rad,
        light_arm_rad: arm[0],
        light_elevation_rad: arm[1],
    }
}

/// Carry out one command; a homing's reply value is the phases it found (`HomePhases`).
fn execute(stage: &mut Stage, cmd: &StageCommand) -> Result<Option<u64>, StageError> {
    match cmd.kind {
        STAGE_HOME => {
            let (rail, table) = stage.home(HomingMode::TwoSpeed)?;
            let phases = HomePhases { rail: rail.phase, turntable: table.phase };
            tracing::info!(
                "homed (driver phases at the switch: rail {:?}, turntable {:?}; zero moved {} \
                 and {} microsteps by stepper-phase homing)",
                phases.rail,
                phases.turntable,
                rail.offset_steps,
                table.offset_steps
            );
            Ok(Some(phases.to_value()))
        }
        STAGE_GOTO => {
            stage.move_to(cmd.rail_m, cmd.turntable_rad)?;
            stage.set_light(cmd.light_level)?;
            if stage.rail.clock().is_real() {
                let (r, t) = stage.take_jitter();
                let us = |h: &testbed_stage::motion::Jitter, q: f64| {
                    h.value_at_quantile(q) as f64 * 1e-3
                };
                tracing::info!("station {}: step lateness rail p50 {:.1} us p99 {:.1} max {:.1}; turntable p99 {:.1} us", cmd.station, us(&r, 0.5), us(&r, 0.99), r.max() as f64 * 1e-3, us(&t, 0.99));
            }
            Ok(None)
        }
        STAGE_DISABLE => {
            stage.disable();
            Ok(None)
        }
        other => Err(StageError::Hardware {
            axis: "stage",
            message: format!("unknown command kind {other}"),
        }),
    }
}

fn reply_code(e: &StageError) -> u32 {
    match e {
        StageError::OutOfTravel { .. } | StageError::LightLevel(_) => REPLY_OUT_OF_TRAVEL,
        StageError::NotHomed { .. } => REPLY_NOT_HOMED,
        StageError::UnexpectedLimit { .. } => REPLY_LIMIT_TRIPPED,
        e if e.is_homing() => REPLY_HOMING_FAILED,
        _ => REPLY_FAILED,
    }
}
