//! The CSV logger: one flushed `run.csv` row per estimate (estimate and truth side by side).
//! It can attach to a pipeline that is already running; it never overwrites a file.

use std::path::Path;

use anyhow::{Context, Result};
use nalgebra::Vector3;
use testbed_config::Config;
use testbed_estimator::record::{FrameContext, RunRow, RunWriter};
use testbed_ipc_types::*;
use testbed_scene::lighting;

use crate::args::LoggerArgs;
use crate::channel::{self, Receiver};
use crate::runner::{Runner, Woke};
use crate::wire;

/// The run.csv row for an estimate: `range_m` is the stand-off along the rail.
pub fn row(config: &Config, e: &PoseEstimate, t0_ns: u64) -> RunRow {
    let h = &e.header;
    let ctx = FrameContext {
        frame_seq: h.seq,
        station: h.station,
        attempt: h.attempt,
        t_s: h.stamps.captured_ns.saturating_sub(t0_ns) as f64 * 1e-9,
        range_m: config.stage.geometry.rail_zero_m - h.rail_m,
        rail_m: h.rail_m,
        turntable_deg: h.turntable_rad.to_degrees(),
        light: wire::light_of_frame(h),
        illumination: lighting::of_frame(
            config,
            &wire::light_of_frame(h),
            h.turntable_rad,
            &Vector3::from(h.truth.p),
        ),
    };
    let report = testbed_estimator::mekf::UpdateReport {
        n_obs: e.n_obs,
        n_accepted: e.n_accepted,
        n_gated: e.n_gated,
        nis: e.nis,
        nis_dof: e.nis_dof,
        residual_rms_px: e.residual_rms_px,
        residual_rms_sigma: e.residual_rms_sigma,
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
        unrefined: d.unrefined,
        searched_whole: d.searched_whole,
        lit_in_view: d.lit_in_view,
        shadowed_in_view: d.shadowed_in_view,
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

/// The run's own logger (`testbed daemon logger`): on the lossless estimates, so run.csv has
/// every row; the supervisor checks it. Restarted (or for a resumed run) it appends.
pub fn run(config: &Config, args: &LoggerArgs) -> Result<()> {
    let runner = Runner::new(channel::node("logger")?)?;
    let input = channel::estimates(runner.node(), config, &args.domain)?.receiver()?;
    let out = &args.out;
    let writer = if args.append {
        let (writer, cut) = RunWriter::append(out)?;
        if cut > 0 {
            tracing::warn!(
                "{}: its last line was cut off ({cut} bytes, no newline) and is removed",
                out.display()
            );
        }
        writer
    } else {
        RunWriter::create(out)?
    };
    log(config, &runner, &input, (writer, out), args.t0_ns, None, &mut || false)
}

/// A logger attached by hand (`testbed log`): an observer on the bounded copy, so one that
/// stops draining never holds the pipeline. What it loses is written down: `FILE.gaps.csv`
/// gets one row per gap (the last estimate index before it, and how many are missing).
pub fn attach(config: &Config, domain: &str, out: &Path) -> Result<()> {
    let runner = Runner::new(channel::node("logger")?)?;
    let channel = channel::observed_estimates(runner.node(), config, domain)?;
    let input = channel.receiver()?;
    let mut gaps_file = out.as_os_str().to_owned();
    gaps_file.push(".gaps.csv");
    let writer = RunWriter::create(out)?;
    let _tick = runner.waitset.attach_interval(std::time::Duration::from_secs(1))?;
    let mut ended = crate::observer::PipelineEnd::new(&channel);
    let gaps = Some(Path::new(&gaps_file));
    log(config, &runner, &input, (writer, out), None, gaps, &mut || ended.check())?;
    if let Some(why) = ended.why() {
        tracing::info!("{why}: the logger stops");
    }
    Ok(())
}

fn log(
    config: &Config,
    runner: &Runner,
    input: &Receiver<PoseEstimate>,
    (mut writer, out): (RunWriter, &Path),
    t0_ns: Option<u64>,
    gaps_file: Option<&Path>,
    ended: &mut dyn FnMut() -> bool,
) -> Result<()> {
    let _input = runner.waitset.attach_notification(&input.listener)?;
    let mut gaps = Gaps::default();
    let mut t0 = t0_ns;
    let mut rows = 0u64;
    tracing::info!("logger attached to {}, writing {}", input.name(), out.display());
    loop {
        let woke = runner.wait(std::time::Duration::MAX, |_| Ok(()))?;
        // Drain on every wake, and once more on shutdown: nothing received is lost.
        input.take_wakeups()?;
        while let Some(sample) = input.receive()? {
            let e: &PoseEstimate = sample.payload();
            if let (Some(missing), Some(file)) = (gaps.note(e.index), gaps_file) {
                tracing::warn!(
                    "{missing} estimates before index {} were lost (this logger fell behind)",
                    e.index
                );
                gaps.write(file, e.index, missing)?;
            }
            let t0_ns = *t0.get_or_insert(e.header.stamps.captured_ns);
            writer.write(&row(config, e, t0_ns))?;
            rows += 1;
        }
        if woke == Woke::Stop || ended() {
            break;
        }
    }
    match gaps.missing {
        0 => tracing::info!("logger wrote {rows} rows"),
        m => tracing::warn!(
            "logger wrote {rows} rows; {m} estimates were lost in {} gaps (see {})",
            gaps.count,
            gaps_file.map_or(String::new(), |f| f.display().to_string())
        ),
    }
    Ok(())
}

/// Gaps in the estimate index an observer sees.
#[derive(Default)]
struct Gaps {
    last: Option<u64>,
    missing: u64,
    count: u64,
    file: Option<csv::Writer<std::fs::File>>,
}

impl Gaps {
    /// How many estimates are missing before `index`, if any.
    fn note(&mut self, index: u64) -> Option<u64> {
        let missing = self.last.map_or(0, |l| index.saturating_sub(l + 1));
        self.last = Some(index);
        (missing > 0).then(|| {
            self.missing += missing;
            self.count += 1;
            missing
        })
    }

    fn write(&mut self, path: &Path, before_index: u64, missing: u64) -> Result<()> {
        if self.file.is_none() {
            let f = std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(path)
                .with_context(|| format!("creating {}", path.display()))?;
            let mut w = csv::Writer::from_writer(f);
            w.write_record(["before_index", "missing"])?;
            self.file = Some(w);
        }
        if let Some(w) = self.file.as_mut() {
            w.write_record([before_index.to_string(), missing.to_string()])?;
            w.flush()?;
        }
        Ok(())
    }
}
