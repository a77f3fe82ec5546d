//! The supervisor: creates the services of a domain, launches the daemons as child processes
//! (`testbed daemon <name>` with the typed arguments of `testbed_pipeline::args`, the same
//! commands a person runs by hand), waits until each is connected, runs the sweep from `run:`,
//! and writes the run directory. A daemon that dies is reported with its exit status and the
//! tail of its log, and the run is marked failed instead of hanging; Ctrl-C or SIGTERM
//! disables the stage and stops the children.
//!
//! Every wait sleeps in one WaitSet (estimates, the two command services' replies, a tick for
//! the children) and decides by the pure functions of [`deadline`], which are tested at their
//! edges.

use std::fs::File;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};

use testbed_config::Config;
use testbed_config::Light;
use testbed_estimator::record::{monotonic_ns, RunWriter};
use testbed_ipc_types::*;
use testbed_pipeline::args::{
    to_argv, Backend, CaptureArgs, DaemonCommand, DetectArgs, DetectionArgs, DirectArgs,
    EstimateArgs, FrameSource, LoggerArgs, RecordArgs, StageArgs, ViewArgs,
};
use testbed_pipeline::channel::{self, CommandClient, Receiver};
use testbed_pipeline::checkpoint::Checkpoint;
use testbed_pipeline::natural::Detection;
use testbed_pipeline::runner::{Runner, Woke};
use testbed_sim::sweep::{move_time, stations, Station};

use crate::light_arm;
use crate::owner::DomainOwner;
use crate::progress::{self, Outcome, Progress};
use crate::run_dir::RunDir;

/// How long the daemons get to connect, and how long a station may take beyond its expected
/// frames (a timeout is recorded in the manifest, not hidden).
const READY_TIMEOUT: Duration = Duration::from_secs(60);
const STATION_SLACK: Duration = Duration::from_secs(30);
const HOME_TIMEOUT: Duration = Duration::from_secs(120);
/// After capture replies, how long the last frames' estimates may take before the missing
/// ones count as dropped, and how often a station may take frames again.
const RETAKE_AFTER: Duration = Duration::from_secs(2);
const MAX_RETAKES: u32 = 3;
/// How often a wait looks at the children (exit status) between events.
const CHILD_CHECK: Duration = Duration::from_millis(200);

/// The timeout decisions, as pure functions of the clock (dora's node_exit style).
pub mod deadline {
    use std::time::{Duration, Instant};

    /// When a station must be done: its frames at the configured interval, plus the slack.
    pub fn station(start: Instant, frames: u32, interval_s: f64, slack: Duration) -> Instant {
        start + Duration::from_secs_f64(frames as f64 * interval_s) + slack
    }

    /// When a stage move must have been replied to: the move (scaled like the simulated
    /// stage's clock), plus the slack.
    pub fn stage_move(start: Instant, move_s: f64, time_scale: f64, slack: Duration) -> Instant {
        start + Duration::from_secs_f64((move_s * time_scale).max(0.0)) + slack
    }

    /// Whether a wait that must end by `deadline` has run out at `now` (the deadline itself
    /// is still in time).
    pub fn expired(now: Instant, deadline: Instant) -> bool {
        now > deadline
    }

    /// How long to sleep at `now` before looking again: until the deadline, at most `tick`.
    pub fn next_wake(now: Instant, deadline: Instant, tick: Duration) -> Duration {
        deadline.saturating_duration_since(now).min(tick)
    }

    /// The frames of a station to take again: of those `requested`, the ones no estimate came
    /// for although a later frame's did (frames go through the pipeline in order, and the
    /// frames channel drops its oldest: these were dropped, and will never come); and once
    /// the station has `settled` (capture done, no daemon paused, and nothing arrived for a
    /// while since), the rest still missing. What is still on its way is never taken twice,
    /// so a station gets exactly its frames.
    pub fn dropped(
        requested: &[u64],
        estimated: &std::collections::BTreeSet<u64>,
        settled: bool,
    ) -> Vec<u64> {
        let last = estimated.iter().next_back().copied();
        requested
            .iter()
            .copied()
            .filter(|s| !estimated.contains(s) && (settled || last.is_some_and(|l| *s < l)))
            .collect()
    }

    /// Whether a station's wait has settled at `now`: capture finished, no daemon is paused,
    /// and `grace` has passed since the later of capture's end and the last change (an
    /// estimate arriving, a pause ending).
    pub fn settled(
        capture_done: Option<Instant>,
        last_change: Instant,
        paused: bool,
        now: Instant,
        grace: Duration,
    ) -> bool {
        capture_done.is_some_and(|done| {
            !paused && now.saturating_duration_since(done.max(last_change)) > grace
        })
    }

    /// A nap that overslept by more than this was a pause of the supervisor (Ctrl-Z, SIGSTOP)
    /// or of the whole machine, not slowness.
    pub const PAUSE: Duration = Duration::from_secs(1);

    /// The deadline after a nap of `asked` that took `took`: time the pipeline was not
    /// running does not count against it. While a daemon is stopped (SIGSTOP) the whole nap
    /// is added; a nap that overslept by more than [`PAUSE`] adds the oversleep.
    pub fn after_nap(
        deadline: Instant,
        asked: Duration,
        took: Duration,
        daemon_stopped: bool,
    ) -> Instant {
        if daemon_stopped {
            deadline + took
        } else if took > asked + PAUSE {
            deadline + (took - asked)
        } else {
            deadline
        }
    }
}

/// What feeds the estimator.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// The capture daemon takes frames from `source` (`replay`: this frames directory) and
    /// detect finds the landmarks.
    Frames { source: FrameSource, replay: Option<PathBuf> },
    /// The direct simulator publishes observations; no frames, no detector.
    Direct,
}

#[derive(Debug, Clone)]
pub struct PipelineOptions {
    pub domain: String,
    pub input: Input,
    /// Record every frame into this frames directory (`testbed record` as a child).
    pub record: Option<PathBuf>,
    /// The Foxglove observer (`testbed view` as a child).
    pub view: Option<View>,
    /// The stage daemon's backend: the simulated stage, or the rig's (rppal).
    pub stage: Backend,
    /// Simulated stage moves and settling run this much faster than real time.
    pub time_scale: f64,
    pub seed: u64,
    /// Fiducial or natural detection (the detect and estimate daemons get it as arguments).
    pub detection: Detection,
    /// Draw the filter's initial error from its initial covariance with this seed (a Monte
    /// Carlo run) instead of the configured offset.
    pub initial_seed: Option<u64>,
}

/// What `testbed view` started with a run does.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// Serve the WebSocket protocol on this address.
    pub listen: Option<String>,
    /// Record the channels into the run directory's run.mcap.
    pub record_mcap: bool,
}

impl View {
    fn args(&self, domain: &str, run_dir: &Path) -> ViewArgs {
        ViewArgs {
            domain: domain.into(),
            listen: self.listen.clone().unwrap_or_else(|| "0.0.0.0:8765".into()),
            no_listen: self.listen.is_none(),
            record_mcap: self.record_mcap.then(|| run_dir.join("run.mcap")),
            image_hz: 2.0,
            downsample: 2,
        }
    }
}

impl PipelineOptions {
    /// The daemons of this pipeline, in start order (the logger first: it drains last); the
    /// estimator goes on from `resume` if given.
    fn daemons(&self, logger: Option<LoggerArgs>, resume: Option<PathBuf>) -> Vec<DaemonCommand> {
        let domain = self.domain.clone();
        let detection = DetectionArgs::of(&self.detection);
        let mut d = Vec::new();
        if let Some(logger) = logger {
            d.push(DaemonCommand::Logger(logger));
        }
        d.push(DaemonCommand::Stage(StageArgs {
            domain: domain.clone(),
            backend: self.stage,
            time_scale: self.time_scale,
            seed: self.seed,
        }));
        d.push(DaemonCommand::Estimate(EstimateArgs {
            domain: domain.clone(),
            detection: detection.clone(),
            initial_seed: self.initial_seed,
            resume,
            direct: matches!(self.input, Input::Direct),
        }));
        match &self.input {
            Input::Frames { source, replay } => {
                d.push(DaemonCommand::Detect(DetectArgs { domain: domain.clone(), detection }));
                d.push(DaemonCommand::Capture(CaptureArgs {
                    domain,
                    source: *source,
                    replay: replay.clone(),
                    seed: self.seed,
                }));
            }
            Input::Direct => d.push(DaemonCommand::Direct(DirectArgs { domain, seed: self.seed })),
        }
        d
    }

    fn title(&self, config: &Config) -> String {
        let mode = match &self.detection {
            Detection::Aruco => "fiducial".to_string(),
            Detection::Natural(map) => format!("natural features, map {}", map.display()),
        };
        match &self.input {
            Input::Direct => "Direct simulated sweep through the processes".to_string(),
            Input::Frames { source: FrameSource::Render, .. } => {
                format!("Rendered-image sweep ({mode})")
            }
            Input::Frames { source: FrameSource::Replay, replay } => format!(
                "Replayed frames from {} ({mode})",
                replay.as_deref().unwrap_or(Path::new("?")).display()
            ),
            Input::Frames { source: FrameSource::Rpicam, .. } => {
                format!("Camera frames ({}) ({mode})", config.capture.rpicam.command)
            }
            Input::Frames { source: FrameSource::V4l2, .. } => {
                format!("Webcam frames (/dev/video{}) ({mode})", config.capture.v4l2.device)
            }
        }
    }
}

/// A daemon that exited: typed, so a sweep can restart it.
#[derive(Debug, thiserror::Error)]
#[error("the {name} daemon exited ({status}); last lines of {log}:\n{tail}{}", disk_full.as_deref().unwrap_or(""))]
pub struct DaemonDied {
    name: &'static str,
    status: String,
    log: String,
    tail: String,
    /// Set when the file system of its log (the run directory) is full: no restart can help.
    disk_full: Option<String>,
}

/// Below this, a run directory's file system counts as full.
const DISK_FULL: u64 = 64 * 1024;

/// Bytes available to us on the file system holding `path`.
fn disk_free(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
    // SAFETY: statvfs(3) fills the struct we own from a NUL-terminated path.
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: as above; `c` outlives the call.
    (unsafe { libc::statvfs(c.as_ptr(), &mut s) } == 0).then(|| s.f_bavail * s.f_frsize)
}

struct Daemon {
    name: &'static str,
    /// What it runs, to start it again; `None` for the recorder, which is not restarted (its
    /// frames directory would have a gap).
    command: Option<DaemonCommand>,
    child: Child,
    log: PathBuf,
    /// A watcher whose end does not end the run (a live view that records nothing): when it
    /// dies the run says so and goes on without it.
    optional: bool,
}

impl Daemon {
    /// `testbed --config CONFIG <args...>`, its output to `logs/<name>.log`, or for a daemon
    /// started again (a restart, a resumed run) `logs/<name>.2.log` and on: every log is kept.
    fn start(
        name: &'static str,
        command: Option<DaemonCommand>,
        config: &Path,
        args: &[String],
        logs: &Path,
    ) -> Result<Daemon> {
        let log = (1..)
            .map(|k| match k {
                1 => logs.join(format!("{name}.log")),
                k => logs.join(format!("{name}.{k}.log")),
            })
            .find(|p| !p.exists())
            .unwrap_or_else(|| logs.join(format!("{name}.log")));
        let out = File::create_new(&log).with_context(|| format!("creating {}", log.display()))?;
        let mut cmd = Command::new(std::env::current_exe()?);
        cmd.arg("--config")
            .arg(config)
            .args(args)
            .stdin(Stdio::null())
            .stdout(out.try_clone()?)
            .stderr(out);
        // If the supervisor dies (even by SIGKILL), the kernel sends each daemon SIGTERM: the
        // stage disables its drivers and the light, the others exit. A supervisor that died
        // before the prctl took effect sends nothing: then the child is not started at all.
        let supervisor = std::process::id() as libc::pid_t;
        // SAFETY: prctl and getppid are async-signal-safe and touch only the child's state.
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) == -1 {
                    return Err(std::io::Error::last_os_error());
                }
                if libc::getppid() != supervisor {
                    // No allocation between fork and exec: a plain errno.
                    return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
                }
                Ok(())
            });
        }
        let child = cmd.spawn().with_context(|| format!("starting the {name} daemon"))?;
        Ok(Daemon { name, command, child, log, optional: false })
    }

    fn of(command: DaemonCommand, config: &Path, logs: &Path) -> Result<Daemon> {
        let args: Vec<String> =
            std::iter::once("daemon".to_string()).chain(command.argv()).collect();
        Daemon::start(command.name(), Some(command), config, &args, logs)
    }

    /// `Err(DaemonDied)` with the exit status and the tail of the log if it has exited.
    fn check(&mut self) -> Result<()> {
        if let Some(status) = self.child.try_wait()? {
            let text = std::fs::read_to_string(&self.log).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(12).collect();
            let tail: Vec<&str> = tail.into_iter().rev().collect();
            let dir = self.log.parent().unwrap_or(Path::new("."));
            let disk_full = disk_free(dir).filter(|&free| free < DISK_FULL).map(|free| {
                format!(
                    "\nthe file system of {} is full ({free} bytes free): free space, then \
                     `testbed run --resume` the run",
                    dir.display()
                )
            });
            bail!(DaemonDied {
                name: self.name,
                status: status.to_string(),
                log: self.log.display().to_string(),
                tail: tail.join("\n"),
                disk_full,
            });
        }
        Ok(())
    }

    fn stop(&mut self) {
        if self.child.try_wait().ok().flatten().is_some() {
            return;
        }
        // SAFETY: kill(2) on our own child's pid; at worst the pid is already reaped.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if self.child.try_wait().ok().flatten().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

struct Children(Vec<Daemon>);

/// CPU seconds (user and system, all threads) process `pid` has used so far, from
/// /proc/PID/stat; `None` once it is reaped.
fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (in parentheses, may hold spaces): state is field 3,
    // utime 14 and stime 15.
    let (_, rest) = stat.rsplit_once(')')?;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    // SAFETY: sysconf(3) has no preconditions.
    let per_s = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    (per_s > 0).then(|| ticks / per_s as f64)
}

impl Children {
    /// Each running daemon's name, pid and CPU seconds so far, in start order.
    fn cpu(&self) -> Vec<(&'static str, u32, f64)> {
        let pid = |d: &Daemon| d.child.id();
        self.0.iter().filter_map(|d| Some((d.name, pid(d), cpu_seconds(pid(d))?))).collect()
    }

    fn check(&mut self) -> Result<()> {
        self.0.retain_mut(|d| {
            let gone = if d.optional { d.child.try_wait().ok().flatten() } else { None };
            if let Some(status) = &gone {
                tracing::warn!(
                    "the {} died ({status}; see {}); the run goes on without it",
                    d.name,
                    d.log.display()
                );
            }
            gone.is_none()
        });
        self.0.iter_mut().try_for_each(Daemon::check)
    }

    /// The first daemon that is stopped (SIGSTOP, Ctrl-Z of it alone), if any.
    fn stopped(&self) -> Option<&'static str> {
        self.0.iter().find(|d| process_stopped(d.child.id())).map(|d| d.name)
    }

    /// Start the daemon `name` (which has exited) again, its command changed by `change`, in
    /// its place in the stop order; its old log is kept. The log of the new one is returned.
    fn restart(
        &mut self,
        name: &str,
        config: &Path,
        logs: &Path,
        change: impl FnOnce(DaemonCommand) -> DaemonCommand,
    ) -> Result<PathBuf> {
        let slot = self
            .0
            .iter_mut()
            .find(|d| d.name == name)
            .with_context(|| format!("no {name} daemon to restart"))?;
        let Some(command) = slot.command.clone() else {
            bail!("the {name} daemon is not restarted (a recording with a gap is no recording)");
        };
        *slot = Daemon::of(change(command), config, logs)?;
        Ok(slot.log.clone())
    }
}

/// The seed of a restarted stage daemon's draws: another stream than the one it had, and
/// than any run's (the run seeds of a Monte Carlo are consecutive).
fn rehomed_seed(seed: u64) -> u64 {
    seed.rotate_left(32) ^ 0x5DEE_CE66_D1CE_4E5B
}

/// Whether process `pid` is stopped by a signal (state `T` in /proc/PID/stat).
fn process_stopped(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        // The state follows the command name, which is in parentheses and may hold spaces.
        .and_then(|s| s.rsplit_once(')').map(|(_, rest)| rest.trim_start().starts_with('T')))
        .unwrap_or(false)
}

impl Drop for Children {
    /// Stop in reverse order: the logger (started first) drains last.
    fn drop(&mut self) {
        for d in self.0.iter_mut().rev() {
            d.stop();
        }
    }
}

/// What must hold before a pipeline touches anything: the domain is ours alone, and its
/// shared memory fits.
fn preflight(config: &Config, opts: &PipelineOptions) -> Result<DomainOwner> {
    let owner = DomainOwner::acquire(&opts.domain)?;
    channel::check_shared_memory(config)?;
    Ok(owner)
}

/// A sweep on the rig that moves the light arm has someone to ask (`light_arm`).
fn attended(config: &Config, opts: &PipelineOptions) -> Result<()> {
    use std::io::IsTerminal;
    match opts.stage {
        Backend::Rpi => light_arm::refuse_unattended(config, std::io::stdin().is_terminal()),
        Backend::Sim => Ok(()),
    }
}

pub fn run(config_path: &Path, config: &Config, out: &Path, opts: &PipelineOptions) -> Result<()> {
    if let Some(r) = opts.record.as_ref().filter(|r| r.exists()) {
        bail!("{}: already exists; a recording is never overwritten", r.display());
    }
    attended(config, opts)?;
    let _owner = preflight(config, opts)?;
    let mut dir = RunDir::create(out, config_path)?;
    record_detection(&dir.path.join("config.yaml"), config, &opts.detection)?;
    let progress = Progress::new(monotonic_ns());
    execute(config, &mut dir, opts, progress, false)
}

/// The run directory's config copy says how the run detected: `--mode` and `--map` over the
/// file's `run.mode` and `natural.map` (so the copy reproduces the run, and whatever reads it
/// later sees the natural path's noise).
fn record_detection(copy: &Path, config: &Config, detection: &Detection) -> Result<()> {
    let mut keys = Vec::new();
    if detection.mode() != config.run.mode {
        keys.push(("run.mode", detection.mode().as_str().to_string()));
    }
    if let Detection::Natural(map) = detection {
        if map != Path::new(&config.natural.map) {
            // A JSON string is a YAML double-quoted scalar, escapes and all.
            keys.push(("natural.map", serde_json::to_string(&map.display().to_string())?));
        }
    }
    if !keys.is_empty() {
        testbed_config::edit::set_in_place(copy, &keys)?;
    }
    Ok(())
}

/// `testbed run --resume RUN_DIR`: continue a run whose supervisor died or that failed, from
/// its first incomplete station, appending to its run.csv with the same seeds; `opts` are the
/// original invocation's (see `simulate::resume`), the config the run's own copy.
pub fn resume(config: &Config, dir: &Path, opts: &PipelineOptions) -> Result<()> {
    if opts.record.is_some() {
        bail!(
            "{}: the run recorded its frames (--record); a recording cannot be continued, so \
             neither can the run: start a new one",
            dir.display()
        );
    }
    if opts.view.as_ref().is_some_and(|v| v.record_mcap) {
        bail!(
            "{}: the run recorded run.mcap (--record-mcap); a recording cannot be continued, \
             so neither can the run: start a new one (or resume without --record-mcap)",
            dir.display()
        );
    }
    attended(config, opts)?;
    let _owner = preflight(config, opts)?;
    // Everything that could refuse the resume is read first: a refused resume writes nothing.
    RunDir::check_resumable(dir)?;
    let csv = dir.join("run.csv");
    let rows = match csv.exists() {
        true => {
            // A run stopped before its first row (or before its logger wrote the header)
            // resumes from its start.
            testbed_analysis::read::read_run_csv(&csv).map(|d| d.rows).or_else(|e| match e {
                testbed_analysis::read::ReadError::NoRows { .. }
                | testbed_analysis::read::ReadError::Empty { .. } => Ok(vec![]),
                e => Err(e),
            })?
        }
        false => vec![],
    };
    let (mut progress, notes) =
        Progress::for_resume(dir, &rows, config.run.frames_per_station, monotonic_ns())?;
    progress.interrupted_by = RunDir::failed_because(dir);
    let mut dir = RunDir::reopen(dir)?;
    let done = stations(config).iter().filter(|s| progress.is_done(s.index)).count();
    println!(
        "resuming {}: {done} of {} stations done, {} rows in run.csv",
        dir.path.display(),
        stations(config).len(),
        rows.len()
    );
    notes.into_iter().for_each(|n| dir.note(n));
    dir.note(format!("resumed after {done} stations, {} rows", rows.len()));
    execute(config, &mut dir, opts, progress, true)
}

/// Sweep (continuing `progress`), check the rows, summarize; the manifest records the end.
fn execute(
    config: &Config,
    dir: &mut RunDir,
    opts: &PipelineOptions,
    progress: Progress,
    resumed: bool,
) -> Result<()> {
    let result = sweep(config, dir, opts, progress, resumed).and_then(|swept| {
        for (station, frames) in &swept.retaken {
            dir.note(format!(
                "station {station}: {frames} frames were dropped before they were estimated \
                 (the detector was behind) and taken again"
            ));
        }
        swept.restarts.into_iter().for_each(|n| dir.note(n));
        dir.record_cpu(&swept.cpu.seconds);
        summarize(config, dir, &swept.progress, opts, &swept.cpu.to_markdown())
    });
    if let Err(e) = &result {
        dir.fail(format!("{e:#}"));
    }
    // A manifest that cannot be written (a full disk) must not hide why the run stopped.
    match (result, dir.finish()) {
        (Err(e), Err(m)) => {
            Err(anyhow::anyhow!("{e:#}\n(and the manifest could not be updated: {m:#})"))
        }
        (result, finished) => result.and(finished),
    }
}

/// Check run.csv against every estimate the supervisor received, then the summary and the
/// figures.
fn summarize(
    config: &Config,
    dir: &mut RunDir,
    progress: &Progress,
    opts: &PipelineOptions,
    extra: &str,
) -> Result<()> {
    // The summary's assumed face-on noise follows the mode the run used (`--mode` wins).
    let mut ran = config.clone();
    ran.run.mode = opts.detection.mode();
    let config = &ran;
    let csv = dir.path.join("run.csv");
    let data = testbed_analysis::read::read_run_csv(&csv)?;
    for note in progress::check_rows(&data.rows, progress)? {
        dir.note(note);
    }
    let truth = crate::stage_cmd::truth_model(config)?;
    let (rows, summary) =
        testbed_analysis::report::summarize_run(&csv, &data, config, Some(truth))?;
    if let Some(rec) = &opts.record {
        // One estimate per frame: the recording must have every frame.
        let index = testbed_pipeline::frames_dir::read_index(
            rec,
            config.camera.width_px,
            config.camera.height_px,
        )?;
        let recorded: std::collections::BTreeSet<u64> = index.iter().map(|r| r.seq).collect();
        let unrecorded = rows.iter().filter(|r| !recorded.contains(&r.frame_seq)).count();
        if unrecorded > 0 {
            bail!(
                "{}: {unrecorded} of the {} estimated frames were not recorded (see \
                 logs/record.log)",
                rec.display(),
                rows.len()
            );
        }
    }
    let md = testbed_analysis::report::write_run_report(
        &dir.path,
        &opts.title(config),
        &rows,
        &summary,
        config.face_on_sigma_px(),
        extra,
    )?;
    println!("{md}\nwrote {}", dir.path.display());
    Ok(())
}

/// The supervisor's own ports on a launched pipeline: its WaitSet, the command clients and
/// its estimates receiver.
struct Ports {
    runner: Runner,
    stage: CommandClient<StageCommand>,
    capture: CommandClient<CaptureCommand>,
    estimates: Receiver<PoseEstimate>,
}

/// A launched pipeline: the services the supervisor created (kept open for its lifetime),
/// its ports and the children, and what "every port is connected" means for it.
struct Launched {
    services: Services,
    ports: Ports,
    children: Children,
    expect: Expect,
}

struct Services {
    frames: channel::Frames,
    observations: channel::Observations,
    estimates: channel::Estimates,
    _stage_state: channel::StageStates,
    stage: channel::StageCommands,
    capture: channel::CaptureCommands,
}

/// The ports a ready pipeline has beyond the supervisor's own.
struct Expect {
    /// Capture and detect on frames (not when the direct simulator replaces both).
    frames: bool,
    frame_subscribers: usize,
    estimate_subscribers: usize,
}

impl Services {
    /// What is not connected yet, empty when every daemon's port is: detect and capture on
    /// frames, estimate on observations, the supervisor, detect and the logger (if any) on
    /// estimates, one server per command service. Connections raise no event: callers look
    /// every 20 ms.
    fn unconnected(&self, e: &Expect) -> Result<Vec<String>> {
        // Only live processes' ports: a dead owner's would stand in for a daemon starting.
        let alive = channel::Alive::now()?;
        let frames = |n: usize| e.frames.then_some(n);
        // What, how many (None: not expected in this pipeline), how many wanted, at least.
        let ports = [
            ("frame publishers", frames(self.frames.live_publishers(&alive)), 1, false),
            (
                "frame subscribers",
                frames(self.frames.live_subscribers(&alive)),
                e.frame_subscribers,
                true,
            ),
            ("observation publishers", Some(self.observations.live_publishers(&alive)), 1, false),
            ("observation subscribers", Some(self.observations.live_subscribers(&alive)), 1, true),
            ("estimate publishers", Some(self.estimates.live_publishers(&alive)), 1, false),
            (
                "estimate subscribers",
                Some(self.estimates.live_subscribers(&alive)),
                e.estimate_subscribers,
                true,
            ),
            ("stage servers", Some(self.stage.live_servers(&alive)), 1, false),
            ("capture servers", Some(self.capture.live_servers(&alive)), 1, false),
        ];
        Ok(ports
            .into_iter()
            .filter_map(|(what, n, want, at_least)| {
                let n = n?;
                let ok = if at_least { n >= want } else { n == want };
                (!ok).then(|| {
                    format!("{what}: {n}, want {}{want}", if at_least { ">= " } else { "" })
                })
            })
            .collect())
    }
}

impl Ports {
    /// Wait until `step` returns a value, sleeping in the WaitSet between events and ticks,
    /// watching the children; fail at `deadline` or on SIGINT or SIGTERM, naming `what`.
    /// Every estimate that arrives meanwhile is counted in `progress` first, so no wait
    /// leaves the lossless estimates undrained.
    fn wait_for<T>(
        &self,
        children: &mut Children,
        progress: &mut Progress,
        what: &str,
        deadline: Instant,
        mut step: impl FnMut(&Ports, &mut Progress, bool) -> Result<Option<T>>,
    ) -> Result<T> {
        let ws = &self.runner.waitset;
        let _estimates = ws.attach_notification(&self.estimates.listener)?;
        let _stage = ws.attach_notification(&self.stage.listener)?;
        let _capture = ws.attach_notification(&self.capture.listener)?;
        let mut deadline = deadline;
        let mut last_check = Instant::now();
        let mut reported_stop = None;
        loop {
            self.drain(progress)?;
            if let Some(v) = step(self, progress, reported_stop.is_some())? {
                return Ok(v);
            }
            children.check()?;
            if last_check.elapsed() >= CHILD_CHECK {
                last_check = Instant::now();
                self.clean_up_dead_peers();
            }
            let stopped = children.stopped();
            if stopped != reported_stop {
                match stopped {
                    Some(name) => tracing::warn!(
                        "the {name} daemon is stopped (SIGSTOP): waiting for it to continue"
                    ),
                    None => tracing::info!("every daemon runs again"),
                }
                reported_stop = stopped;
            }
            let now = Instant::now();
            if deadline::expired(now, deadline) {
                bail!("{what}: timed out");
            }
            let nap = deadline::next_wake(now, deadline, CHILD_CHECK);
            let woke = self.runner.wait(nap, |_| Ok(()))?;
            deadline = deadline::after_nap(deadline, nap, now.elapsed(), stopped.is_some());
            if woke == Woke::Stop {
                bail!("interrupted (SIGINT or SIGTERM) while {what}: the stage is disabled and the daemons stopped");
            }
        }
    }

    /// Count every estimate waiting for us.
    fn drain(&self, progress: &mut Progress) -> Result<()> {
        self.estimates.take_wakeups()?;
        while let Some(e) = self.estimates.receive()? {
            progress.receive(e.payload());
        }
        Ok(())
    }

    /// Reclaim what processes that died left in the domain's services (an attached tool
    /// killed mid-run, a daemon that died): their ports are removed, so no publisher waits on
    /// a dead subscriber, and listeners of their notifiers get `NOTIFIER_DEAD`. Returns how
    /// many dead processes it could not clean up (another process is cleaning them, or they
    /// are not ours to clean).
    fn clean_up_dead_peers(&self) -> u64 {
        let state = self.runner.node().try_cleanup_dead_nodes();
        if state.cleanups > 0 {
            tracing::warn!(
                "cleaned up {} dead process(es) attached to the pipeline",
                state.cleanups
            );
        }
        state.failed_cleanups
    }

    fn call_stage(
        &self,
        children: &mut Children,
        progress: &mut Progress,
        cmd: StageCommand,
        deadline: Instant,
    ) -> Result<Reply> {
        let pending = self.stage.send(cmd)?;
        let what = format!("waiting for the stage daemon's reply to command {}", cmd.kind);
        self.wait_for(children, progress, &what, deadline, |p, _, _| p.stage.try_reply(&pending))
    }
}

/// SIGINT, SIGTERM and SIGHUP held (blocked in this thread) while the supervisor creates
/// shared memory: its services and ports, and its side of each connection as the daemons come
/// up. iceoryx2 zeroes every new segment under `SignalHandler::call_and_fetch`, which first
/// clears the signal its handler recorded: a Ctrl-C then was forgotten and the run went on.
/// Held, a signal waits in the kernel until [`HeldSignals::take`] or the drop delivers it.
struct HeldSignals {
    set: libc::sigset_t,
    before: libc::sigset_t,
}

impl HeldSignals {
    fn new() -> Self {
        // SAFETY: sigset_t is plain data; the calls only read and write the two sets.
        unsafe {
            let mut set: libc::sigset_t = std::mem::zeroed();
            libc::sigemptyset(&mut set);
            for s in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
                libc::sigaddset(&mut set, s);
            }
            let mut before: libc::sigset_t = std::mem::zeroed();
            libc::pthread_sigmask(libc::SIG_BLOCK, &set, &mut before);
            HeldSignals { set, before }
        }
    }

    /// Whether one of them has arrived (taken from the kernel: the caller stops).
    fn take(&self) -> bool {
        let now = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: waits for none of the held signals longer than zero; no siginfo asked.
        unsafe { libc::sigtimedwait(&self.set, std::ptr::null_mut(), &now) > 0 }
    }
}

impl Drop for HeldSignals {
    fn drop(&mut self) {
        // SAFETY: restores the mask `new` read.
        unsafe {
            libc::pthread_sigmask(libc::SIG_SETMASK, &self.before, std::ptr::null_mut());
        }
    }
}

/// Create the services, start the daemons (and a logger writing `log_csv`, if given) and wait
/// until every port is connected.
fn launch(
    config: &Config,
    opts: &PipelineOptions,
    config_copy: &Path,
    logs: &Path,
    logger: Option<LoggerArgs>,
    resume: Option<PathBuf>,
) -> Result<Launched> {
    let d = &opts.domain;
    let held = HeldSignals::new();
    let runner = Runner::new(channel::node("supervisor")?)?;
    let node = runner.node();
    // A previous owner of the domain that died left its services: reclaim them first.
    let cleaned = node.try_cleanup_dead_nodes();
    if cleaned.cleanups > 0 {
        tracing::info!(
            "reclaimed what {} dead process(es) left in shared memory",
            cleaned.cleanups
        );
    }
    // The supervisor creates every service first, with the settings it owns.
    let services = Services {
        frames: channel::frames(node, config, d)?,
        observations: channel::observations(node, config, d)?,
        estimates: channel::estimates(node, config, d)?,
        _stage_state: channel::stage_state(node, config, d)?,
        stage: channel::stage_commands(node, d)?,
        capture: channel::capture_commands(node, d)?,
    };
    let ports = Ports {
        stage: services.stage.client()?,
        capture: services.capture.client()?,
        estimates: services.estimates.receiver()?,
        runner,
    };
    let frames = matches!(opts.input, Input::Frames { .. });
    let expect = Expect {
        frames,
        // A recording view must be connected before the first frame; a live one may come and
        // go (its end does not end the run).
        frame_subscribers: 1
            + opts.record.is_some() as usize
            + opts.view.as_ref().is_some_and(|v| v.record_mcap) as usize,
        // The supervisor, the detect daemon (its priors) and the logger, those there are.
        estimate_subscribers: 1 + frames as usize + logger.is_some() as usize,
    };

    // Delivered now to iceoryx2's handler (its first segment installed it), and seen by the
    // first wait; the daemons start with no signal held.
    drop(held);
    let mut children = Children(vec![]);
    if let Some(dir) = &opts.record {
        let record = RecordArgs { domain: d.clone(), out: dir.clone() };
        let args: Vec<String> =
            std::iter::once("record".to_string()).chain(to_argv(&record)).collect();
        children.0.push(Daemon::start("record", None, config_copy, &args, logs)?);
    }
    if let Some(view) = &opts.view {
        let run_dir = logs.parent().unwrap_or(Path::new("."));
        let args: Vec<String> =
            std::iter::once("view".to_string()).chain(to_argv(&view.args(d, run_dir))).collect();
        let mut daemon = Daemon::start("view", None, config_copy, &args, logs)?;
        // Only a recording must be whole: a view alone may go without failing the run.
        daemon.optional = !view.record_mcap;
        children.0.push(daemon);
    }
    for daemon in opts.daemons(logger, resume) {
        children.0.push(Daemon::of(daemon, config_copy, logs)?);
    }
    let mut launched = Launched { services, ports, children, expect };
    let started = Instant::now();
    launched.await_ready(logs, &mut Progress::default())?;
    tracing::info!("pipeline ready on domain {d} after {:.1} s", started.elapsed().as_secs_f64());
    Ok(launched)
}

impl Launched {
    /// Wait until every port is connected (counting any estimate that arrives meanwhile).
    fn await_ready(&mut self, logs: &Path, progress: &mut Progress) -> Result<()> {
        let deadline = Instant::now() + READY_TIMEOUT;
        let (mut last_clean, mut not_cleaned) = (Instant::now(), 0);
        let interrupted = || anyhow::anyhow!("interrupted (SIGINT or SIGTERM) while starting");
        // Held while the daemons connect: each connection is a new segment on our side.
        let held = HeldSignals::new();
        if testbed_pipeline::runner::termination_requested(self.ports.runner.node()) {
            return Err(interrupted());
        }
        loop {
            if held.take() {
                return Err(interrupted());
            }
            let unconnected = self.services.unconnected(&self.expect)?;
            if unconnected.is_empty() {
                return Ok(());
            }
            self.children.check()?;
            self.ports.drain(progress)?;
            // Dead processes' ports are not counted, but they hold their places in the
            // services until reclaimed, and a reclaim may find its node still being cleaned
            // by another process: look again.
            if last_clean.elapsed() >= CHILD_CHECK {
                last_clean = Instant::now();
                not_cleaned = self.ports.clean_up_dead_peers();
            }
            if deadline::expired(Instant::now(), deadline) {
                bail!(
                    "the daemons did not connect within {READY_TIMEOUT:?} ({}; dead processes \
                     not cleaned up: {not_cleaned}); see {}",
                    unconnected.join(", "),
                    logs.display()
                );
            }
            if !testbed_pipeline::runner::sleep(self.ports.runner.node(), Duration::from_millis(20))
            {
                return Err(interrupted());
            }
        }
    }
}

fn home(
    ports: &Ports,
    children: &mut Children,
    progress: &mut Progress,
    logs: &Path,
) -> Result<()> {
    let cmd = StageCommand { kind: STAGE_HOME, ..Default::default() };
    let r = ports.call_stage(children, progress, cmd, Instant::now() + HOME_TIMEOUT)?;
    if r.code != REPLY_OK {
        bail!(
            "homing failed ({}); see {}",
            reply_meaning(r.code),
            logs.join("stage.log").display()
        );
    }
    Ok(())
}

/// `testbed up`: the pipeline without a sweep, until Ctrl-C or SIGTERM. The stage is homed;
/// tools attach by domain (`testbed log --domain D --out FILE.csv`).
pub fn up(config_path: &Path, config: &Config, logs: &Path, opts: &PipelineOptions) -> Result<()> {
    if logs.exists() {
        bail!("{}: already exists; choose another --logs", logs.display());
    }
    let _owner = preflight(config, opts)?;
    std::fs::create_dir_all(logs).with_context(|| format!("creating {}", logs.display()))?;
    let config_copy = logs.join("config.yaml");
    std::fs::copy(config_path, &config_copy)
        .with_context(|| format!("copying {}", config_path.display()))?;
    let Launched { ports, mut children, .. } =
        launch(config, opts, &config_copy, logs, None, None)?;
    // Estimates are not ours to keep here: they are drained (so the pipeline never waits on
    // us) into a tally nobody reads.
    let mut progress = Progress::default();
    home(&ports, &mut children, &mut progress, logs)?;
    println!(
        "pipeline up on domain {} (logs in {}); attach a logger with `testbed log --domain {} \
         --out FILE.csv`; Ctrl-C stops it",
        opts.domain,
        logs.display(),
        opts.domain
    );
    let _tick = ports.runner.waitset.attach_interval(CHILD_CHECK)?;
    let result = loop {
        if let Err(e) = children.check() {
            break Err(e);
        }
        ports.clean_up_dead_peers();
        if let Err(e) = ports.drain(&mut progress) {
            break Err(e);
        }
        match ports.runner.wait(Duration::MAX, |_| Ok(())) {
            Ok(Woke::Handled) => {}
            Ok(Woke::Stop) => break Ok(()),
            Err(e) => break Err(e),
        }
    };
    // Drivers off and light off before the children go (the signal has arrived, so the reply
    // cannot be awaited; the stage daemon disables itself on SIGTERM as well).
    let _ = ports.stage.send(StageCommand { kind: STAGE_DISABLE, ..Default::default() });
    drop(children);
    result
}

/// What a sweep did: its progress (every estimate counted per attempt), the frames it took
/// again per station (dropped before they were estimated), and its restarts, for the manifest.
struct Swept {
    progress: Progress,
    retaken: Vec<(u32, u32)>,
    restarts: Vec<String>,
    cpu: DaemonCpu,
}

/// What the daemons of one invocation's sweep cost: each one's CPU seconds from the pipeline
/// ready to the end of the sweep (a restarted daemon's from its restart), and the frames the
/// invocation requested.
#[derive(Debug, Default)]
pub struct DaemonCpu {
    pub seconds: Vec<(&'static str, f64)>,
    pub frames: u64,
}

impl DaemonCpu {
    /// From each daemon's CPU seconds at the start and at the end (a daemon restarted since
    /// the start, another process, from its start).
    fn between(
        start: &[(&'static str, u32, f64)],
        end: &[(&'static str, u32, f64)],
        frames: u64,
    ) -> Self {
        let at_start = |pid| start.iter().find(|(_, p, _)| *p == pid).map_or(0.0, |(_, _, s)| *s);
        let seconds = end.iter().map(|&(name, pid, s)| (name, s - at_start(pid))).collect();
        DaemonCpu { seconds, frames }
    }

    /// A line of markdown per daemon: CPU in all and per frame.
    fn to_markdown(&self) -> String {
        if self.seconds.is_empty() || self.frames == 0 {
            return String::new();
        }
        let mut md = format!(
            "\n| CPU over this invocation's {} frames | seconds | per frame (ms) |\n|---|---|---|\n",
            self.frames
        );
        for (name, s) in &self.seconds {
            md += &format!("| {name} | {s:.2} | {:.2} |\n", s * 1e3 / self.frames as f64);
        }
        md
    }
}

/// A running sweep: the launched pipeline and the run's bookkeeping.
struct Sweep<'a> {
    config: &'a Config,
    opts: &'a PipelineOptions,
    dir: &'a Path,
    logs: PathBuf,
    pipeline: Launched,
    progress: Progress,
    retaken: Vec<(u32, u32)>,
    restarts: Vec<String>,
    /// The stage daemon was restarted and has not been homed since.
    unhomed: bool,
    /// The light arm as the operator last set it in this invocation (the rig only).
    arm: Option<Light>,
    bar: ProgressBar,
}

/// Launch (continuing `progress`: a resumed run appends and the estimator goes on from its
/// checkpoint), sweep the stations not yet done, stop.
fn sweep(
    config: &Config,
    dir: &RunDir,
    opts: &PipelineOptions,
    progress: Progress,
    resumed: bool,
) -> Result<Swept> {
    let logs = dir.path.join("logs");
    std::fs::create_dir_all(&logs)?;
    let logger = LoggerArgs {
        domain: opts.domain.clone(),
        out: dir.path.join("run.csv"),
        append: resumed,
        t0_ns: Some(progress.t0_ns),
    };
    let resume = match (&progress.checkpoint, resumed) {
        (Some(c), true) => Some(write_checkpoint(&logs, c)?),
        _ => None,
    };
    let pipeline =
        launch(config, opts, &dir.path.join("config.yaml"), &logs, Some(logger), resume)?;
    let schedule = stations(config);
    let n = config.run.frames_per_station;
    let bar = ProgressBar::new(schedule.len() as u64 * n as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let done = schedule.iter().filter(|s| progress.is_done(s.index)).count();
    bar.inc(done as u64 * n as u64);
    let first_seq = progress.next_seq;
    // What starting cost (the relief's bake, the map's load) is not the sweep's.
    let started_cpu = pipeline.children.cpu();
    let mut s = Sweep {
        config,
        opts,
        dir: &dir.path,
        logs,
        pipeline,
        progress,
        retaken: vec![],
        restarts: vec![],
        unhomed: false,
        arm: None,
        bar,
    };
    let outcome = s.stations(&schedule);
    s.bar.finish_and_clear();
    // Whatever happened: drivers off, light off, then the children stop (logger last).
    let Launched { ports, mut children, services, .. } = s.pipeline;
    let disable = StageCommand { kind: STAGE_DISABLE, ..Default::default() };
    let by = Instant::now() + Duration::from_secs(5);
    let _ = ports.call_stage(&mut children, &mut s.progress, disable, by);
    let cpu = DaemonCpu::between(&started_cpu, &children.cpu(), s.progress.next_seq - first_seq);
    drop(children);
    // Estimates still in our buffer count too (the logger has them as well).
    ports.drain(&mut s.progress)?;
    drop(services);
    // What a logger that died took with it, from our copy (every logger is gone now).
    match write_missing_rows(config, &dir.path.join("run.csv"), &s.progress) {
        Ok(0) => {}
        Ok(n) => s.restarts.push(format!(
            "{n} rows a dead logger took with it were written from the supervisor's copy of \
             their estimates (at the end of run.csv)"
        )),
        Err(e) if outcome.is_ok() => return Err(e),
        Err(e) => tracing::error!("{e:#}"),
    }
    s.progress.save(&dir.path)?;
    outcome?;
    Ok(Swept { progress: s.progress, retaken: s.retaken, restarts: s.restarts, cpu })
}

/// Append the rows of every estimate this invocation received that run.csv lacks (a logger
/// killed with rows in its buffer), with the logger's own row function; returns how many.
fn write_missing_rows(config: &Config, csv: &Path, progress: &Progress) -> Result<usize> {
    let rows = match testbed_analysis::read::read_run_csv(csv) {
        Ok(data) => data.rows,
        Err(testbed_analysis::read::ReadError::NoRows { .. }) => vec![],
        Err(e) => return Err(e.into()),
    };
    let missing = progress.rows_missing(&rows);
    if missing.is_empty() {
        return Ok(0);
    }
    let (mut writer, _) = RunWriter::append(csv)?;
    for e in &missing {
        writer.write(&testbed_pipeline::logger::row(config, e, progress.t0_ns))?;
    }
    Ok(missing.len())
}

/// The estimator's restart point, where the estimate daemon reads it.
fn write_checkpoint(logs: &Path, c: &Checkpoint) -> Result<PathBuf> {
    let path = logs.join("estimate.checkpoint.json");
    c.write(&path)?;
    Ok(path)
}

impl Sweep<'_> {
    /// Home, then every station not done yet; a daemon that dies is restarted (at most
    /// `run.max_restarts` times in all) and its station redone as the next attempt. A daemon
    /// that dies while another is being restarted is handled the same way.
    fn stations(&mut self, schedule: &[Station]) -> Result<()> {
        let p = &mut self.pipeline;
        home(&p.ports, &mut p.children, &mut self.progress, &self.logs)?;
        let todo: Vec<&Station> =
            schedule.iter().filter(|s| !self.progress.is_done(s.index)).collect();
        for st in todo {
            // The daemon to start again before the next attempt, and why.
            let mut dead: Option<(&'static str, String)> = None;
            loop {
                let attempt = self.progress.begin(st.index);
                self.progress.save(self.dir)?;
                let result = match dead.take() {
                    Some((name, why)) => self.restart(st.index, attempt, name, &why),
                    None => Ok(()),
                }
                .and_then(|()| self.home_if_needed())
                .and_then(|()| self.set_arm(st))
                .and_then(|()| self.station(st, attempt));
                let error = match result {
                    Ok(()) => {
                        self.progress.end(st.index, attempt, Outcome::Complete);
                        self.progress.save(self.dir)?;
                        break;
                    }
                    Err(e) => e,
                };
                let Some(died) = error.downcast_ref::<DaemonDied>() else {
                    let why = format!("the run failed: {error:#}");
                    self.progress.end(st.index, attempt, Outcome::Abandoned(why));
                    self.progress.save(self.dir)?;
                    return Err(error);
                };
                let name = died.name;
                let why = format!("the {name} daemon died ({})", died.status);
                self.progress.end(st.index, attempt, Outcome::Abandoned(why.clone()));
                // On a full disk neither a restart nor the progress file can help: say why
                // the daemon died first.
                let unsaved = self.progress.save(self.dir).err();
                if died.disk_full.is_some() || unsaved.is_some() {
                    let why = match unsaved {
                        Some(e) => format!("{e:#}"),
                        None => "the disk is full".into(),
                    };
                    return Err(error.context(format!(
                        "station {} attempt {attempt}: not restarted: {why}",
                        st.index
                    )));
                }
                if self.progress.restarts >= self.config.run.max_restarts {
                    return Err(error.context(format!(
                        "station {} attempt {attempt}: no restarts left (run.max_restarts = {})",
                        st.index, self.config.run.max_restarts
                    )));
                }
                tracing::warn!("station {} attempt {attempt}: {why}; restarting it", st.index);
                dead = Some((name, why));
            }
        }
        Ok(())
    }

    /// Start the daemon `name` again (before `attempt` at `station`, noting it for the
    /// manifest) and wait until the pipeline is connected: the logger appends; the estimator
    /// goes on from the last estimate received (or starts afresh if there was none); a
    /// restarted stage must be homed again before it moves.
    fn restart(&mut self, station: u32, attempt: u32, name: &'static str, why: &str) -> Result<()> {
        self.progress.restarts += 1;
        let p = &mut self.pipeline;
        // The dead daemon's ports go first, or its replacement would find them taken.
        p.ports.clean_up_dead_peers();
        let checkpoint = match (&self.progress.checkpoint, name) {
            (Some(c), "estimate") => Some(write_checkpoint(&self.logs, c)?),
            _ => None,
        };
        let config_copy = self.dir.join("config.yaml");
        let log = p.children.restart(name, &config_copy, &self.logs, |command| match command {
            DaemonCommand::Logger(a) => DaemonCommand::Logger(LoggerArgs { append: true, ..a }),
            DaemonCommand::Estimate(a) => {
                DaemonCommand::Estimate(EstimateArgs { resume: checkpoint, ..a })
            }
            // A restarted stage homes anew: on a rig its switch draws again.
            DaemonCommand::Stage(a) => {
                DaemonCommand::Stage(StageArgs { seed: rehomed_seed(a.seed), ..a })
            }
            other => other,
        })?;
        self.restarts.push(format!(
            "station {station}: {why}; restarted (log {}) and the station redone as attempt \
             {attempt}",
            log.display()
        ));
        self.unhomed |= name == "stage";
        p.await_ready(&self.logs, &mut self.progress)?;
        Ok(())
    }

    /// Home a restarted stage (its step counts died with it).
    fn home_if_needed(&mut self) -> Result<()> {
        if self.unhomed {
            let p = &mut self.pipeline;
            home(&p.ports, &mut p.children, &mut self.progress, &self.logs)?;
            self.unhomed = false;
        }
        Ok(())
    }

    /// On the rig, before a station under another arm setting: park the stage at the home
    /// end with the light off and wait for the operator to set the arm (see `light_arm`).
    fn set_arm(&mut self, st: &Station) -> Result<()> {
        let settings = light_arm::settings(self.config);
        if self.opts.stage != Backend::Rpi
            || !light_arm::operator_needed(self.arm.as_ref(), &st.light, settings)
        {
            return Ok(());
        }
        let c = self.config;
        let park = StageCommand {
            kind: STAGE_GOTO,
            station: STATION_PARKED,
            rail_m: 0.0,
            turntable_rad: st.turntable_rad,
            light_level: 0.0,
            light_arm_rad: st.light.arm_rad,
            light_elevation_rad: st.light.elevation_rad,
        };
        // From wherever the carriage is: at most the whole travel.
        let worst = move_time(c, (c.stage.rail.travel, 0.0), (0.0, st.turntable_rad));
        let by = deadline::stage_move(Instant::now(), worst, self.opts.time_scale, STATION_SLACK);
        let Launched { ports, children, .. } = &mut self.pipeline;
        let r = ports.call_stage(children, &mut self.progress, park, by)?;
        if r.code != REPLY_OK {
            bail!("parking for the light arm: the stage refused ({})", reply_meaning(r.code));
        }
        self.bar.suspend(|| {
            light_arm::ask(
                &st.light,
                st.index,
                &mut std::io::stdin().lock(),
                &mut std::io::stdout(),
            )
        })?;
        self.arm = Some(st.light);
        Ok(())
    }

    /// One attempt at a station: move there, take the frames, wait for every estimate (taking
    /// again frames a late detector dropped).
    fn station(&mut self, st: &Station, attempt: u32) -> Result<()> {
        let (config, logs) = (self.config, &self.logs);
        let n = config.run.frames_per_station;
        let Launched { ports, children, .. } = &mut self.pipeline;
        let progress = &mut self.progress;
        let cmd = StageCommand {
            kind: STAGE_GOTO,
            station: st.index,
            rail_m: st.rail_m,
            turntable_rad: st.turntable_rad,
            light_level: st.light.level,
            light_arm_rad: st.light.arm_rad,
            light_elevation_rad: st.light.elevation_rad,
        };
        let by =
            deadline::stage_move(Instant::now(), st.move_s, self.opts.time_scale, STATION_SLACK);
        let r = ports.call_stage(children, progress, cmd, by)?;
        if r.code != REPLY_OK {
            bail!(
                "station {}: the stage refused the move ({}); see {}",
                st.index,
                reply_meaning(r.code),
                logs.join("stage.log").display()
            );
        }
        let mut requested: Vec<u64> = Vec::new();
        let capture = |progress: &mut Progress, requested: &mut Vec<u64>, frames: u32| {
            let first_seq = progress.take_seqs(frames);
            requested.extend(first_seq..first_seq + frames as u64);
            CaptureCommand { station: st.index, frames, attempt, first_seq }
        };
        let mut pending = Some(ports.capture.send(capture(progress, &mut requested, n))?);
        let mut capture_done: Option<Instant> = None;
        let mut last_change = Instant::now();
        let mut taken_again: std::collections::BTreeSet<u64> = Default::default();
        let mut owed = 0u32;
        let mut rounds = 0;
        let by = deadline::station(
            Instant::now(),
            n * (1 + MAX_RETAKES),
            config.run.frame_interval_s,
            STATION_SLACK,
        );
        let what = format!("station {} attempt {attempt}: waiting for {n} estimates", st.index);
        let (bar, retaken) = (&self.bar, &mut self.retaken);
        let mut shown = 0;
        let waited = ports.wait_for(children, progress, &what, by, |p, progress, paused| {
            let got = progress.received(st.index, attempt) as u32;
            if got > shown || paused {
                last_change = Instant::now();
            }
            if got > shown {
                bar.inc((got - shown) as u64);
                shown = got;
                if let Some(e) = &progress.checkpoint {
                    let err = nalgebra::Vector3::from(e.p) - nalgebra::Vector3::from(e.stage_p);
                    bar.set_message(format!(
                        "station {} at {:.2} m (attempt {attempt}), position error {:.3} mm",
                        st.index,
                        st.standoff_m,
                        err.norm() * 1e3
                    ));
                }
            }
            let reply = pending.as_ref().map(|q| p.capture.try_reply(q)).transpose()?;
            if let Some(r) = reply.flatten() {
                if r.code != REPLY_OK {
                    bail!(CaptureFailed(r.code));
                }
                pending = None;
                capture_done = Some(Instant::now());
            }
            if got >= n {
                return Ok(Some(()));
            }
            // Frames a late detector dropped (the frames channel keeps the newest) are never
            // estimated: take exactly those again, as many as were dropped.
            let estimated = progress.estimated_seqs(st.index, attempt);
            let settled =
                deadline::settled(capture_done, last_change, paused, Instant::now(), RETAKE_AFTER);
            let lost: Vec<u64> = deadline::dropped(&requested, &estimated, settled)
                .into_iter()
                .filter(|s| !taken_again.contains(s))
                .collect();
            if !lost.is_empty() {
                let more = lost.len() as u32;
                taken_again.extend(lost);
                rounds += 1;
                if rounds > MAX_RETAKES {
                    bail!(
                        "frames were dropped {MAX_RETAKES} times: the detector cannot keep up \
                         with a frame every {} s",
                        config.run.frame_interval_s
                    );
                }
                tracing::warn!(
                    "station {}: {more} frames were not estimated (dropped while the detector \
                     was behind); taking {more} more",
                    st.index
                );
                retaken.push((st.index, more));
                owed += more;
            }
            // Frames owed go out once capture has replied to the last request.
            if owed > 0 && pending.is_none() {
                pending = Some(p.capture.send(capture(progress, &mut requested, owed))?);
                capture_done = None;
                owed = 0;
            }
            Ok(None)
        });
        waited.or_else(|e| match e.downcast_ref::<CaptureFailed>() {
            // A source that cannot go on exits right after its reply: report that (with its
            // log's tail) rather than the bare code.
            Some(CaptureFailed(code)) => {
                std::thread::sleep(Duration::from_millis(300));
                children.check()?;
                let log = logs.join("capture.log");
                // The cause, from the log's last error line: not only where to look.
                let cause = std::fs::read_to_string(&log)
                    .ok()
                    .and_then(|t| {
                        t.lines()
                            .rev()
                            .find(|l| l.contains("ERROR"))
                            .map(|l| l.split_once("ERROR").map_or(l, |(_, m)| m).trim().to_string())
                    })
                    .map_or(String::new(), |c| format!(": {c}"));
                bail!(
                    "station {}: capture failed ({}){cause}; see {}",
                    st.index,
                    reply_meaning(*code),
                    log.display()
                )
            }
            None => Err(e.context(format!(
                "station {}: {} of {n} estimates",
                st.index,
                progress.received(st.index, attempt)
            ))),
        })
    }
}

/// A capture request replied with a failure code.
#[derive(Debug, thiserror::Error)]
#[error("capture replied {0}")]
struct CaptureFailed(u32);

#[cfg(test)]
mod tests {
    use super::deadline::*;
    use std::time::{Duration, Instant};

    #[test]
    fn a_deadline_is_still_in_time_and_one_nanosecond_later_is_not() {
        let t0 = Instant::now();
        let d = station(t0, 20, 0.1, Duration::from_secs(30));
        assert_eq!(d - t0, Duration::from_secs(32));
        assert!(!expired(d, d));
        assert!(expired(d + Duration::from_nanos(1), d));
    }

    #[test]
    fn a_scaled_move_gets_its_scaled_time_and_the_slack() {
        let t0 = Instant::now();
        assert_eq!(
            stage_move(t0, 10.0, 0.05, Duration::from_secs(30)) - t0,
            Duration::from_millis(30_500)
        );
        assert_eq!(stage_move(t0, 10.0, 0.0, Duration::ZERO), t0);
    }

    #[test]
    fn dropped_frames_are_those_a_later_frame_overtook_and_the_rest_once_settled() {
        let requested: Vec<u64> = (10..22).collect();
        // Frames 10..14 estimated, 15..17 dropped while detect was paused, 18..21 in the
        // frames channel's four buffers: only 15..17 are known lost once 18 comes.
        let seen = |s: &[u64]| s.iter().copied().collect::<std::collections::BTreeSet<u64>>();
        assert!(dropped(&requested, &seen(&[10, 11, 12, 13, 14]), false).is_empty());
        assert_eq!(dropped(&requested, &seen(&[10, 11, 12, 13, 14, 18]), false), [15, 16, 17]);
        // The buffered ones are still on their way: not taken again until settled.
        assert_eq!(
            dropped(&requested, &seen(&[10, 11, 12, 13, 14, 18]), true),
            [15, 16, 17, 19, 20, 21]
        );
        assert!(dropped(&requested, &seen(&requested), true).is_empty());
    }

    #[test]
    fn a_station_settles_a_grace_after_capture_and_after_the_last_change() {
        let t0 = Instant::now();
        let g = Duration::from_secs(2);
        let later = |s: u64| t0 + Duration::from_secs(s);
        assert!(!settled(None, t0, false, later(9), g));
        assert!(!settled(Some(t0), t0, false, t0 + g, g));
        assert!(settled(Some(t0), t0, false, t0 + g + Duration::from_millis(1), g));
        // A daemon paused: never settled; resumed at 10 s: the grace starts again there.
        assert!(!settled(Some(t0), later(1), true, later(9), g));
        assert!(!settled(Some(t0), later(10), false, later(11), g));
        assert!(settled(Some(t0), later(10), false, later(13), g));
    }

    #[test]
    fn time_the_pipeline_was_paused_does_not_count_against_it() {
        let d = Instant::now() + Duration::from_secs(30);
        let nap = Duration::from_millis(200);
        // An ordinary nap, even a late one within the margin: no change.
        assert_eq!(after_nap(d, nap, Duration::from_millis(1100), false), d);
        // The supervisor was stopped for a minute: the oversleep is added.
        assert_eq!(
            after_nap(d, nap, Duration::from_secs(60), false),
            d + Duration::from_millis(59_800)
        );
        // A daemon is stopped: every nap counts as paused.
        assert_eq!(after_nap(d, nap, nap, true), d + nap);
    }

    #[test]
    fn the_wait_never_sleeps_past_the_deadline_or_the_tick() {
        let t0 = Instant::now();
        let tick = Duration::from_millis(200);
        assert_eq!(next_wake(t0, t0 + Duration::from_secs(5), tick), tick);
        assert_eq!(next_wake(t0, t0 + Duration::from_millis(50), tick), Duration::from_millis(50));
        assert_eq!(next_wake(t0 + Duration::from_secs(1), t0, tick), Duration::ZERO);
    }
}
