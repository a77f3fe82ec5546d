//! `testbed run --simulate`: through the processes (rendered, replayed or direct), or the
//! direct simulated sweep in this process, once or as a Monte Carlo.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use testbed_analysis::monte_carlo::{consistency, Consistency};
use testbed_analysis::summary::{summarize, Summary};
use testbed_core::record::{RunRow, RunWriter};
use testbed_core::Config;
use testbed_sim::direct_run::{run_direct, DirectRunOptions, InitialGuess};
use testbed_sim::sweep::stations;

use crate::analyze_cmd::{summarize_csv, summary_params, write_summary};
use crate::run_dir::RunDir;

#[derive(Args)]
pub struct RunArgs {
    /// Use the simulated stage and camera instead of the rig. Without it, the sweep runs on
    /// the rig: the stage through rppal, the Camera Module through rpicam-vid.
    #[arg(long)]
    simulate: bool,
    /// Feed the estimator from the direct landmark simulator (no images, no detector) in
    /// place of capture and detect. Without it, the pipeline runs the simulated stage,
    /// rendered capture, ArUco detect, MEKF estimate and the CSV logger as processes.
    #[arg(long)]
    direct: bool,
    /// With --direct: run the sweep in this process, no IPC (deterministic: it follows the
    /// schedule's clock, not the wall clock). --monte-carlo always runs this way.
    #[arg(long, requires = "direct")]
    in_process: bool,
    /// Replay a frames directory (`testbed record`) through detect and estimate instead of
    /// rendering; the stations of `run:` must match the recording's.
    #[arg(long, value_name = "DIR", conflicts_with = "direct")]
    replay: Option<PathBuf>,
    /// Frames from the camera through rpicam-vid (config capture.rpicam), with the simulated
    /// stage: the camera's path on the rig, before the stage is real.
    #[arg(long, conflicts_with_all = ["direct", "replay"])]
    rpicam: bool,
    /// Frames from a webcam (config capture.v4l2) with the simulated stage: the fiducial path
    /// on a desk, a printed marker sheet in view.
    #[arg(long, conflicts_with_all = ["direct", "replay", "rpicam"])]
    webcam: bool,
    /// Also record every frame into this frames directory (for a later --replay).
    #[arg(long, value_name = "DIR", conflicts_with = "direct")]
    record: Option<PathBuf>,
    /// The run directory to create; it must not exist.
    #[arg(long)]
    out: PathBuf,
    /// Repeat the sweep N times (independent noise, initial errors drawn from the initial
    /// covariance) and report ANEES and NIS against their chi-square bounds.
    #[arg(long, value_name = "N")]
    monte_carlo: Option<u32>,
    /// Seed of the simulator's noise (default: simulator.seed from config).
    #[arg(long)]
    seed: Option<u64>,
    /// The pipeline's domain (its services live under testbed/<domain>/); default
    /// ipc.domain plus the process id, so concurrent runs never meet.
    #[arg(long)]
    domain: Option<String>,
    #[command(flatten)]
    detection: crate::DetectionArgs,
    /// Run the simulated stage's moves and settling this much faster than real time.
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
}

pub fn run(config_path: &Path, config: &Config, args: &RunArgs) -> Result<()> {
    if !args.simulate && (args.direct || args.replay.is_some()) {
        bail!("--direct and --replay are simulations: add --simulate");
    }
    let seed = args.seed.unwrap_or(config.simulator.seed);
    let detection = args.detection.resolve(config);
    if let testbed_pipeline::natural::Detection::Natural(map) = &detection {
        if args.direct {
            bail!("--mode natural needs images: the direct simulator reports marker corners; drop --direct");
        }
        // Fail before anything starts, naming the file and why.
        testbed_pipeline::natural::load_map(config, map)?;
    }
    if args.monte_carlo.is_some() && !args.direct {
        bail!("--monte-carlo: only with --direct");
    }
    if !args.in_process && args.monte_carlo.is_none() {
        use crate::supervisor::FrameSource;
        // Without --simulate: the rig, the Camera Module and the real stage.
        let source = match (&args.replay, args.direct, args.webcam, args.rpicam || !args.simulate) {
            (Some(dir), _, _, _) => FrameSource::Replay(dir.clone()),
            (None, true, _, _) => FrameSource::Direct,
            (None, false, true, _) => FrameSource::V4l2,
            (None, false, false, true) => FrameSource::Rpicam,
            (None, false, false, false) => FrameSource::Render,
        };
        let stage = if args.simulate {
            testbed_pipeline::stage::Backend::Sim
        } else {
            testbed_pipeline::stage::Backend::Rpi
        };
        let time_scale = if args.simulate { args.time_scale } else { 1.0 };
        let domain = args
            .domain
            .clone()
            .unwrap_or_else(|| format!("{}-{}", config.ipc.domain, std::process::id()));
        let opts = crate::supervisor::PipelineOptions {
            domain,
            source,
            record: args.record.clone(),
            stage,
            time_scale,
            seed,
            detection,
        };
        return crate::supervisor::run(config_path, config, &args.out, &opts);
    }
    if config.estimator.initial.source == testbed_core::config::InitialSource::Pnp {
        bail!("estimator.initial.source: pnp runs in the estimate daemon (OpenCV's PnP); the in-process direct run and the Monte Carlo start from config. Drop --in-process, or use source: config");
    }
    match args.monte_carlo {
        Some(0) => bail!("--monte-carlo: needs at least 1 run"),
        Some(n) => monte_carlo(config_path, config, &args.out, seed, n),
        None => single(config_path, config, &args.out, seed),
    }
}

fn progress(len: u64) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// Run one sweep writing every row to `csv` as it is made; a failed write stops the run.
fn sweep_to_csv(
    config: &Config,
    csv: &Path,
    opts: &DirectRunOptions,
    bar: Option<&ProgressBar>,
) -> Result<Vec<RunRow>> {
    let mut writer = RunWriter::create(csv)?;
    let mut write_error = None;
    let run = run_direct(config, opts, |row| {
        if write_error.is_none() {
            write_error = writer.write(row).err();
        }
        if let Some(bar) = bar {
            let e = (row.estimate().p - row.truth().p).norm() * 1e3;
            bar.set_message(format!(
                "station {} at {:.2} m, position error {e:.3} mm",
                row.station, row.range_m
            ));
            bar.inc(1);
        }
    })?;
    if let Some(e) = write_error {
        return Err(e).context("run.csv is incomplete");
    }
    Ok(run.rows)
}

fn single(config_path: &Path, config: &Config, out: &Path, seed: u64) -> Result<()> {
    let mut dir = RunDir::create(out, config_path)?;
    let frames = stations(config).len() as u64 * config.run.frames_per_station as u64;
    let bar = progress(frames);
    let csv = dir.path.join("run.csv");
    let result = sweep_to_csv(
        config,
        &csv,
        &DirectRunOptions { seed, initial: InitialGuess::Config },
        Some(&bar),
    );
    bar.finish_and_clear();
    if let Err(e) = result {
        dir.fail(format!("{e:#}"));
        dir.finish()?;
        return Err(e);
    }
    let (rows, summary) = summarize_csv(&csv, config)?;
    let md = write_summary(
        &dir.path,
        "Direct simulated sweep",
        &summary,
        &format!("\n{}", reference_table(&summary)),
    )?;
    testbed_analysis::figures::write_figures(
        &rows,
        &summary,
        config.estimator.sigma_pixel,
        &dir.path,
    )?;
    dir.finish()?;
    println!("{md}\nwrote {}", dir.path.display());
    Ok(())
}

/// The original Python testbed's published direct-simulation figures beside this run's.
fn reference_table(s: &Summary) -> String {
    let fu = s.first_update.as_ref();
    format!(
        "## Against the original Python testbed (140 landmarks, 0.7 px, 5% dropout, 0.2-0.6 m)\n\n\
         | figure | original | this run |\n|---|---|---|\n\
         | steady-state position error | 0.31 +/- 0.19 mm | {:.3} +/- {:.3} mm |\n\
         | attitude error | 0.085 deg | {:.4} deg |\n\
         | convergence from 114 mm / 10 deg | first update | {:.2} mm, {:.3} deg after the first update |\n\
         | residual RMS against assumed | 0.67 px against 0.7 px | {:.3} px against {:.3} px |\n",
        s.position_error_mm.mean,
        s.position_error_mm.std,
        s.attitude_error_deg.mean,
        fu.map_or(f64::NAN, |f| f.position_error_mm),
        fu.map_or(f64::NAN, |f| f.attitude_error_deg),
        s.residual_rms_px,
        s.sigma_pixel_assumed
    )
}

#[derive(Serialize)]
struct MonteCarloReport {
    runs: usize,
    seed_first: u64,
    steady_state_after: u32,
    /// Time averages over the steady state, with the fraction of updates inside the 95% bounds.
    anees_position: Band,
    anees_attitude: Band,
    anis: Band,
    /// The same at the first update (linearization from a large initial error).
    first_update: FirstBand,
    /// Steady-state position and attitude error over all runs.
    position_error_mm: testbed_analysis::summary::MeanStd,
    attitude_error_deg: testbed_analysis::summary::MeanStd,
}

#[derive(Serialize)]
struct Band {
    mean: f64,
    lower: f64,
    upper: f64,
    inside_fraction: f64,
}

#[derive(Serialize)]
struct FirstBand {
    anees_position: f64,
    anees_attitude: f64,
    anis: f64,
}

fn band(s: &testbed_analysis::monte_carlo::Series, from: usize) -> Band {
    Band {
        mean: s.mean(from),
        lower: s.lower[from],
        upper: s.upper[from],
        inside_fraction: s.inside_fraction(from),
    }
}

fn monte_carlo(config_path: &Path, config: &Config, out: &Path, seed: u64, n: u32) -> Result<()> {
    let mut dir = RunDir::create(out, config_path)?;
    let runs_dir = dir.path.join("runs");
    std::fs::create_dir(&runs_dir).with_context(|| format!("creating {}", runs_dir.display()))?;
    let bar = progress(n as u64);
    let mut runs = Vec::with_capacity(n as usize);
    let mut summaries = Vec::with_capacity(n as usize);
    for i in 0..n {
        let opts = DirectRunOptions { seed: seed + i as u64, initial: InitialGuess::Sampled };
        let csv = runs_dir.join(format!("run_{i:03}.csv"));
        let rows = match sweep_to_csv(config, &csv, &opts, None) {
            Ok(rows) => rows,
            Err(e) => {
                dir.fail(format!("run {i}: {e:#}"));
                dir.finish()?;
                return Err(e);
            }
        };
        summaries.push(summarize(&rows, &summary_params(config))?);
        runs.push(rows);
        bar.set_message(format!("run {i}"));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let c: Consistency = consistency(&runs)?;
    let from = (config.run.steady_state_after as usize).min(c.anis.value.len().saturating_sub(1));
    let steady_pos = runs
        .iter()
        .flat_map(|r| steady_errors(r, from, |r| (r.estimate().p - r.truth().p).norm() * 1e3));
    let steady_att = runs.iter().flat_map(|r| {
        steady_errors(r, from, |r| r.estimate().q.angle_to(&r.truth().q).to_degrees())
    });
    let report = MonteCarloReport {
        runs: n as usize,
        seed_first: seed,
        steady_state_after: config.run.steady_state_after,
        anees_position: band(&c.anees_position, from),
        anees_attitude: band(&c.anees_attitude, from),
        anis: band(&c.anis, from),
        first_update: FirstBand {
            anees_position: c.anees_position.value[0],
            anees_attitude: c.anees_attitude.value[0],
            anis: c.anis.value[0],
        },
        position_error_mm: testbed_analysis::summary::MeanStd::of(steady_pos.collect::<Vec<_>>()),
        attitude_error_deg: testbed_analysis::summary::MeanStd::of(steady_att.collect::<Vec<_>>()),
    };
    dir.write_json("monte_carlo.json", &report)?;
    write_consistency_csv(&dir.path.join("consistency.csv"), &c)?;
    let md = monte_carlo_markdown(&report);
    dir.write_text("summary.md", &md)?;
    dir.finish()?;
    println!("{md}\nwrote {}", dir.path.display());
    Ok(())
}

fn steady_errors(rows: &[RunRow], from: usize, f: impl Fn(&RunRow) -> f64) -> Vec<f64> {
    rows.iter().skip(from).filter(|r| r.updated()).map(f).collect()
}

fn write_consistency_csv(path: &Path, c: &Consistency) -> Result<()> {
    let mut w =
        csv::Writer::from_path(path).with_context(|| format!("writing {}", path.display()))?;
    w.write_record([
        "update",
        "anees_position",
        "anees_attitude",
        "nees_lower",
        "nees_upper",
        "anis_per_dof",
        "anis_lower",
        "anis_upper",
    ])?;
    for k in 0..c.anis.value.len() {
        w.write_record([
            k.to_string(),
            c.anees_position.value[k].to_string(),
            c.anees_attitude.value[k].to_string(),
            c.anees_position.lower[k].to_string(),
            c.anees_position.upper[k].to_string(),
            c.anis.value[k].to_string(),
            c.anis.lower[k].to_string(),
            c.anis.upper[k].to_string(),
        ])?;
    }
    w.flush()?;
    Ok(())
}

fn monte_carlo_markdown(r: &MonteCarloReport) -> String {
    let row = |name: &str, b: &Band| {
        format!(
            "| {name} | {:.3} | [{:.3}, {:.3}] | {:.0}% |\n",
            b.mean,
            b.lower,
            b.upper,
            100.0 * b.inside_fraction
        )
    };
    format!(
        "# Monte Carlo consistency ({} runs)\n\n\
         Steady state (after update {}): position error {:.3} +/- {:.3} mm, attitude error {:.4} +/- {:.4} deg.\n\n\
         | statistic | time average | 95% bounds per update | updates inside |\n|---|---|---|---|\n{}{}{}\n\
         At the first update: ANEES position {:.2}, attitude {:.2}, ANIS per dof {:.3}.\n",
        r.runs,
        r.steady_state_after,
        r.position_error_mm.mean,
        r.position_error_mm.std,
        r.attitude_error_deg.mean,
        r.attitude_error_deg.std,
        row("ANEES position (3 dof)", &r.anees_position),
        row("ANEES attitude (3 dof)", &r.anees_attitude),
        row("ANIS per dof", &r.anis),
        r.first_update.anees_position,
        r.first_update.anees_attitude,
        r.first_update.anis,
    )
}
