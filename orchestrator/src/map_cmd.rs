//! `testbed map build`: the natural map from a fiducial run whose frames were recorded
//! (`testbed run --simulate --record RUN_DIR/frames --out RUN_DIR`). Each frame is cast from
//! the run's estimated pose (the fiducial filter's, good to a fraction of a millimetre) onto
//! the ellipsoid; see `testbed_vision::map_build`. Each light arm setting keeps its own
//! landmarks. On a simulated run the truth is exact, so every landmark is also checked
//! against where its keypoints really are.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use nalgebra::Vector3;
use testbed_config::Config;
use testbed_config::Light;
use testbed_estimator::record::RunRow;
use testbed_pipeline::frames_dir::{read_index, read_png_into};
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::natural_map::{ByLight, NaturalMap, PoseCov, Provenance};
use testbed_scene::rig::Rig;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::map_build::MapBuilder;

#[derive(Args)]
pub struct BuildArgs {
    /// A fiducial run directory (run.csv, config.yaml, manifest.json).
    #[arg(long, value_name = "RUN_DIR")]
    from: PathBuf,
    /// Its recorded frames (default RUN_DIR/frames).
    #[arg(long, value_name = "DIR")]
    frames: Option<PathBuf>,
    /// The map file to write; it must not exist.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
}

/// The run must have seen the body this config describes. Only the sections that matter are
/// read (body, camera, the simulated surface's seed), so a run recorded by an older build,
/// whose config lacks newer fields, still maps.
fn check_same_body(config: &Config, run_config_path: &Path) -> Result<()> {
    let text = std::fs::read_to_string(run_config_path)
        .with_context(|| format!("reading {}", run_config_path.display()))?;
    let v: serde_yaml_ng::Value = serde_yaml_ng::from_str(&text)
        .with_context(|| format!("{}: not YAML", run_config_path.display()))?;
    let body: testbed_config::BodyConfig = serde_yaml_ng::from_value(v["body"].clone())
        .with_context(|| format!("{}: body", run_config_path.display()))?;
    let camera: testbed_config::CameraConfig = serde_yaml_ng::from_value(v["camera"].clone())
        .with_context(|| format!("{}: camera", run_config_path.display()))?;
    let seed = v["simulator"]["render"]["surface_seed"].as_u64();
    if body != config.body
        || camera != config.camera
        || seed != Some(config.simulator.render.surface_seed)
    {
        bail!("{}: the run's body, camera or surface seed differs from this config's; build the map with the config the run used (--config {})", run_config_path.display(), run_config_path.display());
    }
    Ok(())
}

/// The truth-error distribution of a map (mm), for the report.
pub fn truth_quantiles(map: &NaturalMap) -> Option<(f64, f64, f64, usize)> {
    let mut e: Vec<f64> =
        map.landmarks.iter().map(|l| l.truth_error_m * 1e3).filter(|x| x.is_finite()).collect();
    if e.is_empty() {
        return None;
    }
    e.sort_by(f64::total_cmp);
    let q = |f: f64| e[((e.len() - 1) as f64 * f).round() as usize];
    Some((q(0.5), q(0.95), e[e.len() - 1], e.len()))
}

/// A frame's light arm setting (arm, elevation; deg) and where it put the panel in the body
/// frame, as the rig believes it; `None` for a run.csv from before the light's setting was
/// recorded.
fn survey_light(rig: &Rig, distance_m: f64, r: &RunRow) -> Option<((f64, f64), Vector3<f64>)> {
    let light = Light {
        level: r.light_level,
        arm_rad: r.light_arm_deg.to_radians(),
        elevation_rad: r.light_elevation_deg.to_radians(),
    };
    (light.arm_rad.is_finite() && light.elevation_rad.is_finite()).then(|| {
        let at = rig.light_position_body(&light, distance_m, r.turntable_deg.to_radians());
        ((r.light_arm_deg, r.light_elevation_deg), at)
    })
}

pub fn build(config: &Config, args: &BuildArgs) -> Result<()> {
    if args.out.exists() {
        bail!(
            "{}: already exists; a map is never overwritten (choose another --out)",
            args.out.display()
        );
    }
    let run_config_path = args.from.join("config.yaml");
    check_same_body(config, &run_config_path)?;
    let manifest_path = args.from.join("manifest.json");
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&manifest_path)
            .with_context(|| format!("reading {}", manifest_path.display()))?,
    )
    .with_context(|| format!("{}: not JSON", manifest_path.display()))?;
    let simulated =
        manifest["command"].as_array().is_some_and(|c| c.iter().any(|a| a == "--simulate"));
    let frames_dir = args.frames.clone().unwrap_or_else(|| args.from.join("frames"));
    let (w, h) = (config.camera.width_px, config.camera.height_px);
    let index = read_index(&frames_dir, w, h)?;
    let rows = testbed_analysis::read::read_run_csv(&args.from.join("run.csv"))?.rows;
    let by_seq: std::collections::HashMap<u64, &RunRow> =
        rows.iter().map(|r| (r.frame_seq, r)).collect();

    // Keypoints are cast onto the surface as printed: its relief too.
    let body = Body::from_config(&config.body)?.with_relief(&config.body, &config.simulator.render);
    let mut builder = MapBuilder::new(&config.natural, body, Camera::from_config(&config.camera))?;
    let rig = Rig::from_config(&config.stage.geometry);
    let mb = &config.natural.map_build;
    let bar = indicatif::ProgressBar::new(index.len() as u64);
    let mut pixels = vec![0u8; w as usize * h as usize];
    let (mut used, mut skipped) = (0u32, 0u32);
    // The frames added, in order: read again for the landmarks' patches.
    let mut added = Vec::new();
    for f in &index {
        bar.inc(1);
        // A frame is used only with a converged, confident fiducial estimate.
        let Some(r) = by_seq.get(&f.seq).filter(|r| {
            r.starvation == 0
                && r.n_accepted >= config.estimator.starvation.min_accepted
                && r.sig_px.max(r.sig_py).max(r.sig_pz) <= mb.max_pose_sigma_m
        }) else {
            skipped += 1;
            continue;
        };
        read_png_into(&frames_dir.join(&f.file), w, h, &mut pixels)?;
        let mat = borrow_mono8(&pixels, w as usize, h as usize)?;
        let truth = r.truth();
        let light = survey_light(&rig, config.light.distance_m, r);
        builder.add_frame(
            &mat,
            &r.estimate(),
            &PoseCov { p: r.cov_position(), th: r.cov_attitude() },
            simulated.then_some(&truth),
            f.station,
            light.as_ref().map(|(setting, at)| (*setting, at)),
        )?;
        added.push(frames_dir.join(&f.file));
        used += 1;
    }
    bar.finish_and_clear();
    if used == 0 {
        bail!("{}: no frame had a confident estimate (position sigma <= natural.map_build.max_pose_sigma_m = {} m)", args.from.display(), mb.max_pose_sigma_m);
    }
    let counts = builder.counts.clone();
    let landmarks = builder.finish_with_patches(|k| {
        let mut pixels = vec![0u8; w as usize * h as usize];
        read_png_into(&added[k as usize], w, h, &mut pixels)?;
        anyhow::Ok(pixels)
    })?;
    if landmarks.is_empty() {
        bail!("no feature was seen in {} frames of {} stations (natural.map_build); record more stations", mb.min_observations, mb.min_stations);
    }
    let map = NaturalMap {
        provenance: Provenance {
            run: args.from.display().to_string(),
            frames: frames_dir.display().to_string(),
            config_yaml: std::fs::read_to_string(&run_config_path)?,
            built: humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string(),
            testbed_version: env!("CARGO_PKG_VERSION").into(),
            frames_used: used,
            frames_skipped: skipped,
            semi_axes_m: config.body.semi_axes_m,
            surface_seed: simulated.then_some(config.simulator.render.surface_seed),
        },
        landmarks,
    };
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    map.write(&args.out)?;
    println!(
        "{}: {} landmarks from {used} frames ({skipped} skipped); keypoints {}: {} on the surface, {} on or near markers, {} too oblique, {} off the body",
        args.out.display(), map.landmarks.len(), counts.keypoints, counts.surface, counts.marker, counts.oblique, counts.miss
    );
    if config.natural.map_build.triangulate {
        let n = map.landmarks.iter().filter(|l| l.triangulated).count();
        println!("{n} of {} landmarks triangulated (the rest had under {} deg of parallax and stay on the ellipsoid)", map.landmarks.len(), config.natural.map_build.min_parallax_deg);
    }
    print_lights(&map);
    print_patches(&map);
    print_truth(&map);
    Ok(())
}

fn print_patches(map: &NaturalMap) {
    let mut per: Vec<usize> = map.landmarks.iter().map(|l| l.patches.len()).collect();
    per.sort_unstable();
    match map.survey_views().len() {
        0 => println!("no patches: the landmarks are observed at their keypoints (natural.direct does nothing)"),
        n => println!("patches from {n} survey views: median {} per landmark, {} without", per[per.len() / 2], per.iter().take_while(|&&k| k == 0).count()),
    }
}

fn print_lights(map: &NaturalMap) {
    let by = ByLight::new(map);
    match by.settings().count() {
        0 => println!("the survey did not record its light: one set of landmarks for every light"),
        n => println!(
            "surveyed under {n} light arm settings, each with its own landmarks: {}",
            by.settings()
                .map(|((arm, el), m)| format!("{arm}/{el} deg {}", m.len()))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

fn print_truth(map: &NaturalMap) {
    match truth_quantiles(map) {
        Some((median, p95, max, n)) => println!("against the truth ({n} landmarks): median {median:.3} mm, 95% {p95:.3} mm, max {max:.3} mm"),
        None => println!("no truth check: the run was not simulated"),
    }
}

/// `testbed map show FILE`: provenance and statistics of a map.
pub fn show(path: &Path) -> Result<()> {
    let map = NaturalMap::read(path)?;
    let p = &map.provenance;
    println!(
        "{}: {} landmarks, built {} by testbed {} from {} ({} frames used, {} skipped)",
        path.display(),
        map.landmarks.len(),
        p.built,
        p.testbed_version,
        p.run,
        p.frames_used,
        p.frames_skipped
    );
    let mut scatter: Vec<f64> = map.landmarks.iter().map(|l| l.scatter_m * 1e3).collect();
    scatter.sort_by(f64::total_cmp);
    println!(
        "merge scatter: median {:.3} mm; observations per landmark: median {}",
        scatter[scatter.len() / 2],
        {
            let mut o: Vec<u32> = map.landmarks.iter().map(|l| l.observations).collect();
            o.sort();
            o[o.len() / 2]
        }
    );
    print_lights(&map);
    print_patches(&map);
    print_truth(&map);
    Ok(())
}
