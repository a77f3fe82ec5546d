//! The CSV logger: one flushed `run.csv` row per estimate (estimate and truth side by side).
//! It can attach to a pipeline that is already running; it never overwrites a file.

use std::path::Path;

use anyhow::Result;
use testbed_core::record::{FrameContext, RunRow, RunWriter};
use testbed_core::Config;
use testbed_ipc_types::*;

use crate::channel;
use crate::runner::{Runner, Woke};
use crate::wire;

/// The run.csv row for an estimate: `range_m` is the stand-off along the rail.
pub fn row(config: &Config, e: &PoseEstimate, t0_ns: u64) -> RunRow {
    let h = &e.header;
    let ctx = FrameContext {
        frame_seq: h.seq,
        station: h.station,
        t_s: h.stamps.captured_ns.saturating_sub(t0_ns) as f64 * 1e-9,
        range_m: config.stage.geometry.rail_zero_m - h.rail_m,
        rail_m: h.rail_m,
        turntable_deg: h.turntable_rad.to_degrees(),
        light_level: h.light_level,
    };
    let report = testbed_core::mekf::UpdateReport {
        n_obs: e.n_obs,
        n_accepted: e.n_accepted,
        n_gated: e.n_gated,
        nis: e.nis,
        nis_dof: e.nis_dof,
        residual_rms_px: e.residual_rms_px,
        iterations: e.iterations,
        starvation: e.starvation,
        gate_chi2: 0.0,
        coasted: e.coasted != 0,
    };
    let d = &e.detection;
    RunRow {
        predicted: d.predicted,
        searched: d.searched,
        missed: d.missed,
        not_predicted: d.not_predicted,
        tracks_lost: d.tracks_lost,
        new_tracks: d.new_tracks,
        truth_mismatches: d.truth_mismatches,
        global_association: d.global,
        ..RunRow::new(
            &ctx,
            &wire::from_wire(&h.truth),
            &wire::from_wire(&e.estimate),
            &wire::covariance_from_wire(&e.covariance),
            &report,
            wire::row_stamps(&h.stamps),
        )
    }
}

pub fn run(config: &Config, domain: &str, out: &Path) -> Result<()> {
    let mut writer = RunWriter::create(out)?;
    let runner = Runner::new(channel::node("logger")?)?;
    let input = channel::estimates(runner.node(), config, domain)?.receiver()?;
    let _input = runner.waitset.attach_notification(&input.listener)?;
    let mut t0 = None;
    let mut rows = 0u64;
    tracing::info!("logger attached to {}, writing {}", input.name(), out.display());
    loop {
        let woke = runner.wait(std::time::Duration::MAX, |_| Ok(()))?;
        // Drain on every wake, and once more on shutdown: nothing received is lost.
        input.take_wakeups()?;
        while let Some(sample) = input.receive()? {
            let e: &PoseEstimate = sample.payload();
            let t0_ns = *t0.get_or_insert(e.header.stamps.captured_ns);
            writer.write(&row(config, e, t0_ns))?;
            rows += 1;
        }
        if woke == Woke::Stop {
            break;
        }
    }
    tracing::info!("logger wrote {rows} rows");
    Ok(())
}
