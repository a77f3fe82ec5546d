//! The stage daemon: serves `stage/command` with the stage library (simulated or rppal
//! backend) and publishes `stage/state`. Commands run on a worker thread so the daemon keeps
//! watching for SIGINT and SIGTERM (the supervisor's death arrives as SIGTERM too): a signal
//! stops a move at its next step, and the drivers and the light are switched off on the way out.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Result;
use iceoryx2::port::update_connections::UpdateConnections;
use testbed_core::record::monotonic_ns;
use testbed_core::rig::Rig;
use testbed_core::Config;
use testbed_ipc_types::*;
use testbed_stage::{HomingMode, Stage, StageError};

use crate::ipc;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Backend {
    /// The simulated stage (backlash, switch trip points, step counting).
    Sim,
    /// The Raspberry Pi's GPIO through rppal.
    Rpi,
}

pub fn run(config: &Config, domain: &str, backend: Backend, time_scale: f64) -> Result<()> {
    let mut stage = match backend {
        Backend::Sim => Stage::simulated(config, time_scale),
        Backend::Rpi => Stage::raspberry_pi(config)?,
    };
    let settle = Duration::from_secs_f64(
        config.stage.settle_s * if backend == Backend::Sim { time_scale } else { 1.0 },
    );
    let stop = Arc::new(AtomicBool::new(false));
    stage.set_stop_flag(stop.clone());

    let node = ipc::node("stage")?;
    let publisher = ipc::stage_state(&node, domain)?.publisher_builder().create()?;
    let notifier = ipc::event(&node, domain, names::STAGE_STATE)?.notifier_builder().create()?;
    let server = ipc::stage_commands(&node, domain)?.server_builder().create()?;
    let rig = Rig::from_config(&config.stage.geometry);
    let mut station = 0u32;
    let publish = |stage: &Stage, station: u32, settled: bool| -> Result<()> {
        publisher.send_copy(state_of(stage, &rig, station, settled))?;
        notifier.notify()?;
        Ok(())
    };
    publish(&stage, station, false)?;
    tracing::info!("stage ({backend:?}) ready on testbed/{domain}");

    let mut interrupted = false;
    while !interrupted && node.wait(ipc::COMMAND_POLL).is_ok() {
        // Connect subscribers that arrived since (bench tools): they get the history sample now.
        publisher.update_connections()?;
        while let Some(request) = server.receive()? {
            let cmd = *request.payload();
            publish(&stage, station, false)?;
            // The command runs on its own thread; this one watches for signals meanwhile.
            let result = std::thread::scope(|s| {
                let worker = s.spawn(|| execute(&mut stage, &cmd));
                while !worker.is_finished() {
                    if node.wait(Duration::from_millis(10)).is_err()
                        && !stop.swap(true, Ordering::Relaxed)
                    {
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
                Ok(()) => {
                    if cmd.kind == STAGE_GOTO {
                        station = cmd.station;
                    }
                    if cmd.kind != STAGE_DISABLE {
                        std::thread::sleep(settle);
                    }
                    publish(&stage, station, cmd.kind != STAGE_DISABLE)?;
                    Reply { ok: 1, code: REPLY_OK, value: station as u64 }
                }
                Err(e) => {
                    tracing::error!("{e}");
                    publish(&stage, station, false)?;
                    Reply { ok: 0, code: reply_code(&e), value: 0 }
                }
            };
            request.send_copy(reply)?;
            if interrupted {
                break;
            }
        }
    }
    stage.disable();
    publish(&stage, station, false)?;
    tracing::info!("stage disabled: drivers off, light off");
    Ok(())
}

/// The wire state of a stage: positions from the step counts, the truth pose derived from
/// them, and (simulated only) where the carriage really is.
pub fn state_of(stage: &Stage, rig: &Rig, station: u32, settled: bool) -> StageState {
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
        truth: ipc::to_wire(&rig.camera_pose(rail, table)),
        stamp_ns: monotonic_ns(),
        sim_rail_m,
        sim_turntable_rad,
    }
}

fn execute(stage: &mut Stage, cmd: &StageCommand) -> Result<(), StageError> {
    match cmd.kind {
        STAGE_HOME => {
            stage.home(HomingMode::TwoSpeed)?;
            tracing::info!("homed");
            Ok(())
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
            Ok(())
        }
        STAGE_DISABLE => {
            stage.disable();
            Ok(())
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
