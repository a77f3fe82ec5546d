//! `testbed calibrate noise`: pixel noise measured, not guessed (calibration step 3). With the
//! stage parked, it has capture take N frames at the current station through the running
//! pipeline, collects detect's observations, and takes each landmark's standard deviation of
//! u and v over the frames. The pooled per-axis value is what `estimator.sigma_pixel` means;
//! `--write` puts it into the config file in place (every other line, comments included, as
//! it was).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Subcommand};
use testbed_analysis::noise::{PixelNoise, Tracks, MIN_SEEN};
use testbed_config::edit;
use testbed_config::Config;
use testbed_ipc_types::*;
use testbed_pipeline::channel::{self, CommandClient};
use testbed_pipeline::runner::Runner;

#[derive(Subcommand)]
pub enum CalibrateCommand {
    /// Collect ChArUco board views (rendered with --simulate, or from a running pipeline's
    /// camera while someone moves the printed board), with coverage of the image reported.
    Capture(CaptureArgs),
    /// Intrinsics and distortion from the views (OpenCV's ChArUco calibration); --write puts
    /// them into the config's camera block.
    Solve(SolveArgs),
    /// Measure the detector's pixel noise at the parked stage and propose sigma_pixel.
    Noise(NoiseArgs),
    /// The rig's geometry (mount offset and rotation, rail axis and zero, turntable axis and
    /// pivot) fitted to fiducial corners over a sweep of rail stations and turntable angles;
    /// --write puts it into stage.geometry.
    Rig(crate::calibrate_rig::RigArgs),
}

#[derive(Args)]
pub struct CaptureArgs {
    /// Where the views go as PNGs (must not exist).
    #[arg(long)]
    pub out: PathBuf,
    /// Render the board through the configured camera instead of taking frames.
    #[arg(long)]
    pub simulate: bool,
    /// The running pipeline whose camera to use (default: ipc.domain).
    #[arg(long, conflicts_with = "simulate", value_parser = testbed_pipeline::args::domain)]
    pub domain: Option<String>,
    /// Views to collect from the camera.
    #[arg(long, default_value_t = 25)]
    pub views: u32,
    /// Give up after this many frames from the camera.
    #[arg(long, default_value_t = 600)]
    pub max_frames: u32,
}

#[derive(Args)]
pub struct SolveArgs {
    /// The views (PNGs) from `calibrate capture`.
    #[arg(long)]
    pub views: PathBuf,
    /// Write fx, fy, cx, cy, the distortion and the lens lock the views were taken at
    /// (`calibrated_at`) into the config file's camera block.
    #[arg(long)]
    pub write: bool,
}

#[derive(Args)]
pub struct NoiseArgs {
    /// The running pipeline's domain (default: ipc.domain).
    #[arg(long, value_parser = testbed_pipeline::args::domain)]
    pub domain: Option<String>,
    /// Frames to take (a few hundred on the rig).
    #[arg(long, default_value_t = 200)]
    pub frames: u32,
    /// Write the measured value into the config file's estimator.sigma_pixel.
    #[arg(long)]
    pub write: bool,
}

pub fn run(config_path: &Path, config: &Config, cmd: &CalibrateCommand) -> Result<()> {
    match cmd {
        CalibrateCommand::Noise(args) => noise(config_path, config, args),
        CalibrateCommand::Capture(args) => capture(config, args),
        CalibrateCommand::Solve(args) => solve(config_path, config, args),
        CalibrateCommand::Rig(args) => crate::calibrate_rig::run(config_path, config, args),
    }
}

/// A running pipeline's capture service and its stage state, which must be settled: frames
/// are taken at rest.
fn camera_at_rest(
    runner: &Runner,
    config: &Config,
    domain: &str,
) -> Result<(CommandClient<CaptureCommand>, StageState)> {
    let capture = channel::capture_commands(runner.node(), domain)?;
    if capture.number_of_servers() == 0 {
        bail!(
            "no capture daemon on domain {domain}: start the pipeline first (`testbed up \
             --domain {domain} --logs DIR`)"
        );
    }
    let states = channel::stage_state(runner.node(), config, domain)?.receiver()?;
    let st = crate::stage_cmd::current_state(runner, &states, Duration::from_secs(2))?
        .ok_or_else(|| anyhow!("no stage state on domain {domain}"))?;
    if st.settled != 1 {
        bail!("the stage is not parked (settled = 0): home or move it and let it settle first");
    }
    Ok((capture.client()?, st))
}

fn noise(config_path: &Path, config: &Config, args: &NoiseArgs) -> Result<()> {
    if args.frames < 10 {
        bail!("--frames {}: at least 10 for a standard deviation worth writing down", args.frames);
    }
    let domain = args.domain.clone().unwrap_or_else(|| config.ipc.domain.clone());
    let runner = Runner::new(channel::node("calibrate-noise")?)?;
    let (client, st) = camera_at_rest(&runner, config, &domain)?;
    let input = channel::observations(runner.node(), config, &domain)?.receiver()?;
    let _input = runner.waitset.attach_notification(&input.listener)?;
    let _replies = runner.waitset.attach_notification(&client.listener)?;
    let pending = client.send(CaptureCommand {
        station: st.station,
        frames: args.frames,
        ..Default::default()
    })?;
    let mut tracks = Tracks::default();
    let deadline = Instant::now()
        + Duration::from_secs_f64(args.frames as f64 * (config.run.frame_interval_s + 1.0) + 30.0);
    let done = runner.wait_until(deadline, Duration::MAX, || {
        input.take_wakeups()?;
        while let Some(b) = input.receive()? {
            tracks.add_frame(b.payload().observations().iter().map(|o| (o.id, o.u, o.v)));
        }
        if let Some(r) = client.try_reply(&pending)?.filter(|r| r.code != REPLY_OK) {
            bail!("capture refused ({}); see the capture daemon's log", reply_meaning(r.code));
        }
        Ok((tracks.frames() >= args.frames).then_some(()))
    });
    let got = tracks.frames();
    match done {
        Ok(Some(())) => {}
        Ok(None) => bail!("only {got} of {} frames arrived", args.frames),
        Err(e) => return Err(e.context(format!("after {got} frames"))),
    }
    let Some(n) = PixelNoise::of(&tracks) else {
        bail!(
            "no landmark was seen in {:.0}% of the {got} frames: is the body in view and lit?",
            MIN_SEEN * 100.0
        );
    };
    println!(
        "{got} frames at station {} (rail {:.1} mm, light {:.2}): {} landmarks seen in at least \
         {:.0}% of them ({} others left out)",
        st.station,
        st.rail_m * 1e3,
        st.light_level,
        n.landmarks,
        MIN_SEEN * 100.0,
        n.left_out
    );
    println!(
        "per-landmark spread (px): median {:.4}, 90th percentile {:.4}, max {:.4}; pooled per \
         axis {:.4} (config has {})",
        n.median_px, n.p90_px, n.max_px, n.pooled_px, config.estimator.sigma_pixel
    );
    println!(
        "this is the detector's noise at rest; it does not include any bias a corner estimate \
         may carry"
    );
    let pooled = n.pooled_px;
    if args.write {
        edit::set_in_place(config_path, &[("estimator.sigma_pixel", format!("{pooled:.4}"))])?;
        println!("wrote estimator.sigma_pixel: {pooled:.4} into {}", config_path.display());
    }
    Ok(())
}

/// Beside the views of a live capture: the lens and mode the camera was locked to.
const LOCK_FILE: &str = "lens_lock.json";

fn capture(config: &Config, args: &CaptureArgs) -> Result<()> {
    if args.out.exists() {
        bail!("{}: already exists; views are never overwritten", args.out.display());
    }
    let camera = testbed_scene::camera::Camera::from_config(&config.camera);
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut charuco = testbed_vision::charuco::Charuco::new(&config.calibration.board)?;
    let min = config.calibration.min_corners as usize;
    std::fs::create_dir_all(&args.out)?;
    // The board's image, for rendering (drawn before `keep` borrows the detector).
    let px = 400;
    let (texels, tw, th) = charuco.image(px)?;
    let mut seen: Vec<(f32, f32)> = Vec::new();
    let mut kept = 0u32;
    let mut last: Option<(f32, f32)> = None;
    // Keep a view with enough corners whose board has moved since the last one kept (by 3% of
    // the image width): a board held still gives the same view over and over.
    let mut keep = |img: &[u8], seen: &mut Vec<(f32, f32)>, kept: &mut u32| -> Result<bool> {
        let view = charuco.detect(&testbed_vision::frame::borrow_mono8(img, w, h)?)?;
        if view.ids.len() < min {
            return Ok(false);
        }
        let n = view.corners.len() as f32;
        let centre = view.corners.iter().fold((0.0, 0.0), |a, p| (a.0 + p.x / n, a.1 + p.y / n));
        if last.is_some_and(|l| {
            ((l.0 - centre.0).powi(2) + (l.1 - centre.1).powi(2)).sqrt() < 0.03 * w as f32
        }) {
            return Ok(false);
        }
        last = Some(centre);
        seen.extend(view.corners.iter().map(|p| (p.x, p.y)));
        testbed_pipeline::frames_dir::write_png(
            &args.out.join(format!("view_{kept:03}.png")),
            img,
            w as u32,
            h as u32,
        )?;
        *kept += 1;
        println!(
            "view {kept}: {} corners; {}",
            view.ids.len(),
            testbed_vision::charuco::coverage(seen, camera.width, camera.height)
        );
        Ok(true)
    };
    if args.simulate {
        let texture = testbed_sim::board::BoardTexture {
            texels: &texels,
            width: tw,
            height: th,
            texel_m: config.calibration.board.square_m / px as f64,
        };
        let renderer = testbed_sim::board::BoardRenderer::new(&camera, 2);
        let mut img = vec![0u8; w * h];
        for pose in testbed_sim::board::calibration_poses(config) {
            renderer.render(&texture, &pose, 30, &mut img);
            keep(&img, &mut seen, &mut kept)?;
        }
    } else {
        // The live camera, through a running pipeline: one frame per request, half a second
        // apart, while someone moves the printed board through the view. The lens and mode it
        // is locked to go with the views, for `solve --write` to record.
        std::fs::write(
            args.out.join(LOCK_FILE),
            serde_json::to_string_pretty(&config.capture.rpicam.lock)? + "\n",
        )?;
        let domain = args.domain.clone().unwrap_or_else(|| config.ipc.domain.clone());
        let runner = Runner::new(channel::node("calibrate-capture")?)?;
        let (client, st) = camera_at_rest(&runner, config, &domain)?;
        let frames = channel::frames(runner.node(), config, &domain)?.receiver()?;
        let _frames = runner.waitset.attach_notification(&frames.listener)?;
        println!(
            "move the board slowly through the view, tilted, into every corner of the image; \
             Ctrl-C stops"
        );
        let mut taken = 0u32;
        while kept < args.views && taken < args.max_frames {
            let _pending = client.send(CaptureCommand {
                station: st.station,
                frames: 1,
                ..Default::default()
            })?;
            let got = runner
                .wait_until(Instant::now() + Duration::from_secs(10), Duration::MAX, || {
                    frames.take_wakeups()?;
                    let mut got = None;
                    while let Some(sample) = frames.receive()? {
                        keep(sample.payload(), &mut seen, &mut kept)?;
                        got = Some(());
                    }
                    Ok(got)
                })
                .with_context(|| format!("with {kept} views in {}", args.out.display()))?;
            if got.is_none() {
                bail!("no frame from the capture daemon within 10 s");
            }
            taken += 1;
            if !testbed_pipeline::runner::sleep(runner.node(), Duration::from_millis(500)) {
                bail!("interrupted with {kept} views in {}", args.out.display());
            }
        }
        if kept == 0 {
            bail!("no board with at least {min} ChArUco corners in {taken} frames: is the board ({} x {} squares, {}) in view and lit?", config.calibration.board.squares_x, config.calibration.board.squares_y, config.calibration.board.dictionary);
        }
    }
    if kept < config.calibration.min_views {
        bail!(
            "only {kept} views with at least {min} corners (calibration.min_views = {})",
            config.calibration.min_views
        );
    }
    println!(
        "{kept} views in {}; {} (aim for every corner of the image)",
        args.out.display(),
        testbed_vision::charuco::coverage(&seen, camera.width, camera.height)
    );
    Ok(())
}

fn solve(config_path: &Path, config: &Config, args: &SolveArgs) -> Result<()> {
    let (w, h) = (config.camera.width_px, config.camera.height_px);
    let charuco = testbed_vision::charuco::Charuco::new(&config.calibration.board)?;
    let mut files: Vec<PathBuf> = std::fs::read_dir(&args.views)
        .with_context(|| format!("reading {}", args.views.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .collect();
    files.sort();
    let mut img = vec![0u8; (w * h) as usize];
    let mut views = Vec::new();
    for f in &files {
        testbed_pipeline::frames_dir::read_png_into(f, w, h, &mut img)?;
        let v =
            charuco.detect(&testbed_vision::frame::borrow_mono8(&img, w as usize, h as usize)?)?;
        if v.ids.len() >= config.calibration.min_corners as usize {
            views.push(v);
        } else {
            println!("{}: {} corners, left out", f.display(), v.ids.len());
        }
    }
    if views.len() < config.calibration.min_views as usize {
        bail!(
            "{}: {} usable views of {}; calibration.min_views is {}",
            args.views.display(),
            views.len(),
            files.len(),
            config.calibration.min_views
        );
    }
    let k = charuco.calibrate(&views, w, h)?;
    let d = k.dist;
    println!("{} views: fx {:.2} fy {:.2} cx {:.2} cy {:.2} px; k1 {:.5} k2 {:.5} p1 {:.5} p2 {:.5} k3 {:.5}", views.len(), k.fx, k.fy, k.cx, k.cy, d[0], d[1], d[2], d[3], d[4]);
    println!(
        "reprojection RMS {:.3} px ({})",
        k.rms_px,
        if k.rms_px < 0.5 {
            "below 0.5 px: good"
        } else {
            "above 0.5 px: more views, better coverage, or a flatter board"
        }
    );
    println!(
        "config has fx {:.2} fy {:.2} cx {:.2} cy {:.2}",
        config.camera.fx_px, config.camera.fy_px, config.camera.cx_px, config.camera.cy_px
    );
    let lock_file = args.views.join(LOCK_FILE);
    let lock: Option<testbed_config::LensLock> = match std::fs::read_to_string(&lock_file) {
        Ok(text) => Some(
            serde_json::from_str(&text)
                .with_context(|| format!("{}: not a lens lock", lock_file.display()))?,
        ),
        Err(_) => None,
    };
    match &lock {
        Some(l) => println!("views taken at {l}"),
        None => println!("no {LOCK_FILE} with the views (simulated): no lens position to record"),
    }
    if args.write {
        let hfov = 2.0 * (w as f64 / (2.0 * k.fx)).atan().to_degrees();
        edit::set_in_place(
            config_path,
            &[
                ("camera.fx_px", format!("{:.2}", k.fx)),
                ("camera.fy_px", format!("{:.2}", k.fy)),
                ("camera.cx_px", format!("{:.2}", k.cx)),
                ("camera.cy_px", format!("{:.2}", k.cy)),
                (
                    "camera.distortion",
                    format!(
                        "{{ k1: {:.6}, k2: {:.6}, p1: {:.6}, p2: {:.6}, k3: {:.6} }}",
                        d[0], d[1], d[2], d[3], d[4]
                    ),
                ),
                ("camera.hfov_deg", format!("{hfov:.2}")),
                (
                    "camera.calibrated_at",
                    lock.as_ref().map_or("null".into(), |l| {
                        format!("{{ lens_position: {}, mode: \"{}\" }}", l.lens_position, l.mode)
                    }),
                ),
            ],
        )?;
        println!("wrote the camera block of {}", config_path.display());
    }
    Ok(())
}
