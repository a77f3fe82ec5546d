//! `testbed calibrate noise`: pixel noise measured, not guessed (calibration step 3). With the
//! stage parked, it has capture take N frames at the current station through the running
//! pipeline, collects detect's observations, and takes each landmark's standard deviation of
//! u and v over the frames. The pooled per-axis value is what `estimator.sigma_pixel` means;
//! `--write` puts it into the config file in place (every other line, comments included, as
//! it was).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::{Args, Subcommand};
use iceoryx2::prelude::*;
use testbed_core::Config;
use testbed_ipc_types::*;
use testbed_pipeline::ipc;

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
    #[arg(long, conflicts_with = "simulate")]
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
    /// Write fx, fy, cx, cy and the distortion into the config file's camera block.
    #[arg(long)]
    pub write: bool,
}

#[derive(Args)]
pub struct NoiseArgs {
    /// The running pipeline's domain (default: ipc.domain).
    #[arg(long)]
    pub domain: Option<String>,
    /// Frames to take (a few hundred on the rig).
    #[arg(long, default_value_t = 200)]
    pub frames: u32,
    /// Write the measured value into the config file's estimator.sigma_pixel.
    #[arg(long)]
    pub write: bool,
}

/// Landmarks seen in fewer than this fraction of the frames are left out (their spread would
/// rest on a handful of samples, and flickering detections are not noise).
const MIN_SEEN: f64 = 0.8;

pub fn run(config_path: &Path, config: &Config, cmd: &CalibrateCommand) -> Result<()> {
    match cmd {
        CalibrateCommand::Noise(args) => noise(config_path, config, args),
        CalibrateCommand::Capture(args) => capture(config, args),
        CalibrateCommand::Solve(args) => solve(config_path, config, args),
    }
}

#[derive(Default)]
struct Track {
    u: Vec<f64>,
    v: Vec<f64>,
}

fn std_dev(x: &[f64]) -> f64 {
    let m = x.iter().sum::<f64>() / x.len() as f64;
    (x.iter().map(|a| (a - m).powi(2)).sum::<f64>() / (x.len() as f64 - 1.0)).sqrt()
}

/// A running pipeline's capture service and its stage state, which must be settled: frames
/// are taken at rest.
fn camera_at_rest(
    node: &Node<ipc::Svc>,
    domain: &str,
) -> Result<(ipc::Commands<CaptureCommand>, StageState)> {
    let capture = ipc::capture_commands(node, domain)?;
    if capture.dynamic_config().number_of_servers() == 0 {
        bail!("no capture daemon on testbed/{domain}: start the pipeline first (`testbed up --domain {domain} --logs DIR`)");
    }
    let state_sub = ipc::stage_state(node, domain)?.subscriber_builder().create()?;
    let st: StageState = ipc::current_stage_state(node, &state_sub, Duration::from_secs(2))?
        .ok_or_else(|| anyhow!("no stage state on testbed/{domain}"))?;
    if st.settled != 1 {
        bail!("the stage is not parked (settled = 0): home or move it and let it settle first");
    }
    Ok((capture, st))
}

fn noise(config_path: &Path, config: &Config, args: &NoiseArgs) -> Result<()> {
    if args.frames < 10 {
        bail!("--frames {}: at least 10 for a standard deviation worth writing down", args.frames);
    }
    let domain = args.domain.clone().unwrap_or_else(|| config.ipc.domain.clone());
    let node = ipc::node("calibrate-noise")?;
    let (capture, st) = camera_at_rest(&node, &domain)?;
    let obs_sub = ipc::observations(&node, &domain, config.ipc.observation_buffers as usize)?
        .subscriber_builder()
        .create()?;
    let obs_listener =
        ipc::event(&node, &domain, names::OBSERVATIONS)?.listener_builder().create()?;
    let client = capture.client_builder().create()?;
    let pending = client.send_copy(CaptureCommand { station: st.station, frames: args.frames })?;
    let mut tracks: BTreeMap<u32, Track> = BTreeMap::new();
    let mut got = 0u32;
    let deadline = Instant::now()
        + Duration::from_secs_f64(args.frames as f64 * (config.run.frame_interval_s + 1.0) + 30.0);
    while got < args.frames {
        if Instant::now() > deadline {
            bail!("only {got} of {} frames arrived", args.frames);
        }
        if !ipc::wake(&node, &obs_listener)? {
            bail!("interrupted after {got} frames");
        }
        while let Some(b) = obs_sub.receive()? {
            got += 1;
            for o in b.payload().observations() {
                let t = tracks.entry(o.id).or_default();
                t.u.push(o.u);
                t.v.push(o.v);
            }
        }
        if let Some(Reply { ok: 0, code, .. }) = pending.receive()?.map(|r| *r.payload()) {
            bail!("capture refused ({}); see the capture daemon's log", reply_meaning(code));
        }
    }
    let steady: Vec<(u32, f64, f64)> = tracks
        .iter()
        .filter(|(_, t)| t.u.len() as f64 >= MIN_SEEN * got as f64)
        .map(|(id, t)| (*id, std_dev(&t.u), std_dev(&t.v)))
        .collect();
    if steady.is_empty() {
        bail!(
            "no landmark was seen in {:.0}% of the {got} frames: is the body in view and lit?",
            MIN_SEEN * 100.0
        );
    }
    // Pooled per-axis standard deviation: the RMS of every landmark's u and v spreads.
    let pooled = (steady.iter().map(|(_, su, sv)| su * su + sv * sv).sum::<f64>()
        / (2 * steady.len()) as f64)
        .sqrt();
    let mut per: Vec<f64> =
        steady.iter().map(|(_, su, sv)| ((su * su + sv * sv) / 2.0).sqrt()).collect();
    per.sort_by(f64::total_cmp);
    println!(
        "{got} frames at station {} (rail {:.1} mm, light {:.2}): {} landmarks seen in at least {:.0}% of them ({} others left out)",
        st.station, st.rail_m * 1e3, st.light_level, steady.len(), MIN_SEEN * 100.0, tracks.len() - steady.len()
    );
    println!(
        "per-landmark spread (px): median {:.4}, 90th percentile {:.4}, max {:.4}; pooled per axis {:.4} (config has {})",
        per[per.len() / 2], per[(per.len() * 9 / 10).min(per.len() - 1)], per[per.len() - 1], pooled, config.estimator.sigma_pixel
    );
    println!("this is the detector's noise at rest; it does not include any bias a corner estimate may carry");
    if args.write {
        edit_config(config_path, "estimator", &[("sigma_pixel", format!("{pooled:.4}"))])?;
        println!("wrote estimator.sigma_pixel: {pooled:.4} into {}", config_path.display());
    }
    Ok(())
}

/// Replace the values of `keys` inside the top-level `section:` block, keeping each line's
/// indentation and comment, and every other line, as they were; the result must still be a
/// valid config before it replaces the file.
fn edit_config(path: &Path, section: &str, keys: &[(&str, String)]) -> Result<()> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut inside = false;
    let mut done = vec![false; keys.len()];
    let lines: Vec<String> = text
        .lines()
        .map(|line| {
            if !line.starts_with(' ') && !line.starts_with('#') && !line.is_empty() {
                inside = line.trim_end() == format!("{section}:");
            }
            let trimmed = line.trim_start();
            for (k, (key, value)) in keys.iter().enumerate() {
                if inside && !done[k] && trimmed.starts_with(&format!("{key}:")) {
                    done[k] = true;
                    let indent = &line[..line.len() - trimmed.len()];
                    // Keep the comment in its column where the new value leaves room.
                    let new = format!("{indent}{key}: {value}");
                    return match line.find(" #").map(|i| i + 1) {
                        Some(hash) => format!(
                            "{new}{}{}",
                            " ".repeat(hash.saturating_sub(new.len()).max(2)),
                            &line[hash..]
                        ),
                        None => new,
                    };
                }
            }
            line.to_string()
        })
        .collect();
    if let Some(k) = done.iter().position(|d| !d) {
        bail!("{}: no {section}.{} line to replace", path.display(), keys[k].0);
    }
    let mut out = lines.join("\n");
    if text.ends_with('\n') {
        out.push('\n');
    }
    Config::parse(&out, path)?;
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}

/// Which cells of a 4 x 4 grid over the image hold a detected corner.
fn cells(corners: &[(f32, f32)], width: u32, height: u32) -> [bool; 16] {
    let mut cells = [false; 16];
    for (x, y) in corners {
        let (i, j) = (((x / width as f32) * 4.0) as usize, ((y / height as f32) * 4.0) as usize);
        cells[j.min(3) * 4 + i.min(3)] = true;
    }
    cells
}

/// Coverage feedback: the fraction of the grid covered, and the image corners still bare
/// (where distortion is largest and a calibration most needs corners).
fn coverage(corners: &[(f32, f32)], width: u32, height: u32) -> String {
    let c = cells(corners, width, height);
    let missing: Vec<&str> =
        [(0, "top-left"), (3, "top-right"), (12, "bottom-left"), (15, "bottom-right")]
            .iter()
            .filter(|(k, _)| !c[*k])
            .map(|(_, n)| *n)
            .collect();
    let covered = c.iter().filter(|x| **x).count() as f64 / 16.0 * 100.0;
    if missing.is_empty() {
        format!("image coverage {covered:.0}%")
    } else {
        format!(
            "image coverage {covered:.0}%; no corners yet at the {} of the image",
            missing.join(", ")
        )
    }
}

fn capture(config: &Config, args: &CaptureArgs) -> Result<()> {
    if args.out.exists() {
        bail!("{}: already exists; views are never overwritten", args.out.display());
    }
    let camera = testbed_core::camera::Camera::from_config(&config.camera);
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
            coverage(seen, camera.width, camera.height)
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
        // apart, while someone moves the printed board through the view.
        let domain = args.domain.clone().unwrap_or_else(|| config.ipc.domain.clone());
        let node = ipc::node("calibrate-capture")?;
        let (capture, st) = camera_at_rest(&node, &domain)?;
        let frames = ipc::frames(&node, &domain, config.ipc.frame_buffers as usize)?
            .subscriber_builder()
            .create()?;
        let listener = ipc::event(&node, &domain, names::FRAMES)?.listener_builder().create()?;
        let client = capture.client_builder().create()?;
        println!("move the board slowly through the view, tilted, into every corner of the image; Ctrl-C stops");
        let mut taken = 0u32;
        while kept < args.views && taken < args.max_frames {
            let _pending = client.send_copy(CaptureCommand { station: st.station, frames: 1 })?;
            let deadline = Instant::now() + Duration::from_secs(10);
            let mut got = false;
            while !got {
                if Instant::now() > deadline {
                    bail!("no frame from the capture daemon within 10 s");
                }
                if !ipc::wake(&node, &listener)? {
                    bail!("interrupted with {kept} views in {}", args.out.display());
                }
                while let Some(sample) = frames.receive()? {
                    keep(sample.payload(), &mut seen, &mut kept)?;
                    got = true;
                }
            }
            taken += 1;
            std::thread::sleep(Duration::from_millis(500));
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
        coverage(&seen, camera.width, camera.height)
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
    if args.write {
        let hfov = 2.0 * (w as f64 / (2.0 * k.fx)).atan().to_degrees();
        edit_config(
            config_path,
            "camera",
            &[
                ("fx_px", format!("{:.2}", k.fx)),
                ("fy_px", format!("{:.2}", k.fy)),
                ("cx_px", format!("{:.2}", k.cx)),
                ("cy_px", format!("{:.2}", k.cy)),
                (
                    "distortion",
                    format!(
                        "{{ k1: {:.6}, k2: {:.6}, p1: {:.6}, p2: {:.6}, k3: {:.6} }}",
                        d[0], d[1], d[2], d[3], d[4]
                    ),
                ),
                ("hfov_deg", format!("{hfov:.2}")),
            ],
        )?;
        println!("wrote the camera block of {}", config_path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writing_sigma_pixel_touches_that_value_only() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("config.yaml");
        let shipped =
            std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../config.yaml"))
                .unwrap();
        std::fs::write(&path, &shipped).unwrap();
        edit_config(&path, "estimator", &[("sigma_pixel", "0.1234".into())]).unwrap();
        let after = std::fs::read_to_string(&path).unwrap();
        let changed: Vec<(&str, &str)> =
            shipped.lines().zip(after.lines()).filter(|(a, b)| a != b).collect();
        assert_eq!(changed.len(), 1, "{changed:?}");
        assert!(
            changed[0].1.trim_start().starts_with("sigma_pixel: 0.1234")
                && changed[0].1.contains("# measure it"),
            "{changed:?}"
        );
        assert_eq!(Config::load(&path).unwrap().estimator.sigma_pixel, 0.1234);
    }
}
