//! The contract between the supervisor and its daemons: one typed struct per daemon. The CLI
//! parses it (`testbed daemon <name> ...`, clap) and the supervisor emits the same struct as
//! argv ([`DaemonCommand::argv`], serde), so the two can never disagree on a flag; a test
//! round-trips every daemon's arguments.

use std::path::PathBuf;

use clap::{Args, Subcommand, ValueEnum};
use serde::{Deserialize, Serialize};
use testbed_config::Config;
use testbed_config::Mode;

use crate::natural::Detection;

/// A `--domain` a person gives, checked as `ipc.domain` is (clap's value parser).
pub fn domain(s: &str) -> Result<String, String> {
    checked_domain(s, testbed_config::MAX_DOMAIN_LEN)
}

/// A daemon's `--domain`: a person's, or one a tool derived from it with a suffix.
fn daemon_domain(s: &str) -> Result<String, String> {
    checked_domain(s, 2 * testbed_config::MAX_DOMAIN_LEN)
}

fn checked_domain(s: &str, max: usize) -> Result<String, String> {
    match testbed_config::domain_problem(s, max) {
        None => Ok(s.to_string()),
        // clap quotes the value itself.
        Some(why) => Err(why),
    }
}

/// The stage daemon's backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Backend {
    /// The simulated stage (backlash, switch trip points, step counting).
    Sim,
    /// The Raspberry Pi's GPIO through rppal.
    Rpi,
}

/// Where the capture daemon's frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FrameSource {
    /// Rendered from where the simulated stage really is.
    Render,
    /// A frames directory (`testbed record`), given by `--replay`.
    Replay,
    /// The Camera Module through rpicam-vid (config capture.rpicam).
    Rpicam,
    /// A webcam (config capture.v4l2).
    V4l2,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModeArg {
    Aruco,
    Natural,
}

impl From<ModeArg> for Mode {
    fn from(m: ModeArg) -> Self {
        match m {
            ModeArg::Aruco => Mode::Aruco,
            ModeArg::Natural => Mode::Natural,
        }
    }
}

/// Which detection path, and on the natural path which map.
#[derive(Args, Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DetectionArgs {
    /// Detection mode (default run.mode from config): aruco fiducials or natural features.
    #[arg(long, value_enum)]
    pub mode: Option<ModeArg>,
    /// The natural map (default natural.map from config), from `testbed map build`.
    #[arg(long, value_name = "FILE")]
    pub map: Option<PathBuf>,
}

impl DetectionArgs {
    pub fn resolve(&self, config: &Config) -> Detection {
        Detection::resolve(config, self.mode.map(Into::into), self.map.as_deref())
    }

    /// The arguments that select `detection` exactly (no config default left to resolve).
    pub fn of(detection: &Detection) -> Self {
        match detection {
            Detection::Aruco => DetectionArgs { mode: Some(ModeArg::Aruco), map: None },
            Detection::Natural(map) => {
                DetectionArgs { mode: Some(ModeArg::Natural), map: Some(map.clone()) }
            }
        }
    }
}

#[derive(Args, Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageArgs {
    #[arg(long, value_parser = daemon_domain)]
    pub domain: String,
    #[arg(long, value_enum, default_value_t = Backend::Sim)]
    pub backend: Backend,
    /// Simulated stage only: real seconds per simulated second (0: instant).
    #[arg(long, default_value_t = 1.0)]
    pub time_scale: f64,
    /// Simulated stage only: the run's seed, from which the stage draws where its axes start
    /// and every actuation of their switches (the rig as built comes from config).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

#[derive(Args, Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaptureArgs {
    #[arg(long, value_parser = daemon_domain)]
    pub domain: String,
    #[arg(long, value_enum, default_value_t = FrameSource::Render)]
    pub source: FrameSource,
    /// The frames directory (index.csv and PNGs, as `testbed record` writes) to replay.
    #[arg(long, required_if_eq("source", "replay"))]
    pub replay: Option<PathBuf>,
    /// Seed of the rendered noise (render).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

#[derive(Args, Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DirectArgs {
    #[arg(long, value_parser = daemon_domain)]
    pub domain: String,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

#[derive(Args, Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectArgs {
    #[arg(long, value_parser = daemon_domain)]
    pub domain: String,
    #[command(flatten)]
    #[serde(flatten)]
    pub detection: DetectionArgs,
}

#[derive(Args, Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EstimateArgs {
    #[arg(long, value_parser = daemon_domain)]
    pub domain: String,
    #[command(flatten)]
    #[serde(flatten)]
    pub detection: DetectionArgs,
    /// Draw the initial error from the initial covariance with this seed (a Monte Carlo run)
    /// instead of the configured offset; PnP initialization ignores it.
    #[arg(long)]
    pub initial_seed: Option<u64>,
    /// Go on from this checkpoint (`checkpoint::Checkpoint`: a restarted estimator, a resumed
    /// run), its covariance times `estimator.restart_inflation`, instead of initializing.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// The observations come from the direct simulator: independent pixel noise per frame,
    /// which the filter then models exactly (no `estimator.repeat_noise`), as in process.
    #[arg(long)]
    pub direct: bool,
}

#[derive(Args, Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoggerArgs {
    #[arg(long, value_parser = daemon_domain)]
    pub domain: String,
    #[arg(long)]
    pub out: PathBuf,
    /// Continue `out` (a restarted logger, a resumed run) instead of creating it.
    #[arg(long)]
    pub append: bool,
    /// The run's clock origin (CLOCK_MONOTONIC ns) for `t_s`; default the first estimate's
    /// capture.
    #[arg(long)]
    pub t0_ns: Option<u64>,
}

/// `testbed record`: the recorder, a tool a person attaches by hand and the supervisor starts
/// for `run --record` (so its arguments are typed the same way).
#[derive(Args, Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordArgs {
    #[arg(long, value_parser = daemon_domain)]
    pub domain: String,
    /// The frames directory to create; it must not exist.
    #[arg(long)]
    pub out: PathBuf,
}

/// `testbed view`: the Foxglove observer, a tool a person attaches by hand and the supervisor
/// starts for `run --view` and `run --record-mcap`.
#[derive(Args, Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewArgs {
    /// The pipeline's domain (a run says it: "pipeline ready on domain ...").
    #[arg(long, value_parser = daemon_domain)]
    pub domain: String,
    /// Serve the Foxglove WebSocket protocol on this address (port 0: any free port, printed).
    /// Every interface by default: see docs/viewer.md for keeping it on loopback.
    #[arg(long, default_value = "0.0.0.0:8765")]
    pub listen: String,
    /// No WebSocket server: only record (with --record-mcap).
    #[arg(long, requires = "record_mcap")]
    pub no_listen: bool,
    /// Also write every channel into this MCAP file (must not exist).
    #[arg(long, value_name = "FILE")]
    pub record_mcap: Option<PathBuf>,
    /// Camera images a second at most (0: none).
    #[arg(long, default_value_t = 2.0)]
    pub image_hz: f64,
    /// Average the image over blocks of this many pixels a side before sending it.
    #[arg(long, default_value_t = 2)]
    pub downsample: usize,
}

/// `testbed daemon <name>`: every daemon of the pipeline.
#[derive(Subcommand, Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DaemonCommand {
    /// The stage: serves stage/command, publishes stage/state.
    Stage(StageArgs),
    /// The capture daemon: takes frames into shared memory on capture/command.
    Capture(CaptureArgs),
    /// The direct simulator in place of capture and detect: serves capture/command and
    /// publishes observations (no images).
    Direct(DirectArgs),
    /// The detect daemon: frames -> observations (ArUco or ORB + KLT over the borrowed frame).
    Detect(DetectArgs),
    /// The estimate daemon: observations -> estimates (MEKF).
    Estimate(EstimateArgs),
    /// The CSV logger: estimates -> run.csv.
    Logger(LoggerArgs),
}

impl DaemonCommand {
    pub fn name(&self) -> &'static str {
        match self {
            DaemonCommand::Stage(_) => "stage",
            DaemonCommand::Capture(_) => "capture",
            DaemonCommand::Direct(_) => "direct",
            DaemonCommand::Detect(_) => "detect",
            DaemonCommand::Estimate(_) => "estimate",
            DaemonCommand::Logger(_) => "logger",
        }
    }

    /// The arguments after `testbed daemon`: the name, then the struct's flags.
    pub fn argv(&self) -> Vec<String> {
        let flags = match self {
            DaemonCommand::Stage(a) => to_argv(a),
            DaemonCommand::Capture(a) => to_argv(a),
            DaemonCommand::Direct(a) => to_argv(a),
            DaemonCommand::Detect(a) => to_argv(a),
            DaemonCommand::Estimate(a) => to_argv(a),
            DaemonCommand::Logger(a) => to_argv(a),
        };
        std::iter::once(self.name().to_string()).chain(flags).collect()
    }

    pub fn run(&self, config: &Config) -> anyhow::Result<()> {
        match self {
            DaemonCommand::Stage(a) => crate::stage::run(config, a),
            DaemonCommand::Capture(a) => crate::capture::run(config, a),
            DaemonCommand::Direct(a) => crate::direct::run(config, a),
            DaemonCommand::Detect(a) => crate::detect::run(config, a),
            DaemonCommand::Estimate(a) => crate::estimate::run(config, a),
            DaemonCommand::Logger(a) => crate::logger::run(config, a),
        }
    }
}

/// A struct of flags as clap reads them: each field `--kebab-name value` in declaration
/// order, `true` as a bare flag, `None` and `false` left out. Nested (flattened) structs are
/// flat already in serde's output.
pub fn to_argv<T: Serialize>(args: &T) -> Vec<String> {
    // A derived Serialize of plain fields cannot fail, and every field is a scalar.
    let Ok(serde_json::Value::Object(fields)) = serde_json::to_value(args) else {
        unreachable!("daemon arguments serialize to an object")
    };
    let mut argv = Vec::new();
    for (name, value) in fields {
        let flag = format!("--{}", name.replace('_', "-"));
        match value {
            serde_json::Value::Null | serde_json::Value::Bool(false) => {}
            serde_json::Value::Bool(true) => argv.push(flag),
            serde_json::Value::String(s) => argv.extend([flag, s]),
            other => argv.extend([flag, other.to_string()]),
        }
    }
    argv
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser, Debug)]
    struct Cli {
        #[command(subcommand)]
        daemon: DaemonCommand,
    }

    fn round_trip(d: DaemonCommand) {
        let argv = d.argv();
        let parsed = Cli::try_parse_from(std::iter::once("daemon".to_string()).chain(argv.clone()))
            .unwrap_or_else(|e| panic!("{argv:?}: {e}"));
        assert_eq!(parsed.daemon, d, "{argv:?}");
    }

    #[test]
    fn every_daemons_arguments_parse_back_to_what_was_emitted() {
        let domain = "d-1".to_string();
        round_trip(DaemonCommand::Stage(StageArgs {
            domain: domain.clone(),
            backend: Backend::Rpi,
            time_scale: 0.05,
            seed: 12,
        }));
        for source in [FrameSource::Render, FrameSource::Rpicam, FrameSource::V4l2] {
            round_trip(DaemonCommand::Capture(CaptureArgs {
                domain: domain.clone(),
                source,
                replay: None,
                seed: 7,
            }));
        }
        round_trip(DaemonCommand::Capture(CaptureArgs {
            domain: domain.clone(),
            source: FrameSource::Replay,
            replay: Some("rec dir/frames".into()),
            seed: 1,
        }));
        round_trip(DaemonCommand::Direct(DirectArgs { domain: domain.clone(), seed: 3 }));
        for detection in [
            DetectionArgs { mode: Some(ModeArg::Aruco), map: None },
            DetectionArgs { mode: Some(ModeArg::Natural), map: Some("m.bin".into()) },
            DetectionArgs::default(),
        ] {
            round_trip(DaemonCommand::Detect(DetectArgs {
                domain: domain.clone(),
                detection: detection.clone(),
            }));
            round_trip(DaemonCommand::Estimate(EstimateArgs {
                domain: domain.clone(),
                detection,
                initial_seed: Some(9),
                resume: Some("logs/estimate.checkpoint.json".into()),
                direct: true,
            }));
        }
        round_trip(DaemonCommand::Logger(LoggerArgs {
            domain: domain.clone(),
            out: "run.csv".into(),
            append: false,
            t0_ns: None,
        }));
        round_trip(DaemonCommand::Logger(LoggerArgs {
            domain: domain.clone(),
            out: "run.csv".into(),
            append: true,
            t0_ns: Some(12_345_678_901),
        }));
        #[derive(Parser, Debug)]
        struct Record {
            #[command(flatten)]
            args: RecordArgs,
        }
        let r = RecordArgs { domain, out: "rec/frames".into() };
        let argv = std::iter::once("record".to_string()).chain(to_argv(&r));
        assert_eq!(Record::try_parse_from(argv).unwrap().args, r);
        #[derive(Parser, Debug)]
        struct View {
            #[command(flatten)]
            args: ViewArgs,
        }
        let v = ViewArgs {
            domain: "x".into(),
            listen: "127.0.0.1:0".into(),
            no_listen: true,
            record_mcap: Some("run/run.mcap".into()),
            image_hz: 0.5,
            downsample: 4,
        };
        let argv = std::iter::once("view".to_string()).chain(to_argv(&v));
        assert_eq!(View::try_parse_from(argv).unwrap().args, v);
    }

    #[test]
    fn flags_come_in_declaration_order_with_the_domain_first() {
        // So `daemon <name> --domain D` finds a daemon by its command line (pgrep, tests).
        let d = "x".to_string();
        for daemon in [
            DaemonCommand::Stage(StageArgs {
                domain: d.clone(),
                backend: Backend::Sim,
                time_scale: 1.0,
                seed: 1,
            }),
            DaemonCommand::Capture(CaptureArgs {
                domain: d.clone(),
                source: FrameSource::Render,
                replay: None,
                seed: 1,
            }),
            DaemonCommand::Direct(DirectArgs { domain: d.clone(), seed: 1 }),
            DaemonCommand::Estimate(EstimateArgs {
                domain: d.clone(),
                detection: DetectionArgs::default(),
                initial_seed: None,
                resume: None,
                direct: false,
            }),
            DaemonCommand::Logger(LoggerArgs {
                domain: d.clone(),
                out: "a.csv".into(),
                append: false,
                t0_ns: None,
            }),
        ] {
            let argv = daemon.argv();
            assert_eq!(argv[1..3], ["--domain", "x"], "{argv:?}");
        }
        let stage = DaemonCommand::Stage(StageArgs {
            domain: d,
            backend: Backend::Rpi,
            time_scale: 0.5,
            seed: 3,
        });
        assert_eq!(
            stage.argv(),
            ["stage", "--domain", "x", "--backend", "rpi", "--time-scale", "0.5", "--seed", "3"]
        );
    }
}
