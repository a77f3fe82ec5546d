//! The capture daemon: on a `capture/command`, takes N frames into loaned shared-memory samples
//! and publishes them, only with the stage settled (the camera module is rolling-shutter, so
//! frames are taken at rest). Sources ([`FrameSource`]): `render` from the latest stage state,
//! `replay` decodes a frames directory, `rpicam` and `v4l2` read a camera.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::prelude::*;
use testbed_config::Config;
use testbed_estimator::record::monotonic_ns;
use testbed_ipc_types::*;
use testbed_scene::body::Body;
use testbed_sim::scene;
use testbed_vision::markers::marker_bitmaps;

use crate::args::{CaptureArgs, FrameSource};
use crate::channel::{self, Sender, Svc};
use crate::frames_dir;
use crate::runner::{self, Runner, Woke};
use crate::wire;

/// How long a capture request waits for the stage state of its station to arrive settled.
const SETTLED_WAIT: Duration = Duration::from_secs(2);

pub fn run(config: &Config, args: &CaptureArgs) -> Result<()> {
    let domain = &args.domain;
    match args.source {
        FrameSource::Render => run_render(config, domain, args.seed),
        FrameSource::Replay => {
            let dir = args
                .replay
                .as_deref()
                .ok_or_else(|| anyhow!("--source replay needs --replay DIR"))?;
            run_replay(config, domain, dir)
        }
        FrameSource::Rpicam => run_rpicam(config, domain),
        FrameSource::V4l2 => run_v4l2(config, domain),
    }
}

fn run_render(config: &Config, domain: &str, seed: u64) -> Result<()> {
    let runner = Runner::new(channel::node("capture")?)?;
    let (w, h) = (config.camera.width_px as usize, config.camera.height_px as usize);
    let frames = FramePublisher::new(runner.node(), config, domain)?;
    let body = Body::from_config(&config.body)?;
    let mut renderer = scene::renderer(
        config,
        &body,
        marker_bitmaps(config.body.marker_dictionary, body.pads.len())?,
    )?;
    tracing::info!(
        "capture (render) ready on {}: {w}x{h} Mono8",
        names::service(domain, names::FRAMES)
    );
    serve(&runner, config, domain, |take| {
        let (st, seq) = (take.state, take.seq);
        let mut sample = frames.sender.publisher.loan_slice_uninit(w * h)?;
        // Render where the simulated stage really is (homing, backlash and missed steps
        // included), as a camera would see; the header keeps the stage's belief.
        let (rail, table) = if st.sim_rail_m.is_finite() {
            (st.sim_rail_m, st.sim_turntable_rad)
        } else {
            (st.rail_m, st.turntable_rad)
        };
        let sc = scene::scene(config, rail, table, &wire::light_of_state(st), seed, seq);
        // The renderer writes every byte of the loaned sample: no frame buffer exists outside
        // shared memory. The frame counts as captured when it is complete, as a camera's is at
        // the end of readout.
        renderer.render(&sc, sample.payload_mut())?;
        *sample.user_header_mut() = frame_header(&take, w, h, monotonic_ns());
        // SAFETY: render() succeeded, so it initialized all w * h bytes.
        let sample = unsafe { sample.assume_init() };
        frames.send(sample)
    })
}

type FrameSample = iceoryx2::sample_mut::SampleMut<Svc, [u8], FrameHeader>;

/// The frames publisher: one static allocation sized for the frame, so it never reallocates.
pub struct FramePublisher {
    pub sender: Sender<[u8], FrameHeader>,
}

impl FramePublisher {
    pub fn new(node: &Node<Svc>, config: &Config, domain: &str) -> Result<Self> {
        let (w, h) = (config.camera.width_px as usize, config.camera.height_px as usize);
        let sender = channel::frames(node, config, domain)?.sender(w * h)?;
        Ok(FramePublisher { sender })
    }

    /// A sample of `len` bytes, zeroed: for sources whose readers only write into
    /// initialized bytes (a decoder, a pipe, OpenCV).
    pub fn loan_zeroed(&self, len: usize) -> Result<FrameSample> {
        let mut sample = self.sender.publisher.loan_slice_uninit(len)?;
        sample.payload_mut().fill(std::mem::MaybeUninit::new(0));
        // SAFETY: every byte was just written.
        Ok(unsafe { sample.assume_init() })
    }

    pub fn send(&self, sample: FrameSample) -> Result<()> {
        let mut sample = sample;
        sample.user_header_mut().stamps.published_ns = monotonic_ns();
        sample.send()?;
        self.sender.notify()
    }
}

/// The header of the frame `take`.
pub fn frame_header(take: &Take, w: usize, h: usize, captured_ns: u64) -> FrameHeader {
    let st = take.state;
    FrameHeader {
        seq: take.seq,
        station: take.station,
        attempt: take.attempt,
        width: w as u32,
        height: h as u32,
        settled: st.settled,
        stamps: Stamps { captured_ns, ..Stamps::default() },
        truth: st.truth,
        rail_m: st.rail_m,
        turntable_rad: st.turntable_rad,
        light_level: st.light_level,
        light_arm_rad: st.light_arm_rad,
        light_elevation_rad: st.light_elevation_rad,
    }
}

/// A source that can take no more frames (its camera process died): after replying to the
/// request, the daemon exits with it, so the supervisor reports it.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct SourceGone(pub String);

/// One frame to take: the stage state it is taken at, the station and attempt, the frame
/// sequence number, and whether it is the first of its request.
pub struct Take<'a> {
    pub state: &'a StageState,
    pub station: u32,
    pub attempt: u32,
    pub seq: u64,
    pub first: bool,
}

/// Serve `capture/command` for any source: wait for the stage to be settled at the requested
/// station, then call `take` once per frame at `run.frame_interval_s`, and reply with the
/// number of frames taken. A source's error fails the request; a `SourceGone` error also
/// ends the daemon. SIGINT or SIGTERM stops between two frames.
pub fn serve(
    runner: &Runner,
    config: &Config,
    domain: &str,
    mut take: impl FnMut(Take) -> Result<()>,
) -> Result<()> {
    let node = runner.node();
    let states = channel::stage_state(node, config, domain)?.receiver()?;
    let server = channel::capture_commands(node, domain)?.server()?;
    let _states = runner.waitset.attach_notification(&states.listener)?;
    let _requests = runner.waitset.attach_notification(&server.listener)?;
    let interval = Duration::from_secs_f64(config.run.frame_interval_s);
    let mut state: Option<StageState> = None;
    // The next frame number: a request's `first_seq` when it is ahead (the supervisor numbers
    // a sweep's frames), otherwise this daemon's own count (a tool that sends 0 continues it).
    let mut next_seq = 0u64;
    let mut stop = false;
    let settled_at =
        |s: &Option<StageState>, station: u32| s.filter(|s| s.settled == 1 && s.station == station);
    while !stop && runner.wait(Duration::MAX, |_| Ok(()))? == Woke::Handled {
        states.take_wakeups()?;
        state = states.latest()?.or(state);
        while let Some(request) = server.receive()? {
            let cmd = *request.payload();
            // The stage publishes "settled" before it replies to the supervisor, but that
            // sample can reach us after the supervisor's capture request: wait for it briefly.
            let deadline = Instant::now() + SETTLED_WAIT;
            while settled_at(&state, cmd.station).is_none() && Instant::now() < deadline {
                if runner.wait(deadline - Instant::now(), |_| Ok(()))? == Woke::Stop {
                    stop = true;
                    break;
                }
                states.take_wakeups()?;
                state = states.latest()?.or(state);
            }
            let Some(st) = settled_at(&state, cmd.station) else {
                tracing::warn!(
                    "capture for station {} refused: the stage is not settled there",
                    cmd.station
                );
                server.reply(request, Reply { code: REPLY_FAILED, value: 0 })?;
                continue;
            };
            let mut taken = 0;
            let mut failed = None;
            next_seq = next_seq.max(cmd.first_seq);
            for k in 0..cmd.frames {
                let started = Instant::now();
                let frame = Take {
                    state: &st,
                    station: cmd.station,
                    attempt: cmd.attempt,
                    seq: next_seq,
                    first: k == 0,
                };
                if let Err(e) = take(frame) {
                    failed = Some(e);
                    break;
                }
                taken += 1;
                next_seq += 1;
                // Frames at the configured interval: the consumers must keep up, not queue.
                let rest = interval.saturating_sub(started.elapsed());
                if k + 1 < cmd.frames && !runner::sleep(node, rest) {
                    stop = true;
                    break;
                }
            }
            match failed {
                None => {
                    let code = if taken == cmd.frames { REPLY_OK } else { REPLY_FAILED };
                    server.reply(request, Reply { code, value: taken as u64 })?
                }
                Some(e) => {
                    tracing::error!(
                        "station {}: frame {} of {}: {e:#}",
                        cmd.station,
                        taken + 1,
                        cmd.frames
                    );
                    server.reply(request, Reply { code: REPLY_FAILED, value: taken as u64 })?;
                    if e.is::<SourceGone>() {
                        return Err(e);
                    }
                }
            };
            if stop {
                break;
            }
        }
    }
    if next_seq == 0 {
        tracing::info!("capture stopped before any frame");
    }
    Ok(())
}

/// The replay source: frames from a frames directory (`testbed record`, or made elsewhere),
/// served station by station in recording order, each with the stage state and truth it was
/// recorded with. The live stage only has to be settled at the same station.
fn run_replay(config: &Config, domain: &str, dir: &Path) -> Result<()> {
    let (w, h) = (config.camera.width_px as usize, config.camera.height_px as usize);
    let rows = frames_dir::read_index(dir, w as u32, h as u32)?;
    let runner = Runner::new(channel::node("capture")?)?;
    let frames = FramePublisher::new(runner.node(), config, domain)?;
    let mut next = 0usize;
    tracing::info!(
        "capture (replay) ready on {}: {} frames from {}",
        names::service(domain, names::FRAMES),
        rows.len(),
        dir.display()
    );
    serve(&runner, config, domain, |take| {
        let station = take.station;
        let Some(k) = rows[next..].iter().position(|r| r.station == station).map(|k| k + next)
        else {
            bail!(
                "{}: no more recorded frames of station {station}",
                dir.join(frames_dir::INDEX).display()
            );
        };
        next = k + 1;
        let row = &rows[k];
        let mut sample = frames.loan_zeroed(w * h)?;
        frames_dir::read_png_into(&dir.join(&row.file), w as u32, h as u32, sample.payload_mut())?;
        let mut header = frame_header(&take, w, h, monotonic_ns());
        header.truth = row.truth();
        header.rail_m = row.rail_m;
        header.turntable_rad = row.turntable_rad;
        header.light_level = row.light_level;
        header.light_arm_rad = row.light_arm_rad;
        header.light_elevation_rad = row.light_elevation_rad;
        *sample.user_header_mut() = header;
        frames.send(sample)
    })
}

/// The rpicam source: `rpicam-vid` streams raw YUV420 to our stdin pipe at fixed exposure,
/// gain and white balance; each frame's Y plane is read straight into the loaned sample and
/// the chroma planes are skipped. The camera streams continuously (its module is rolling
/// shutter, so frames only count at rest): each request first throws away
/// `discard_frames` frames that may have been exposed while the stage moved.
fn run_rpicam(config: &Config, domain: &str) -> Result<()> {
    let r = &config.capture.rpicam;
    let (w, h) = (config.camera.width_px as usize, config.camera.height_px as usize);
    let mut args = rpicam_args(config);
    args.extend(r.extra_args.iter().cloned());
    let camera = CameraProcess::spawn(Path::new(&r.command), &args, (w / 2) * (h / 2) * 2)
        .with_context(|| format!("starting {} (on the Pi: apt install rpicam-apps)", r.command))?;
    let what = format!("rpicam: {} {w}x{h} YUV420, Y plane kept", r.command);
    serve_camera(config, domain, camera, r.discard_frames, &what)
}

/// The v4l2 source: a webcam, through `testbed-webcam` (installed beside this program), which
/// streams it as raw Mono8 as rpicam-vid streams YUV420. Its own process so that only it loads
/// OpenCV's videoio. Each request first throws away `discard_frames` frames: those the driver
/// queued while the stage moved, and the one waiting in the pipe.
fn run_v4l2(config: &Config, domain: &str) -> Result<()> {
    let c = &config.capture.v4l2;
    let (w, h) = (config.camera.width_px, config.camera.height_px);
    let program = std::env::current_exe()
        .context("finding this program, beside which testbed-webcam is installed")?
        .with_file_name("testbed-webcam");
    let args = [
        ("--device", c.device.to_string()),
        ("--width", w.to_string()),
        ("--height", h.to_string()),
        ("--fps", c.framerate.to_string()),
    ]
    .into_iter()
    .flat_map(|(k, v)| [k.to_string(), v])
    .collect::<Vec<_>>();
    let camera = CameraProcess::spawn(&program, &args, 0)
        .with_context(|| format!("starting {} (built with testbed)", program.display()))?;
    let what = format!("v4l2: /dev/video{} {w}x{h} Mono8", c.device);
    serve_camera(config, domain, camera, c.discard_frames, &what)
}

/// Serve capture requests from a camera process, each frame read straight into the loaned
/// sample, `discard` frames thrown away first on each request.
fn serve_camera(
    config: &Config,
    domain: &str,
    mut camera: CameraProcess,
    discard: u32,
    what: &str,
) -> Result<()> {
    let (w, h) = (config.camera.width_px as usize, config.camera.height_px as usize);
    let runner = Runner::new(channel::node("capture")?)?;
    let frames = FramePublisher::new(runner.node(), config, domain)?;
    tracing::info!("capture ({what}) ready on {}", names::service(domain, names::FRAMES));
    serve(&runner, config, domain, |take| {
        let mut sample = frames.loan_zeroed(w * h)?;
        for _ in 0..=(if take.first { discard } else { 0 }) {
            camera.read_into(sample.payload_mut())?;
        }
        *sample.user_header_mut() = frame_header(&take, w, h, monotonic_ns());
        frames.send(sample)
    })
}

/// A camera that is a process streaming raw frames to our pipe: each frame a Y plane (Mono8)
/// followed by `skip` bytes thrown away (chroma). Killed when dropped.
struct CameraProcess {
    name: String,
    child: std::process::Child,
    out: std::process::ChildStdout,
    skip: u64,
    frames_read: u64,
}

impl CameraProcess {
    fn spawn(program: &Path, args: &[String], skip: usize) -> Result<Self> {
        let mut child = std::process::Command::new(program)
            .args(args)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .spawn()?;
        let name = program.display().to_string();
        let out = child.stdout.take().ok_or_else(|| anyhow!("{name}: no stdout"))?;
        Ok(CameraProcess { name, child, out, skip: skip as u64, frames_read: 0 })
    }

    /// The next frame's Y plane into `buf` (exactly its size), the chroma skipped. A
    /// frame that does not arrive whole means the process is gone (or streams another
    /// format): `SourceGone`, saying which, with its exit status when it has one.
    fn read_into(&mut self, buf: &mut [u8]) -> Result<(), SourceGone> {
        use std::io::Read;
        let got = read_full(&mut self.out, buf)
            .map_err(|e| self.gone(&format!("reading the Y plane: {e}"), 0))?;
        if got < buf.len() {
            return Err(self.gone("short read of the Y plane", got));
        }
        let skipped = std::io::copy(&mut (&mut self.out).take(self.skip), &mut std::io::sink())
            .map_err(|e| self.gone(&format!("reading the chroma: {e}"), got))?;
        if skipped < self.skip {
            return Err(self.gone("short read of the chroma planes", got + skipped as usize));
        }
        self.frames_read += 1;
        Ok(())
    }

    fn gone(&mut self, what: &str, got: usize) -> SourceGone {
        // Give a dying process a moment to be reaped, so its exit status can be reported.
        std::thread::sleep(Duration::from_millis(50));
        let status = self
            .child
            .try_wait()
            .ok()
            .flatten()
            .map_or("still running".to_string(), |s| s.to_string());
        SourceGone(format!(
            "{}: {what} after {} frames ({got} bytes of the frame); the process is {status}",
            self.name, self.frames_read
        ))
    }
}

impl Drop for CameraProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Read until `buf` is full or the stream ends; the count read.
fn read_full(r: &mut impl std::io::Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// rpicam-vid's arguments: raw YUV420 to stdout, forever, at the camera's size, with
/// exposure, gain and white balance fixed and denoising off (it would smear corners).
pub fn rpicam_args(config: &Config) -> Vec<String> {
    let r = &config.capture.rpicam;
    [
        "--codec",
        "yuv420",
        "--output",
        "-",
        "--timeout",
        "0",
        "--nopreview",
        "--width",
        &config.camera.width_px.to_string(),
        "--height",
        &config.camera.height_px.to_string(),
        "--framerate",
        &r.framerate.to_string(),
        "--shutter",
        &r.shutter_us.to_string(),
        "--gain",
        &r.analogue_gain.to_string(),
        "--awbgains",
        "1,1",
        "--denoise",
        "cdn_off",
        // The lens and sensor mode the intrinsics hold at: no autofocus, no mode of its own.
        "--autofocus-mode",
        "manual",
        "--lens-position",
        &r.lock.lens_position.to_string(),
        "--mode",
        &r.lock.mode,
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_camera_module_runs_with_its_lens_and_mode_locked() {
        let config = testbed_config::Config::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config.yaml"
        )))
        .unwrap();
        let args = super::rpicam_args(&config).join(" ");
        assert!(
            args.contains("--autofocus-mode manual --lens-position 2.5 --mode 1536:864:10:P"),
            "{args}"
        );
    }
}
