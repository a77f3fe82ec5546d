//! `testbed`: the command a person runs. Each subcommand's `--help` explains it.

mod analyze_cmd;
mod bench_detect;
mod bench_pipeline;
mod bench_transport;
mod bench_view;
mod cad_cmd;
mod calibrate;
mod calibrate_rig;
mod diagram;
mod doctor;
mod light_arm;
mod map_cmd;
mod mcap_export;
mod owner;
mod profile;
mod progress;
mod render_cmd;
mod run_dir;
mod simulate;
mod stage_cmd;
mod supervisor;
mod view;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use testbed_config::Config;
use testbed_scene::body::Body;
use testbed_scene::landmarks::LandmarkMap;

#[derive(Parser)]
#[command(
    name = "testbed",
    version,
    about = "Hardware-in-the-loop testbed for optical relative navigation around a small-body analog",
    long_about = "Hardware-in-the-loop testbed for optical relative navigation: a camera on a linear rail approaches a \
3D-printed tri-axial ellipsoid, detects landmarks on it, estimates its pose with a multiplicative EKF and \
characterizes the estimate against ground truth from the stage.\n\nEvery subcommand reads config.yaml (or --config)."
)]
struct Cli {
    /// The configuration file (validated before anything runs).
    #[arg(long, global = true, default_value = "config.yaml")]
    config: PathBuf,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the sweep from `run:` in config and write a run directory.
    ///
    /// With --simulate --direct the direct landmark simulator (no images) feeds the MEKF in
    /// process. The run directory gets run.csv (estimate and truth every frame), the config
    /// used, manifest.json, summary.json / summary.md and the figures of `testbed analyze`.
    /// With --monte-carlo N it repeats the sweep N times with independent noise and initial
    /// errors drawn from the initial covariance, and reports ANEES and NIS against their
    /// chi-square bounds. Without --direct the pipeline runs as processes (see README).
    Run(simulate::RunArgs),
    /// Characterize a run from its CSV alone: summary.json / summary.md, characterization.md
    /// and six figures (PNG and SVG): errors inside the 3-sigma envelope, error against
    /// stand-off, the characterization (range, illumination, landmarks in view, turntable),
    /// residuals and landmark counts, NEES and NIS against their chi-square bounds, NEES per
    /// station. A truncated last row is reported and skipped; anything else malformed is an
    /// error naming line and column.
    Analyze(analyze_cmd::AnalyzeArgs),
    /// Compare runs of the same sweep (fiducial against natural): error per station on shared
    /// axes, landmarks accepted, tracks lost, wrong associations (simulator).
    Compare(analyze_cmd::CompareArgs),
    /// Export a run: its estimate and truth trajectories (TUM, as evo reads it), or its
    /// Foxglove channels as MCAP.
    Export(analyze_cmd::ExportArgs),
    /// Draw the rig (side elevation and plan view) from config.yaml as SVG.
    Diagram {
        #[arg(long, default_value = "Images/rig.svg")]
        out: PathBuf,
    },
    /// Render one simulated camera frame as a PNG (for a person to look at), with the
    /// projected landmark positions beside it as CSV.
    Render(render_cmd::RenderArgs),
    /// The natural-feature map: build it from a fiducial run with recorded frames, or show one.
    Map {
        #[command(subcommand)]
        map: MapCommand,
    },
    /// Write the landmark map (id = marker_id * 4 + corner, position, normal) derived from the
    /// body in config.
    Landmarks {
        #[arg(long, default_value = "data/landmark_map.csv")]
        out: PathBuf,
    },
    /// Run one pipeline daemon (the supervisor starts these; a person can too).
    Daemon {
        #[command(subcommand)]
        daemon: testbed_pipeline::args::DaemonCommand,
    },
    /// Launch the simulated pipeline without a sweep (stage homed) until Ctrl-C, for tools to
    /// attach to by domain.
    Up {
        /// Where the daemons' logs go (must not exist).
        #[arg(long)]
        logs: PathBuf,
        #[arg(long, value_parser = testbed_pipeline::args::domain)]
        domain: Option<String>,
        #[arg(long, default_value_t = 1.0)]
        time_scale: f64,
    },
    /// Record a running pipeline's frames (PNG and index.csv) for `run --replay`.
    Record(testbed_pipeline::args::RecordArgs),
    /// Attach a CSV logger to a running pipeline: one flushed row per estimate from now on.
    Log {
        #[arg(long, value_parser = testbed_pipeline::args::domain)]
        domain: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// Bench work on the stage: home, move, turn, light, status through the stage daemon of
    /// a domain, or --dry-run on a simulated stage; budget prints the ground-truth error budget.
    Stage(stage_cmd::StageArgs),
    /// Per-stage latency of a running pipeline (any domain): a live table of p50 / p90 / p99 /
    /// max per stage, frames per second and dropped frames; --out writes the distributions
    /// (CSV, JSON) and a figure.
    Profile(profile::ProfileArgs),
    /// Serve a running pipeline to Foxglove (WebSocket; connect to ws://HOST:8765) and/or
    /// record it into MCAP: the camera image, the landmarks by what became of each, the
    /// estimated and true poses in a 3D scene of the rig, error against 3 sigma, NIS, counts
    /// and latency. Read-only: nothing a client sends reaches the pipeline (docs/viewer.md).
    View(testbed_pipeline::args::ViewArgs),
    /// Benchmarks that need processes (criterion benches cover the kernels; see BENCHMARKS.md).
    Bench {
        #[command(subcommand)]
        bench: BenchCommand,
    },
    /// Calibration measurements (noise: the detector's pixel noise with the stage parked).
    Calibrate {
        #[command(subcommand)]
        command: calibrate::CalibrateCommand,
    },
    /// Generate the body (OpenSCAD and STL) and the true-scale marker sheet (SVG) from config.
    Cad(cad_cmd::CadArgs),
    /// Check this machine for what the testbed needs (OpenCV, /dev/shm, GPIO, the PWM chip,
    /// the camera, the clock, real-time priority) and print what to fix.
    Doctor,
    /// Config tools.
    Config {
        #[command(subcommand)]
        command: ConfigCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// The same frames through iceoryx2 and through a Unix domain socket, publisher and
    /// subscriber in separate processes, 64 KiB to 8 MiB: p50 and p99 per size, and the ratio.
    Transport(bench_transport::TransportArgs),
    /// The rendered simulation end to end at the configured resolution, frames back to back
    /// at one station: per-stage times, throughput and pipelining efficiency.
    Pipeline(bench_pipeline::PipelineBenchArgs),
    /// The fiducial detector on a recorded frames directory: the whole frame searched at
    /// every frame against the prior-guided path, in one process on the same frames (wall,
    /// CPU, where the time goes, corner and estimate differences).
    Detect(bench_detect::DetectBenchArgs),
    /// What the Foxglove view costs the pipeline: recorded frames replayed without it and with
    /// it serving a client subscribed to every channel, alternated; capture to estimate p50
    /// and p99 of each and their ratio.
    View(bench_view::ViewBenchArgs),
    /// The subscriber side of `bench transport` (started by it).
    #[command(hide = true)]
    TransportPeer(bench_transport::PeerArgs),
}

#[derive(Subcommand)]
enum MapCommand {
    /// Build the natural map from a fiducial run's recorded frames and estimated poses
    /// (`testbed run --simulate --record RUN_DIR/frames --out RUN_DIR` first).
    Build(map_cmd::BuildArgs),
    /// Provenance and statistics of a natural map.
    Show { file: PathBuf },
}

#[derive(Subcommand)]
enum ConfigCommand {
    /// Validate the configuration and print every problem with its YAML path.
    Check,
    /// Set values in the config file in place, comments kept, checked before it is written:
    /// `testbed config set run.light_arm_deg='[20, 50, 80]' stage.turntable.backlash=0.003`.
    /// A key is its whole path, also into an inline mapping
    /// (`estimator.repeat_noise.bias_px_per_m`); all assignments are written or none.
    Set {
        #[arg(required = true, value_name = "SECTION.KEY=VALUE")]
        assignments: Vec<String>,
    },
}

/// How long a tool attached by hand waits for the pipeline it names.
const ATTACH_WAIT: std::time::Duration = std::time::Duration::from_secs(3);

/// SIGHUP (the terminal closed) ends every process the way SIGTERM does: the supervisor stops
/// its sweep, disables the stage and records the run as failed; a daemon stops cleanly.
extern "C" fn hangup(_: libc::c_int) {
    // SAFETY: raise(3) is async-signal-safe.
    unsafe {
        libc::raise(libc::SIGTERM);
    }
}

fn main() {
    // SAFETY: signal(2) with a handler that only calls an async-signal-safe function.
    unsafe {
        libc::signal(libc::SIGHUP, hangup as *const () as libc::sighandler_t);
    }
    // iceoryx2 warns on every start that it runs without a config file; that is intended.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        // Colour only for a person at a terminal: daemon logs and the manifest's failures
        // (which quote them) stay plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// The `testbed run` options of a recorded command line (a run's manifest).
fn run_args_of(command: &[String]) -> Result<simulate::RunArgs> {
    match Cli::try_parse_from(command)?.command {
        Command::Run(args) if args.resume.is_none() => Ok(args),
        _ => anyhow::bail!("not a `testbed run` that started a run: {}", command.join(" ")),
    }
}

/// `testbed config set`: every assignment in one edit, checked before the file is replaced.
fn config_set(path: &Path, assignments: &[String]) -> Result<()> {
    let keys = assignments
        .iter()
        .map(|a| match a.split_once('=') {
            Some((k, v)) if k.contains('.') => Ok((k.trim(), v.trim().to_string())),
            _ => anyhow::bail!("{a:?}: expected SECTION.KEY=VALUE, as in run.frames_per_station=6"),
        })
        .collect::<Result<Vec<_>>>()?;
    testbed_config::edit::set_in_place(path, &keys)?;
    println!("{}: set {}", path.display(), assignments.join(", "));
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    // A resumed run reads its own config copy, not --config.
    if let Command::Run(simulate::RunArgs { resume: Some(dir), .. }) = &cli.command {
        return simulate::resume(dir);
    }
    // The transport bench reads no config, and the tools that read a run directory use its
    // own (`--config` only where it has none): they run from any directory.
    match &cli.command {
        Command::Analyze(args) => return analyze_cmd::analyze(&cli.config, args),
        Command::Export(args) => return analyze_cmd::export(&cli.config, args),
        Command::Compare(args) => return analyze_cmd::compare(&cli.config, args),
        Command::Bench { bench: BenchCommand::Transport(args) } => {
            return bench_transport::run(args)
        }
        Command::Bench { bench: BenchCommand::TransportPeer(args) } => {
            return bench_transport::peer(args)
        }
        _ => {}
    }
    let config = Config::load(&cli.config)?;
    // What only the wire knows: every detector's output must fit one observation batch.
    config.check_observation_capacity(&cli.config, testbed_ipc_types::MAX_OBSERVATIONS)?;
    match cli.command {
        Command::Run(args) => simulate::run(&cli.config, &config, &args),
        Command::Render(args) => render_cmd::run(&config, &args),
        Command::Analyze(_) | Command::Export(_) | Command::Compare(_) => {
            unreachable!("run with the run directories' configs above")
        }
        Command::Diagram { out } => {
            diagram::write(&config, &out)?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Map { map: MapCommand::Build(args) } => map_cmd::build(&config, &args),
        Command::Map { map: MapCommand::Show { file } } => map_cmd::show(&file),
        Command::Landmarks { out } => {
            let body = Body::from_config(&config.body)?;
            let map = LandmarkMap::from_body(&body);
            if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            map.write_csv(&out)?;
            println!("{}: {} landmarks on {} markers", out.display(), map.len(), body.pads.len());
            Ok(())
        }
        Command::Daemon { daemon } => daemon.run(&config),
        Command::Up { logs, domain, time_scale } => {
            let domain =
                domain.unwrap_or_else(|| format!("{}-{}", config.ipc.domain, std::process::id()));
            let opts = supervisor::PipelineOptions {
                domain,
                input: supervisor::Input::Frames {
                    source: testbed_pipeline::args::FrameSource::Render,
                    replay: None,
                },
                record: None,
                view: None,
                stage: testbed_pipeline::stage::Backend::Sim,
                time_scale,
                seed: config.simulator.seed,
                detection: testbed_pipeline::natural::Detection::resolve(&config, None, None),
                initial_seed: None,
            };
            supervisor::up(&cli.config, &config, &logs, &opts)
        }
        Command::Log { domain, out } => {
            testbed_pipeline::channel::require_pipeline(&config, &domain, ATTACH_WAIT)?;
            testbed_pipeline::logger::attach(&config, &domain, &out)
        }
        Command::Record(args) => {
            testbed_pipeline::channel::require_pipeline(&config, &args.domain, ATTACH_WAIT)?;
            testbed_pipeline::recorder::run(&config, &args.domain, &args.out)
        }
        Command::Stage(args) => stage_cmd::run(&cli.config, &config, &args),
        Command::Profile(args) => profile::run(&config, &args),
        Command::View(args) => view::run(&config, &args),
        Command::Doctor => doctor::run(&config),
        Command::Calibrate { command } => calibrate::run(&cli.config, &config, &command),
        Command::Cad(args) => cad_cmd::run(&config, &args),
        Command::Bench { bench } => match bench {
            BenchCommand::Pipeline(args) => bench_pipeline::run(&cli.config, &config, &args),
            BenchCommand::Detect(args) => bench_detect::run(&config, &args),
            BenchCommand::View(args) => bench_view::run(&cli.config, &config, &args),
            BenchCommand::Transport(_) | BenchCommand::TransportPeer(_) => {
                unreachable!("run without a config above")
            }
        },
        Command::Config { command: ConfigCommand::Check } => {
            println!("{}: valid", cli.config.display());
            Ok(())
        }
        Command::Config { command: ConfigCommand::Set { assignments } } => {
            config_set(&cli.config, &assignments)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every `testbed ...` line in a code block of README.md and docs/*.md, continuation lines
    /// joined and comments cut: the commands the guide shows.
    fn documented_commands() -> Vec<(String, String)> {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut files = vec![root.join("README.md")];
        let mut docs: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
            .unwrap()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "md"))
            .collect();
        docs.sort();
        files.extend(docs);
        let mut out = Vec::new();
        for file in files {
            let text = std::fs::read_to_string(&file).unwrap();
            let mut in_block = false;
            let mut pending = String::new();
            for line in text.lines() {
                if line.trim_start().starts_with("```") {
                    in_block = !in_block;
                    continue;
                }
                if !in_block {
                    continue;
                }
                let code = line.split(" #").next().unwrap_or("").trim();
                let joined = format!("{pending}{}", code.trim_end_matches('\\'));
                if code.ends_with('\\') {
                    pending = format!("{} ", joined.trim_end());
                    continue;
                }
                pending.clear();
                let cmd = joined.trim();
                let cmd = cmd.strip_prefix("./target/release/").unwrap_or(cmd);
                if cmd.starts_with("testbed ") {
                    out.push((file.display().to_string(), cmd.to_string()));
                }
            }
        }
        out
    }

    /// The guide cannot drift from the program: each command it shows parses with the CLI.
    #[test]
    fn every_command_in_the_readme_and_docs_parses() {
        let commands = documented_commands();
        assert!(commands.len() > 30, "only {} commands found", commands.len());
        let mut bad = Vec::new();
        for (file, cmd) in &commands {
            let args = shlex::split(cmd).unwrap_or_default();
            if let Err(e) = Cli::try_parse_from(&args) {
                if e.kind() != clap::error::ErrorKind::DisplayHelp {
                    bad.push(format!(
                        "{file}: {cmd}\n  {}",
                        e.to_string().lines().next().unwrap_or("")
                    ));
                }
            }
        }
        assert!(bad.is_empty(), "{} commands do not parse:\n{}", bad.len(), bad.join("\n"));
    }
}
