//! `testbed run --simulate`: through the processes (rendered, replayed or direct), or the
//! direct simulated sweep in this process, once or as a Monte Carlo.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use testbed_analysis::errors::TruthUncertainty;
use testbed_analysis::monte_carlo::{self, consistency};
use testbed_analysis::report;
use testbed_config::Config;
use testbed_estimator::record::{RunRow, RunWriter};
use testbed_scene::map_coverage::{self, Survey};
use testbed_sim::direct_run::{original_conditions, run_direct, DirectRunOptions, InitialGuess};
use testbed_sim::sweep::stations;

use testbed_pipeline::args::{Backend, DetectionArgs, FrameSource};
use testbed_pipeline::natural::Detection;

use crate::run_dir::RunDir;
use crate::supervisor::{Input, PipelineOptions};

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
    /// Serve the run to Foxglove on ADDR while it runs (`testbed view` as a child; port 0:
    /// any free port, said in logs/view.log). See docs/viewer.md.
    #[arg(long, value_name = "ADDR", conflicts_with_all = ["monte_carlo", "in_process"])]
    view: Option<String>,
    /// Record the run's Foxglove channels (images, landmark annotations, poses, the scene,
    /// the time series) into RUN_DIR/run.mcap.
    #[arg(long, conflicts_with_all = ["monte_carlo", "in_process"])]
    record_mcap: bool,
    /// The run directory to create; it must not exist.
    #[arg(long, required_unless_present = "resume")]
    out: Option<PathBuf>,
    /// Continue the run in RUN_DIR (its supervisor died, or it failed) from its first
    /// incomplete station, with its own options, seeds and config copy, appending to its
    /// run.csv; every other option is the original command's.
    #[arg(long, value_name = "RUN_DIR", exclusive = true)]
    pub resume: Option<PathBuf>,
    /// Repeat the sweep N times (independent noise, initial errors drawn from the initial
    /// covariance) and report ANEES and NIS against their chi-square bounds.
    #[arg(long, value_name = "N")]
    monte_carlo: Option<u32>,
    /// With a rendered --monte-carlo: turn the body of each run by an angle drawn uniformly
    /// in +/- DEG (from the run's seed), added to every `run.turntable_deg`. At one pose the
    /// image's systematic corner errors are the same in every run, so without it the runs
    /// share one draw of what the filter models as a random per-station bias.
    #[arg(long, value_name = "DEG", requires = "monte_carlo", conflicts_with = "direct")]
    vary_turntable_deg: Option<f64>,
    /// Seed of the simulator's noise (default: simulator.seed from config).
    #[arg(long)]
    seed: Option<u64>,
    /// The pipeline's domain (its services live under testbed/<domain>/); default
    /// ipc.domain plus the process id, so concurrent runs never meet.
    #[arg(long, value_parser = testbed_pipeline::args::domain)]
    domain: Option<String>,
    #[command(flatten)]
    detection: DetectionArgs,
    /// Run the simulated stage's moves and settling this much faster than real time.
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
}

impl RunArgs {
    /// The frames directory the run recorded into (`--record`), as given.
    pub fn recorded(&self) -> Option<&Path> {
        self.record.as_deref()
    }

    /// Whether the run's truth came from a stage (simulated or the rig), whose budget it
    /// then carries; the in-process direct runs take the schedule's poses as exact.
    pub fn through_stage(&self) -> bool {
        !(self.in_process || (self.direct && self.monte_carlo.is_some()))
    }

    /// The detection these options select over `config`'s `run.mode`.
    pub fn detection(&self, config: &Config) -> Detection {
        self.detection.resolve(config)
    }

    /// What feeds the estimator: the one place the frame-source flags are read.
    fn input(&self) -> Input {
        let camera = |source| Input::Frames { source, replay: None };
        match (&self.replay, self.direct) {
            (Some(dir), _) => {
                Input::Frames { source: FrameSource::Replay, replay: Some(dir.clone()) }
            }
            (None, true) => Input::Direct,
            // Without --simulate: the rig, the Camera Module and the real stage.
            _ if self.webcam => camera(FrameSource::V4l2),
            _ if self.rpicam || !self.simulate => camera(FrameSource::Rpicam),
            _ => camera(FrameSource::Render),
        }
    }

    /// The pipeline these options describe, checked before anything starts.
    fn pipeline(&self, config: &Config) -> Result<PipelineOptions> {
        if !self.simulate && (self.direct || self.replay.is_some()) {
            bail!("--direct and --replay are simulations: add --simulate");
        }
        let detection = self.detection.resolve(config);
        if let Detection::Natural(map) = &detection {
            if self.direct {
                bail!(
                    "--mode natural needs images: the direct simulator reports marker corners; \
                     drop --direct"
                );
            }
            // Fail before anything starts, naming the file and why; say what the map's survey
            // did not cover.
            let loaded = testbed_pipeline::natural::load_map(config, map)?;
            let survey = Survey::from_config_yaml(&loaded.provenance.config_yaml);
            match survey {
                Some(s) => {
                    for w in map_coverage::warnings(&s, &config.run) {
                        eprintln!("warning: {}: {w}", map.display());
                    }
                }
                None => eprintln!(
                    "warning: {}: its provenance does not say what its survey covered",
                    map.display()
                ),
            }
        }
        let input = self.input();
        if let Input::Frames { source: FrameSource::Replay, replay: Some(dir) } = &input {
            let (w, h) = (config.camera.width_px, config.camera.height_px);
            let rows = testbed_pipeline::frames_dir::check(dir, w, h)
                .with_context(|| format!("--replay {}: refused before the run", dir.display()))?;
            println!("--replay {}: {} frames checked", dir.display(), rows.len());
        }
        if let Input::Frames { source: FrameSource::Rpicam, .. } = input {
            // The Camera Module at another lens position or mode than its intrinsics: refused.
            match config.check_lens_lock() {
                Ok(None) => {}
                Ok(Some(warning)) => eprintln!("warning: {warning}"),
                Err(e) => bail!("{e}"),
            }
        }
        let domain = self
            .domain
            .clone()
            .unwrap_or_else(|| format!("{}-{}", config.ipc.domain, std::process::id()));
        Ok(PipelineOptions {
            domain,
            input,
            record: self.record.clone(),
            view: (self.view.is_some() || self.record_mcap).then(|| crate::supervisor::View {
                listen: self.view.clone(),
                record_mcap: self.record_mcap,
            }),
            stage: if self.simulate { Backend::Sim } else { Backend::Rpi },
            time_scale: if self.simulate { self.time_scale } else { 1.0 },
            seed: self.seed.unwrap_or(config.simulator.seed),
            detection,
            initial_seed: None,
        })
    }
}

pub fn run(config_path: &Path, config: &Config, args: &RunArgs) -> Result<()> {
    let pipeline = args.pipeline(config)?;
    if args.simulate {
        if let Some(warning) = uncalibrated_warning(config) {
            eprintln!("warning: {warning}");
        }
    }
    let seed = pipeline.seed;
    let Some(out) = args.out.as_deref() else { bail!("--out: the run directory to create") };
    if let (Some(n), false) = (args.monte_carlo, args.direct) {
        if !args.simulate || args.record.is_some() || args.replay.is_some() {
            bail!("--monte-carlo renders each sweep: add --simulate, drop --record and --replay");
        }
        return rendered_monte_carlo(
            config_path,
            config,
            out,
            &pipeline,
            n,
            args.vary_turntable_deg,
        );
    }
    if !args.in_process && args.monte_carlo.is_none() {
        return crate::supervisor::run(config_path, config, out, &pipeline);
    }
    if config.estimator.initial.source == testbed_config::InitialSource::Pnp {
        bail!(
            "estimator.initial.source: pnp runs in the estimate daemon (OpenCV's PnP); the \
             in-process direct run and the Monte Carlo start from config. Drop --in-process, or \
             use source: config"
        );
    }
    match args.monte_carlo {
        Some(0) => bail!("--monte-carlo: needs at least 1 run"),
        Some(n) => monte_carlo(config_path, config, out, seed, n),
        None => single(config_path, config, out, seed),
    }
}

/// A simulated rig built off its belief (`simulator.as_built`) whose geometry was never
/// calibrated: every truth is off by the difference, which the run would report as the
/// estimator's error.
fn uncalibrated_warning(config: &Config) -> Option<String> {
    if config.simulator.as_built.is_none() || config.stage.geometry.calibrated.is_some() {
        return None;
    }
    let worst = testbed_sim::sweep::stations(config)
        .iter()
        .map(|s| (s.pose.p - s.actual.p).norm())
        .fold(0.0, f64::max);
    (worst > 1e-6).then(|| {
        format!(
            "the simulated rig is built off what stage.geometry believes (simulator.as_built) \
             and stage.geometry.calibrated is null: the truth is up to {:.2} mm from where the \
             camera really is, and that is in every error this run reports; calibrate first \
             (`testbed calibrate rig --simulate --write --out DIR`)",
            worst * 1e3
        )
    })
}

/// `testbed run --resume RUN_DIR`: the original command's options (from the manifest, its
/// relative paths from where it ran), the run's own config copy, then the supervisor goes on
/// from the first incomplete station.
pub fn resume(dir: &Path) -> Result<()> {
    let dir = dir
        .canonicalize()
        .with_context(|| format!("--resume {}: no such run directory", dir.display()))?;
    let origin = RunDir::origin(&dir)?;
    let args = crate::run_args_of(&origin.command)
        .with_context(|| format!("{}: its manifest's command cannot be resumed", dir.display()))?;
    if args.monte_carlo.is_some() || args.in_process {
        bail!(
            "{}: an in-process or Monte Carlo run is not resumed (it is deterministic and \
             short): run it again",
            dir.display()
        );
    }
    if let Some(cwd) = &origin.cwd {
        std::env::set_current_dir(cwd).with_context(|| {
            format!("{}: the run's working directory {} is gone", dir.display(), cwd.display())
        })?;
    }
    let config_path = dir.join("config.yaml");
    let config = Config::load(&config_path)?;
    config.check_observation_capacity(&config_path, testbed_ipc_types::MAX_OBSERVATIONS)?;
    let pipeline = args.pipeline(&config)?;
    crate::supervisor::resume(&config, &dir, &pipeline)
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
    let (rows, summary) = report::summarize_csv(&csv, config, None)?;
    // The comparison with the original runs under its conditions, whatever the config says.
    let original = original_conditions(config);
    let original_dir = dir.path.join("original");
    std::fs::create_dir(&original_dir)
        .with_context(|| format!("creating {}", original_dir.display()))?;
    let original_csv = original_dir.join("run.csv");
    sweep_to_csv(
        &original,
        &original_csv,
        &DirectRunOptions { seed, initial: InitialGuess::Config },
        None,
    )?;
    let (_, under_original) = report::summarize_csv(&original_csv, &original, None)?;
    let extra = format!(
        "\n{}",
        report::against_the_original(&under_original, &original_csv.display().to_string())
    );
    let md = report::write_run_report(
        &dir.path,
        "Direct simulated sweep",
        &rows,
        &summary,
        config.face_on_sigma_px(),
        &extra,
    )?;
    dir.finish()?;
    println!("{md}\nwrote {}", dir.path.display());
    Ok(())
}

/// The direct Monte Carlo: N in-process sweeps, seeds `seed..seed+N`, initial errors drawn.
fn monte_carlo(config_path: &Path, config: &Config, out: &Path, seed: u64, n: u32) -> Result<()> {
    let kind = Kind { name: "direct", through_stage: false, note: None };
    monte_carlo_report(config_path, config, out, seed, n, kind, |i, runs_dir| {
        let opts = DirectRunOptions { seed: seed + i as u64, initial: InitialGuess::Sampled };
        sweep_to_csv(config, &runs_dir.join(format!("run_{i:03}.csv")), &opts, None)
    })
}

/// The rendered Monte Carlo: N sweeps through the real processes (renderer, detector,
/// filter), each with its own domain, render-noise seed and initial error drawn from the
/// initial covariance (and, with `vary_deg`, its own turntable offset), each run's directory
/// under `DIR/runs/NNN/`. The renderer already uses both cores, so the runs go one after
/// another.
fn rendered_monte_carlo(
    config_path: &Path,
    config: &Config,
    out: &Path,
    pipeline: &PipelineOptions,
    n: u32,
    vary_deg: Option<f64>,
) -> Result<()> {
    if let Some(d) = vary_deg.filter(|d| !(d.is_finite() && *d > 0.0 && *d <= 180.0)) {
        bail!("--vary-turntable-deg {d}: must be above 0 and at most 180");
    }
    let seed = pipeline.seed;
    let note = vary_deg.map(|d| {
        format!(
            "Each run's turntable angles offset by a draw uniform in +/- {d} deg (the runs' \
             `config.yaml`): the per-station rows pool different views of the body."
        )
    });
    let kind = Kind { name: "rendered", through_stage: true, note };
    monte_carlo_report(config_path, config, out, seed, n, kind, |i, runs_dir| {
        let run = PipelineOptions {
            domain: format!("{}-mc{i}", pipeline.domain),
            seed: seed + i as u64,
            initial_seed: Some(seed + i as u64),
            ..pipeline.clone()
        };
        let dir = runs_dir.join(format!("{i:03}"));
        match vary_deg {
            None => crate::supervisor::run(config_path, config, &dir, &run)?,
            Some(d) => {
                // The run's own config file, so its directory's copy says what it ran.
                let turned = runs_dir.join(format!("{i:03}.yaml"));
                let c = turned_config(config_path, config, &turned, turntable_offset(d, run.seed))?;
                let ran = crate::supervisor::run(&turned, &c, &dir, &run);
                std::fs::remove_file(&turned)?;
                ran?
            }
        }
        Ok(testbed_analysis::read::read_run_csv(&dir.join("run.csv"))?.rows)
    })
}

/// `testbed analyze MC_DIR`: a Monte Carlo's report computed again from its runs' CSVs, with
/// the config it ran (its directory's copy), into `out`.
pub fn reanalyze_monte_carlo(dir: &Path, out: &Path) -> Result<()> {
    let config = Config::load(&dir.join("config.yaml"))?;
    let json = dir.join("monte_carlo.json");
    let before: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&json).with_context(|| format!("reading {}", json.display()))?,
    )
    .with_context(|| format!("{}: not a Monte Carlo report", json.display()))?;
    let kind = before["kind"].as_str().unwrap_or("rendered").to_string();
    let seed = before["seed_first"].as_u64().unwrap_or(config.simulator.seed);
    let runs_dir = dir.join("runs");
    let mut csvs: Vec<PathBuf> = std::fs::read_dir(&runs_dir)
        .with_context(|| format!("reading {}", runs_dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .map(|p| if p.is_dir() { p.join("run.csv") } else { p })
        .filter(|p| p.extension().is_some_and(|e| e == "csv") && p.is_file())
        .collect();
    csvs.sort();
    if csvs.is_empty() {
        bail!("{}: no runs' CSVs", runs_dir.display());
    }
    let runs = csvs
        .iter()
        .map(|c| Ok(testbed_analysis::read::read_run_csv(c)?.rows))
        .collect::<Result<Vec<_>>>()?;
    let truth = match kind.as_str() {
        "direct" => None,
        _ => Some(TruthUncertainty::new(
            crate::stage_cmd::truth_model(&config)?,
            &config.stage.geometry,
        )),
    };
    let c = consistency(&runs, truth.as_ref())?;
    let report = monte_carlo::Report::new(&runs, &c, seed, config.run.steady_state_after, &kind);
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    std::fs::write(out.join("monte_carlo.json"), serde_json::to_string_pretty(&report)? + "\n")?;
    monte_carlo::write_consistency_csv(&out.join("consistency.csv"), &c)?;
    let md = format!(
        "{}\nComputed again from the {} runs in {}.\n",
        report.to_markdown(),
        runs.len(),
        runs_dir.display()
    );
    std::fs::write(out.join("summary.md"), &md)?;
    println!("{md}\nwrote {}", out.display());
    Ok(())
}

/// A Monte Carlo run's turntable offset (deg), uniform in +/- `max_deg`, from its seed.
fn turntable_offset(max_deg: f64, seed: u64) -> f64 {
    use rand::{Rng, SeedableRng};
    rand_chacha::ChaCha8Rng::seed_from_u64(seed).random_range(-max_deg..=max_deg)
}

/// `config_path`'s file with every `run.turntable_deg` turned by `offset_deg` (modulo a
/// turn), written to `to` and loaded from it.
fn turned_config(
    config_path: &Path,
    config: &Config,
    to: &Path,
    offset_deg: f64,
) -> Result<Config> {
    // Within the table's travel [0, 360): -6 deg is 354.
    let angles: Vec<String> = config
        .run
        .turntable_deg
        .iter()
        .map(|a| format!("{:.4}", (a + offset_deg).rem_euclid(360.0)))
        .collect();
    let text = std::fs::read_to_string(config_path)
        .with_context(|| format!("reading {}", config_path.display()))?;
    let text = testbed_config::edit::with_values(
        &text,
        &[("run.turntable_deg", format!("[{}]", angles.join(", ")))],
    )
    .map_err(|key| anyhow::anyhow!("{}: no key {key}", config_path.display()))?;
    std::fs::write(to, &text).with_context(|| format!("writing {}", to.display()))?;
    Ok(Config::load(to)?)
}

/// Which Monte Carlo it is (`direct`, `rendered`), whether its truth came through a stage,
/// and what its report adds about its runs.
struct Kind {
    name: &'static str,
    through_stage: bool,
    note: Option<String>,
}

/// Run `one(i, runs_dir)` for i in 0..n and write the report: monte_carlo.json, consistency.csv
/// (per update) and summary.md (over the sweep and per station).
fn monte_carlo_report(
    config_path: &Path,
    config: &Config,
    out: &Path,
    seed: u64,
    n: u32,
    kind: Kind,
    mut one: impl FnMut(u32, &Path) -> Result<Vec<RunRow>>,
) -> Result<()> {
    if n == 0 {
        bail!("--monte-carlo: needs at least 1 run");
    }
    let mut dir = RunDir::create(out, config_path)?;
    let runs_dir = dir.path.join("runs");
    std::fs::create_dir(&runs_dir).with_context(|| format!("creating {}", runs_dir.display()))?;
    let bar = progress(n as u64);
    let mut runs = Vec::with_capacity(n as usize);
    for i in 0..n {
        bar.set_message(format!("{} run {i}", kind.name));
        match one(i, &runs_dir) {
            Ok(rows) => runs.push(rows),
            Err(e) => {
                bar.finish_and_clear();
                dir.fail(format!("run {i}: {e:#}"));
                dir.finish()?;
                return Err(e.context(format!("Monte Carlo run {i}")));
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let truth = match kind.through_stage {
        true => Some(TruthUncertainty::new(
            crate::stage_cmd::truth_model(config)?,
            &config.stage.geometry,
        )),
        false => None,
    };
    let c = consistency(&runs, truth.as_ref())?;
    let report =
        monte_carlo::Report::new(&runs, &c, seed, config.run.steady_state_after, kind.name);
    dir.write_json("monte_carlo.json", &report)?;
    let csv = dir.path.join("consistency.csv");
    monte_carlo::write_consistency_csv(&csv, &c)
        .with_context(|| format!("writing {}", csv.display()))?;
    let md = match kind.note {
        Some(note) => format!("{}\n{note}\n", report.to_markdown()),
        None => report.to_markdown(),
    };
    dir.write_text("summary.md", &md)?;
    dir.finish()?;
    println!("{md}\nwrote {}", dir.path.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_runs_turntable_offset_is_its_seeds_and_within_its_bound() {
        let offsets: Vec<f64> = (0..200).map(|seed| turntable_offset(15.0, seed)).collect();
        assert!(offsets.iter().all(|a| a.abs() <= 15.0));
        assert_eq!(turntable_offset(15.0, 7), turntable_offset(15.0, 7));
        // Spread over the interval, both signs.
        let (lo, hi) = offsets.iter().fold((0.0f64, 0.0f64), |(l, h), a| (l.min(*a), h.max(*a)));
        assert!(lo < -12.0 && hi > 12.0, "{lo} .. {hi}");
    }
}
