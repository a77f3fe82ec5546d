//! The supervisor: creates the services of a domain, launches the daemons as child processes
//! (`testbed daemon <name>`, the same commands a person runs by hand), waits until each is
//! connected, runs the sweep from `run:`, and writes the run directory. A daemon that dies is
//! reported with its exit status and the tail of its log, and the run is marked failed
//! instead of hanging; Ctrl-C or SIGTERM disables the stage and stops the children.

use std::fs::File;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::prelude::*;
use indicatif::{ProgressBar, ProgressStyle};

use testbed_core::Config;
use testbed_ipc_types::*;
use testbed_pipeline::ipc;
use testbed_sim::sweep::stations;

use crate::run_dir::RunDir;

/// How long the daemons get to connect, and how long a station may take beyond its expected
/// frames (a timeout is recorded in the manifest, not hidden).
const READY_TIMEOUT: Duration = Duration::from_secs(60);
const STATION_SLACK: Duration = Duration::from_secs(30);

/// What feeds the estimator.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameSource {
    /// capture renders frames, detect finds the markers.
    Render,
    /// capture replays a frames directory, detect finds the markers.
    Replay(PathBuf),
    /// The direct simulator publishes observations; no frames, no detector.
    Direct,
    /// capture reads the camera through rpicam-vid (config capture.rpicam), detect finds
    /// the markers.
    Rpicam,
    /// capture reads a webcam (config capture.v4l2), detect finds the markers.
    V4l2,
}

pub struct PipelineOptions {
    pub domain: String,
    pub source: FrameSource,
    /// Record every frame into this frames directory (`testbed record` as a child).
    pub record: Option<PathBuf>,
    /// The stage daemon's backend: the simulated stage, or the rig's (rppal).
    pub stage: testbed_pipeline::stage::Backend,
    /// Simulated stage moves and settling run this much faster than real time.
    pub time_scale: f64,
    pub seed: u64,
    /// Fiducial or natural detection (the detect and estimate daemons get it as arguments).
    pub detection: testbed_pipeline::natural::Detection,
}

struct Daemon {
    name: &'static str,
    child: Child,
    log: PathBuf,
}

impl Daemon {
    /// `testbed daemon <name> args...`
    fn spawn(name: &'static str, config: &Path, args: &[String], logs: &Path) -> Result<Daemon> {
        Self::start(name, config, &[&["daemon".to_string(), name.to_string()], args].concat(), logs)
    }

    /// `testbed <name> args...` (a tool such as the recorder, supervised like a daemon).
    fn spawn_tool(
        name: &'static str,
        config: &Path,
        args: &[String],
        logs: &Path,
    ) -> Result<Daemon> {
        Self::start(name, config, &[&[name.to_string()], args].concat(), logs)
    }

    fn start(name: &'static str, config: &Path, args: &[String], logs: &Path) -> Result<Daemon> {
        let log = logs.join(format!("{name}.log"));
        let out = File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let mut cmd = Command::new(std::env::current_exe()?);
        cmd.arg("--config")
            .arg(config)
            .args(args)
            .stdin(Stdio::null())
            .stdout(out.try_clone()?)
            .stderr(out);
        // If the supervisor dies (even by SIGKILL), the kernel sends each daemon SIGTERM: the
        // stage disables its drivers and the light, the others exit.
        // SAFETY: prctl is async-signal-safe and touches only the child's own state.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) == -1 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = cmd.spawn().with_context(|| format!("starting the {name} daemon"))?;
        Ok(Daemon { name, child, log })
    }

    /// `Err` with the exit status and the tail of the log if the daemon has exited.
    fn check(&mut self) -> Result<()> {
        if let Some(status) = self.child.try_wait()? {
            let text = std::fs::read_to_string(&self.log).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(12).collect();
            let tail: Vec<&str> = tail.into_iter().rev().collect();
            bail!(
                "the {} daemon exited ({status}); last lines of {}:\n{}",
                self.name,
                self.log.display(),
                tail.join("\n")
            );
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

impl Children {
    fn check(&mut self) -> Result<()> {
        self.0.iter_mut().try_for_each(Daemon::check)
    }
}

impl Drop for Children {
    /// Stop in reverse order: the logger (started first) drains last.
    fn drop(&mut self) {
        for d in self.0.iter_mut().rev() {
            d.stop();
        }
    }
}

pub fn run(config_path: &Path, config: &Config, out: &Path, opts: &PipelineOptions) -> Result<()> {
    if let Some(r) = opts.record.as_ref().filter(|r| r.exists()) {
        bail!("{}: already exists; a recording is never overwritten", r.display());
    }
    let mut dir = RunDir::create(out, config_path)?;
    let result =
        sweep(config, &dir, opts).and_then(|received| summarize(config, &dir, received, opts));
    if let Err(e) = &result {
        dir.fail(format!("{e:#}"));
    }
    dir.finish()?;
    result
}

/// Check that the logger wrote every estimate, then the summary and the figures.
fn summarize(config: &Config, dir: &RunDir, received: u64, opts: &PipelineOptions) -> Result<()> {
    let (rows, summary) = crate::analyze_cmd::summarize_csv(&dir.path.join("run.csv"), config)?;
    if rows.len() as u64 != received {
        bail!(
            "run.csv has {} rows but the supervisor saw {received} estimates: rows were lost",
            rows.len()
        );
    }
    if let Some(rec) = &opts.record {
        // One estimate per frame: the recording must have every frame.
        let recorded = testbed_pipeline::frames_dir::read_index(
            rec,
            config.camera.width_px,
            config.camera.height_px,
        )?
        .len() as u64;
        if recorded != received {
            bail!("{} holds {recorded} frames but {received} were estimated: frames were not recorded (see logs/record.log)", rec.display());
        }
    }
    let mode = match &opts.detection {
        testbed_pipeline::natural::Detection::Aruco => "fiducial".to_string(),
        testbed_pipeline::natural::Detection::Natural(map) => {
            format!("natural features, map {}", map.display())
        }
    };
    let title = match &opts.source {
        FrameSource::Render => format!("Rendered-image sweep ({mode})"),
        FrameSource::Replay(from) => format!("Replayed frames from {} ({mode})", from.display()),
        FrameSource::Direct => "Direct simulated sweep through the processes".to_string(),
        FrameSource::Rpicam => {
            format!("Camera frames ({}) ({mode})", config.capture.rpicam.command)
        }
        FrameSource::V4l2 => {
            format!("Webcam frames (/dev/video{}) ({mode})", config.capture.v4l2.device)
        }
    };
    let md = crate::analyze_cmd::write_summary(&dir.path, &title, &summary, "")?;
    testbed_analysis::figures::write_figures(
        &rows,
        &summary,
        config.estimator.sigma_pixel,
        &dir.path,
    )?;
    println!("{md}\nwrote {}", dir.path.display());
    Ok(())
}

/// A launched pipeline: the services the supervisor created (kept open for its lifetime),
/// its own estimates subscriber, and the children.
struct Launched {
    node: Node<ipc::Svc>,
    _frames: ipc::Frames,
    _observations: ipc::PubSub<ObservationBatch>,
    _estimates: ipc::PubSub<PoseEstimate>,
    stage_svc: ipc::Commands<StageCommand>,
    capture_svc: ipc::Commands<CaptureCommand>,
    est_sub: iceoryx2::port::subscriber::Subscriber<ipc::Svc, PoseEstimate, ()>,
    est_listener: iceoryx2::port::listener::Listener<ipc::Svc>,
    children: Children,
}

/// Create the services, start the daemons (and a logger writing `log_csv`, if given) and wait
/// until every port is connected.
fn launch(
    config: &Config,
    opts: &PipelineOptions,
    config_copy: &Path,
    logs: &Path,
    log_csv: Option<&Path>,
) -> Result<Launched> {
    let d = &opts.domain;
    let node = ipc::node("supervisor")?;
    // The supervisor creates every service first, with the settings it owns.
    let frames = ipc::frames(&node, d, config.ipc.frame_buffers as usize)?;
    let observations = ipc::observations(&node, d, config.ipc.observation_buffers as usize)?;
    let estimates = ipc::estimates(&node, d, config.ipc.estimate_buffers as usize)?;
    let stage_svc = ipc::stage_commands(&node, d)?;
    let capture_svc = ipc::capture_commands(&node, d)?;
    for name in [names::FRAMES, names::OBSERVATIONS, names::ESTIMATES, names::STAGE_STATE] {
        ipc::event(&node, d, name)?;
    }
    ipc::stage_state(&node, d)?;
    let est_sub = estimates.subscriber_builder().create()?;
    let est_listener = ipc::event(&node, d, names::ESTIMATES)?.listener_builder().create()?;

    let domain = vec!["--domain".to_string(), d.clone()];
    let with = |extra: &[String]| [domain.clone(), extra.to_vec()].concat();
    let mut children = Children(vec![]);
    if let Some(dir) = &opts.record {
        children.0.push(Daemon::spawn_tool(
            "record",
            config_copy,
            &with(&["--out".into(), dir.display().to_string()]),
            logs,
        )?);
    }
    if let Some(csv) = log_csv {
        children.0.push(Daemon::spawn(
            "logger",
            config_copy,
            &with(&["--out".into(), csv.display().to_string()]),
            logs,
        )?);
    }
    let backend = match opts.stage {
        testbed_pipeline::stage::Backend::Sim => "sim",
        testbed_pipeline::stage::Backend::Rpi => "rpi",
    };
    children.0.push(Daemon::spawn(
        "stage",
        config_copy,
        &with(&[
            "--backend".into(),
            backend.into(),
            "--time-scale".into(),
            opts.time_scale.to_string(),
        ]),
        logs,
    )?);
    let detection = opts.detection.daemon_args();
    children.0.push(Daemon::spawn("estimate", config_copy, &with(&detection), logs)?);
    // Every frame source is the capture daemon with its arguments, followed by detect; the
    // direct simulator replaces both.
    let seed = vec!["--seed".to_string(), opts.seed.to_string()];
    let source = |name: &str| vec!["--source".to_string(), name.to_string()];
    let capture_args = match &opts.source {
        FrameSource::Render => Some(seed.clone()),
        FrameSource::Replay(dir) => {
            Some([source("replay"), vec!["--replay".into(), dir.display().to_string()]].concat())
        }
        FrameSource::Rpicam => Some(source("rpicam")),
        FrameSource::V4l2 => Some(source("v4l2")),
        FrameSource::Direct => None,
    };
    match &capture_args {
        Some(args) => {
            children.0.push(Daemon::spawn("detect", config_copy, &with(&detection), logs)?);
            children.0.push(Daemon::spawn("capture", config_copy, &with(args), logs)?);
        }
        None => children.0.push(Daemon::spawn("direct", config_copy, &with(&seed), logs)?),
    }
    let frames_expected = capture_args.is_some();

    // Ready when every port is connected: detect and capture on frames (unless the direct
    // simulator replaces both), estimate on observations, the logger (if any) and us on
    // estimates, one server per command service.
    let started = Instant::now();
    let estimate_subscribers = 1 + log_csv.is_some() as usize;
    loop {
        children.check()?;
        let frame_subscribers = 1 + opts.record.is_some() as usize;
        let frames_ready = !frames_expected
            || (frames.dynamic_config().number_of_publishers() == 1
                && frames.dynamic_config().number_of_subscribers() >= frame_subscribers);
        let ready = frames_ready
            && observations.dynamic_config().number_of_publishers() == 1
            && observations.dynamic_config().number_of_subscribers() >= 1
            && estimates.dynamic_config().number_of_publishers() == 1
            && estimates.dynamic_config().number_of_subscribers() >= estimate_subscribers
            && stage_svc.dynamic_config().number_of_servers() == 1
            && capture_svc.dynamic_config().number_of_servers() == 1;
        if ready {
            break;
        }
        if started.elapsed() > READY_TIMEOUT {
            bail!("the daemons did not connect within {READY_TIMEOUT:?}; see {}", logs.display());
        }
        node.wait(Duration::from_millis(20))
            .map_err(|_| anyhow!("interrupted (SIGINT or SIGTERM) while starting"))?;
    }
    tracing::info!("pipeline ready on testbed/{d} after {:.1} s", started.elapsed().as_secs_f64());
    Ok(Launched {
        node,
        _frames: frames,
        _observations: observations,
        _estimates: estimates,
        stage_svc,
        capture_svc,
        est_sub,
        est_listener,
        children,
    })
}

/// `testbed up`: the pipeline without a sweep, until Ctrl-C or SIGTERM. The stage is homed;
/// tools attach by domain (`testbed log --domain D --out FILE.csv`).
pub fn up(config_path: &Path, config: &Config, logs: &Path, opts: &PipelineOptions) -> Result<()> {
    if logs.exists() {
        bail!("{}: already exists; choose another --logs", logs.display());
    }
    std::fs::create_dir_all(logs).with_context(|| format!("creating {}", logs.display()))?;
    let config_copy = logs.join("config.yaml");
    std::fs::copy(config_path, &config_copy)
        .with_context(|| format!("copying {}", config_path.display()))?;
    let Launched { node, stage_svc, mut children, .. } =
        launch(config, opts, &config_copy, logs, None)?;
    let stage = stage_svc.client_builder().create()?;
    let call_stage = |cmd: StageCommand, children: &mut Children| -> Result<Reply> {
        let pending = stage.send_copy(cmd)?;
        wait_reply(
            &node,
            || pending.receive().map(|r| r.map(|r| *r.payload())).map_err(|e| anyhow!("{e:?}")),
            Duration::from_secs(120),
            children,
            "stage",
        )
    };
    call_stage(StageCommand { kind: STAGE_HOME, ..Default::default() }, &mut children)?;
    println!("pipeline up on domain {} (logs in {}); attach a logger with `testbed log --domain {} --out FILE.csv`; Ctrl-C stops it", opts.domain, logs.display(), opts.domain);
    let result = loop {
        if let Err(e) = children.check() {
            break Err(e);
        }
        if node.wait(Duration::from_millis(100)).is_err() {
            break Ok(());
        }
    };
    // Drivers off and light off before the children go (the node's signal flag is set, so
    // the reply cannot be awaited; the stage daemon disables itself on SIGTERM as well).
    let _ = stage.send_copy(StageCommand { kind: STAGE_DISABLE, ..Default::default() });
    drop(children);
    result
}

/// Launch, sweep, stop; returns the number of estimates received.
fn sweep(config: &Config, dir: &RunDir, opts: &PipelineOptions) -> Result<u64> {
    let logs = dir.path.join("logs");
    std::fs::create_dir(&logs)?;
    let Launched { node, stage_svc, capture_svc, est_sub, est_listener, mut children, .. } =
        launch(
            config,
            opts,
            &dir.path.join("config.yaml"),
            &logs,
            Some(&dir.path.join("run.csv")),
        )?;
    let stage = stage_svc.client_builder().create()?;
    let capture = capture_svc.client_builder().create()?;
    let call_stage =
        |cmd: StageCommand, timeout: Duration, children: &mut Children| -> Result<Reply> {
            let pending = stage.send_copy(cmd)?;
            wait_reply(
                &node,
                || pending.receive().map(|r| r.map(|r| *r.payload())).map_err(|e| anyhow!("{e:?}")),
                timeout,
                children,
                "stage",
            )
        };

    let schedule = stations(config);
    let n = config.run.frames_per_station;
    let bar = ProgressBar::new(schedule.len() as u64 * n as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut received = 0u64;
    let outcome = (|| -> Result<()> {
        let home = call_stage(
            StageCommand { kind: STAGE_HOME, ..Default::default() },
            Duration::from_secs(120),
            &mut children,
        )?;
        if home.ok != 1 {
            bail!(
                "homing failed ({}); see {}",
                reply_meaning(home.code),
                logs.join("stage.log").display()
            );
        }
        for st in &schedule {
            let cmd = StageCommand {
                kind: STAGE_GOTO,
                station: st.index,
                rail_m: st.rail_m,
                turntable_rad: st.turntable_rad,
                light_level: st.light_level,
            };
            let r = call_stage(
                cmd,
                Duration::from_secs_f64(st.move_s * opts.time_scale) + STATION_SLACK,
                &mut children,
            )?;
            if r.ok != 1 {
                bail!(
                    "station {}: the stage refused the move ({}); see {}",
                    st.index,
                    reply_meaning(r.code),
                    logs.join("stage.log").display()
                );
            }
            let pending = capture.send_copy(CaptureCommand { station: st.index, frames: n })?;
            let deadline = Instant::now()
                + Duration::from_secs_f64(n as f64 * config.run.frame_interval_s)
                + STATION_SLACK;
            let mut got = 0;
            let mut captured = None;
            while got < n {
                children.check()?;
                if Instant::now() > deadline {
                    bail!("station {}: {got} of {n} estimates before the timeout", st.index);
                }
                if !ipc::wake(&node, &est_listener)? {
                    bail!("interrupted (SIGINT or SIGTERM): the stage is disabled and the daemons stopped");
                }
                while let Some(e) = est_sub.receive()? {
                    let e: &PoseEstimate = e.payload();
                    received += 1;
                    if e.header.station == st.index {
                        got += 1;
                        bar.inc(1);
                        let err = (ipc::from_wire(&e.estimate).p
                            - ipc::from_wire(&e.header.truth).p)
                            .norm()
                            * 1e3;
                        bar.set_message(format!(
                            "station {} at {:.2} m, {} landmarks, position error {err:.3} mm",
                            st.index, st.standoff_m, e.n_accepted
                        ));
                    }
                }
                if captured.is_none() {
                    captured = pending.receive()?.map(|r| *r.payload());
                    if let Some(Reply { ok: 0, code, .. }) = captured {
                        // A source that cannot go on exits right after its reply: report
                        // that (with its log's tail) rather than the bare code.
                        std::thread::sleep(Duration::from_millis(300));
                        children.check()?;
                        bail!(
                            "station {}: capture failed ({}); see {}",
                            st.index,
                            reply_meaning(code),
                            logs.join("capture.log").display()
                        );
                    }
                }
            }
        }
        Ok(())
    })();
    bar.finish_and_clear();
    // Whatever happened: drivers off, light off, then the children stop (logger last).
    let _ = call_stage(
        StageCommand { kind: STAGE_DISABLE, ..Default::default() },
        Duration::from_secs(5),
        &mut children,
    );
    drop(children);
    // Estimates still in our buffer count too (the logger has them as well).
    while let Some(_e) = est_sub.receive()? {
        received += 1;
    }
    outcome?;
    Ok(received)
}

/// Wait for a reply while watching the children and the signals.
fn wait_reply(
    node: &Node<ipc::Svc>,
    mut poll: impl FnMut() -> Result<Option<Reply>>,
    timeout: Duration,
    children: &mut Children,
    what: &str,
) -> Result<Reply> {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(r) = poll()? {
            return Ok(r);
        }
        children.check()?;
        if Instant::now() > deadline {
            bail!("no reply from the {what} daemon within {timeout:?}");
        }
        node.wait(ipc::COMMAND_POLL).map_err(|_| {
            anyhow!("interrupted (SIGINT or SIGTERM) while waiting for the {what} daemon")
        })?;
    }
}
