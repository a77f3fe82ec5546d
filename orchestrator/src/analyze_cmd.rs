//! `testbed analyze` and `testbed export --tum`: everything from run.csv.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use testbed_analysis::read::read_run_csv;
use testbed_analysis::report;
use testbed_config::Config;
use testbed_scene::truth::TruthModel;

#[derive(Args)]
pub struct AnalyzeArgs {
    /// The run's CSV (RUN_DIR/run.csv), its directory, or a Monte Carlo's directory (its
    /// report is computed again from its runs).
    csv: PathBuf,
    /// Where the figures and summary go (created if needed; derived files are rewritten).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
pub struct ExportArgs {
    /// Write estimate.tum and truth.tum (timestamp tx ty tz qx qy qz qw) into the run directory.
    #[arg(long)]
    tum: bool,
    /// Write run.mcap into the run directory: the Foxglove channels of `testbed view` (see
    /// docs/viewer.md), with the frames if the run recorded them.
    #[arg(long)]
    mcap: bool,
    /// With --mcap: the frames directory (default: the one the run's --record wrote).
    #[arg(long, value_name = "DIR", requires = "mcap")]
    frames: Option<PathBuf>,
    /// With --mcap: average the images over blocks of this many pixels a side.
    #[arg(long, default_value_t = 2, requires = "mcap")]
    downsample: usize,
    /// The run directory holding run.csv.
    run_dir: PathBuf,
}

/// The run's own config (its copy beside the CSV) if there is one, else the file given
/// (`--config`); with the detection its command chose (`--mode natural` over a copy that says
/// `aruco`).
fn run_config(csv: &Path, fallback: &Path) -> Result<Config> {
    let dir = csv.parent().unwrap_or(Path::new("."));
    let copy = dir.join("config.yaml");
    let config = match copy.is_file() {
        true => Config::load(&copy)?,
        false => Config::load(fallback).with_context(|| {
            format!("{} has no config.yaml beside it, so --config is read", csv.display())
        })?,
    };
    Ok(as_ran(dir, config))
}

/// `config` with `run.mode` as the run in `dir` detected (its manifest's command), if it says.
fn as_ran(dir: &Path, mut config: Config) -> Config {
    let mode = crate::run_dir::RunDir::origin(dir)
        .ok()
        .and_then(|o| crate::run_args_of(&o.command).ok())
        .map(|args| args.detection(&config).mode());
    if let Some(mode) = mode {
        config.run.mode = mode;
    }
    config
}

/// The truth's uncertainty for the run in `dir`: its stage's budget, unless its manifest says
/// the run was in process (its truth the schedule's poses, exact).
fn truth_of(dir: &Path, config: &Config) -> Result<Option<TruthModel>> {
    let through_stage = crate::run_dir::RunDir::origin(dir)
        .ok()
        .and_then(|o| crate::run_args_of(&o.command).ok())
        .is_none_or(|args| args.through_stage());
    through_stage.then(|| crate::stage_cmd::truth_model(config)).transpose()
}

/// Say so, and mark the manifest, when the run in `dir` was aborted.
fn warn_if_aborted(dir: &Path) -> Result<()> {
    if let Some(w) = crate::run_dir::mark_if_aborted(dir)? {
        eprintln!("warning: {w}");
    }
    Ok(())
}

pub fn analyze(config: &Path, args: &AnalyzeArgs) -> Result<()> {
    if args.csv.join("monte_carlo.json").is_file() {
        return crate::simulate::reanalyze_monte_carlo(&args.csv, &args.out);
    }
    let csv = match args.csv.is_dir() {
        true => args.csv.join("run.csv"),
        false => args.csv.clone(),
    };
    let dir = csv.parent().unwrap_or(Path::new("."));
    warn_if_aborted(dir)?;
    let config = run_config(&csv, config)?;
    let (rows, summary) = report::summarize_csv(&csv, &config, truth_of(dir, &config)?)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let title = format!("Run summary: {}", csv.display());
    let md = report::write_run_report(
        &args.out,
        &title,
        &rows,
        &summary,
        config.face_on_sigma_px(),
        "",
    )?;
    println!("{md}\nwrote {}", args.out.display());
    Ok(())
}

/// `testbed export --tum`: the estimate and truth trajectories as evo reads them.
pub fn export(current: &Path, args: &ExportArgs) -> Result<()> {
    if !args.tum && !args.mcap {
        bail!("choose a format: --tum or --mcap");
    }
    warn_if_aborted(&args.run_dir)?;
    if args.mcap {
        let config = run_config(&args.run_dir.join("run.csv"), current)?;
        crate::mcap_export::export(
            &config,
            &args.run_dir,
            args.frames.as_deref(),
            args.downsample,
        )?;
        if !args.tum {
            return Ok(());
        }
    }
    let data = read_run_csv(&args.run_dir.join("run.csv"))?;
    for w in &data.warnings {
        eprintln!("warning: {w}");
    }
    for f in report::write_tum(&data.rows, &args.run_dir)? {
        println!("wrote {} ({} poses)", f.display(), data.rows.len());
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct CompareArgs {
    /// Run directories of the same sweep (a fiducial and a natural run, say); each is
    /// summarized with its own config.yaml.
    #[arg(required = true, num_args = 2..)]
    runs: Vec<PathBuf>,
    /// Directory for compare.md and compare.png/.svg; created, and never overwritten.
    #[arg(long)]
    out: PathBuf,
}

/// `testbed compare`: error per station on shared axes, landmarks, tracks lost and wrong
/// associations.
pub fn compare(current: &Path, args: &CompareArgs) -> Result<()> {
    if args.out.join("compare.md").exists() {
        bail!("{}: already holds a comparison; choose another --out", args.out.display());
    }
    let mut loaded = Vec::new();
    for dir in &args.runs {
        warn_if_aborted(dir)?;
        // The run's own config sets the steady state; one an older build wrote may lack newer
        // fields, and then this config's summary settings stand in (said, not hidden).
        let config = match Config::load(&dir.join("config.yaml")) {
            Ok(c) => c,
            Err(e) => {
                eprintln!(
                    "warning: {e:#}; summarizing {} with {}'s run settings",
                    dir.display(),
                    current.display()
                );
                Config::load(current)?
            }
        };
        let config = as_ran(dir, config);
        let truth = truth_of(dir, &config)?;
        let (rows, summary) = report::summarize_csv(&dir.join("run.csv"), &config, truth)?;
        let label = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| dir.display().to_string());
        loaded.push((label, rows, summary));
    }
    let runs: Vec<testbed_analysis::compare::Run> = loaded
        .iter()
        .map(|(label, rows, summary)| testbed_analysis::compare::Run {
            label: label.clone(),
            rows,
            summary,
        })
        .collect();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let md = format!(
        "# Comparison: {}\n\n{}",
        loaded.iter().map(|l| l.0.as_str()).collect::<Vec<_>>().join(" vs "),
        testbed_analysis::compare::to_markdown(&runs)
    );
    std::fs::write(args.out.join("compare.md"), &md)
        .with_context(|| format!("writing {}", args.out.join("compare.md").display()))?;
    let files = testbed_analysis::compare::write_comparison(&runs, &args.out)?;
    println!(
        "{md}\nwrote {}",
        files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(", ")
    );
    Ok(())
}
