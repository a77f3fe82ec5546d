//! The stage daemon with the simulated stage (minimal model: commanded positions reached
//! exactly after the trapezoidal move time and the settle time; backlash, homing switches
//! and step counting come with the stage issue). It serves `stage/command` and publishes
//! `stage/state`; on shutdown it publishes the drivers disabled and the light off.

use std::time::Duration;

use anyhow::Result;
use testbed_core::rig::Rig;
use testbed_core::record::monotonic_ns;
use testbed_core::Config;
use testbed_ipc_types::*;
use testbed_sim::sweep::move_duration;

use crate::ipc;

pub fn run(config: &Config, domain: &str, time_scale: f64) -> Result<()> {
    let node = ipc::node("stage")?;
    let publisher = ipc::stage_state(&node, domain)?.publisher_builder().create()?;
    let notifier = ipc::event(&node, domain, names::STAGE_STATE)?.notifier_builder().create()?;
    let server = ipc::stage_commands(&node, domain)?.server_builder().create()?;
    let rig = Rig::from_config(&config.stage.geometry);
    let mut state = StageState { enabled: 1, ..StageState::default() };
    let publish = |s: &mut StageState| -> Result<()> {
        s.stamp_ns = monotonic_ns();
        s.truth = ipc::to_wire(&rig.camera_pose(s.rail_m, s.turntable_rad));
        publisher.send_copy(*s)?;
        notifier.notify()?;
        Ok(())
    };
    publish(&mut state)?;
    tracing::info!("stage (simulated) ready on testbed/{domain}");
    let sleep = |s: f64| std::thread::sleep(Duration::from_secs_f64((s * time_scale).max(0.0)));
    while node.wait(ipc::COMMAND_POLL).is_ok() {
        while let Some(request) = server.receive()? {
            let cmd = *request.payload();
            let reply = match cmd.kind {
                STAGE_HOME => {
                    state.settled = 0;
                    publish(&mut state)?;
                    let r = &config.stage.rail;
                    sleep(state.rail_m / r.homing.seek_speed + r.homing.backoff / r.homing.slow_speed * 2.0);
                    state.rail_m = 0.0;
                    state.turntable_rad = 0.0;
                    state.homed = 1;
                    state.settled = 1;
                    publish(&mut state)?;
                    Reply { ok: 1, code: REPLY_OK, value: 0 }
                }
                STAGE_GOTO if state.homed == 0 => Reply { ok: 0, code: REPLY_NOT_HOMED, value: 0 },
                STAGE_GOTO if !(0.0..=config.stage.rail.travel).contains(&cmd.rail_m) || !(0.0..=config.stage.turntable.travel).contains(&cmd.turntable_rad) => {
                    tracing::warn!("refused: rail {} m, turntable {} rad outside travel", cmd.rail_m, cmd.turntable_rad);
                    Reply { ok: 0, code: REPLY_OUT_OF_TRAVEL, value: 0 }
                }
                STAGE_GOTO => {
                    state.settled = 0;
                    publish(&mut state)?;
                    let (r, t) = (&config.stage.rail, &config.stage.turntable);
                    let moving = move_duration(cmd.rail_m - state.rail_m, r.max_speed, r.acceleration)
                        .max(move_duration(cmd.turntable_rad - state.turntable_rad, t.max_speed, t.acceleration));
                    sleep(moving + config.stage.settle_s);
                    state.rail_m = cmd.rail_m;
                    state.turntable_rad = cmd.turntable_rad;
                    state.light_level = cmd.light_level;
                    state.station = cmd.station;
                    state.settled = 1;
                    publish(&mut state)?;
                    Reply { ok: 1, code: REPLY_OK, value: cmd.station as u64 }
                }
                STAGE_DISABLE => {
                    state.enabled = 0;
                    state.light_level = 0.0;
                    publish(&mut state)?;
                    Reply { ok: 1, code: REPLY_OK, value: 0 }
                }
                _ => Reply { ok: 0, code: REPLY_FAILED, value: 0 },
            };
            request.send_copy(reply)?;
        }
    }
    // SIGINT / SIGTERM (or the supervisor's end): drivers off, light off.
    state.enabled = 0;
    state.light_level = 0.0;
    publish(&mut state)?;
    tracing::info!("stage disabled");
    Ok(())
}
