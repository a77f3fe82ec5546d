//! `testbed render`: one simulated frame as a PNG, with the projected landmarks beside it.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use testbed_config::Config;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::landmarks::{visibility, LandmarkMap};

use testbed_sim::scene;
use testbed_vision::markers::marker_bitmaps;

#[derive(Args)]
pub struct RenderArgs {
    /// Rail position from the home switch (m).
    #[arg(long)]
    rail_m: f64,
    /// Turntable angle (deg).
    #[arg(long, default_value_t = 0.0)]
    turntable_deg: f64,
    /// LED level in [0, 1] (default: the first of run.light_levels).
    #[arg(long)]
    light_level: Option<f64>,
    /// The light arm's protractor angle: azimuth from the rail axis about up (deg; default
    /// the first of run.light_arm_deg).
    #[arg(long, allow_hyphen_values = true)]
    light_arm_deg: Option<f64>,
    /// The LED panel's elevation above the horizontal plane through the pivot (deg; default
    /// the first of run.light_elevation_deg).
    #[arg(long, allow_hyphen_values = true)]
    light_elevation_deg: Option<f64>,
    /// Rays per pixel side (default: simulator.render.supersample).
    #[arg(long)]
    supersample: Option<u32>,
    /// Noise seed and frame number.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value_t = 0)]
    frame: u64,
    /// The PNG to write; the landmarks go beside it as <stem>_landmarks.csv.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(config: &Config, args: &RenderArgs) -> Result<()> {
    let mut config = config.clone();
    if let Some(s) = args.supersample {
        config.simulator.render.supersample = s;
    }
    let mut light = config.run.first_light();
    if let Some(level) = args.light_level {
        if !(0.0..=1.0).contains(&level) {
            anyhow::bail!("--light-level {level}: must lie in [0, 1]");
        }
        light.level = level;
    }
    if let Some(az) = args.light_arm_deg {
        if !az.is_finite() {
            anyhow::bail!("--light-arm-deg {az}: must be a finite angle");
        }
        light.arm_rad = az.to_radians();
    }
    if let Some(el) = args.light_elevation_deg {
        if !(-90.0..=90.0).contains(&el) {
            anyhow::bail!("--light-elevation-deg {el}: must lie in [-90, 90] deg");
        }
        light.elevation_rad = el.to_radians();
    }
    let travel = config.stage.rail.travel;
    if !(0.0..=travel).contains(&args.rail_m) {
        anyhow::bail!("--rail-m {}: outside the rail travel [0, {travel}] m", args.rail_m);
    }
    let body = Body::from_config(&config.body)?;
    let markers = marker_bitmaps(config.body.marker_dictionary, body.pads.len())?;
    let mut renderer = scene::renderer(&config, &body, markers)?;
    let sc = scene::scene(
        &config,
        args.rail_m,
        args.turntable_deg.to_radians(),
        &light,
        args.seed,
        args.frame,
    );
    let (w, h) = (renderer.width(), renderer.height());
    let mut pixels = vec![0u8; w * h];
    renderer.render(&sc, &mut pixels)?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    testbed_pipeline::frames_dir::write_png(&args.out, &pixels, w as u32, h as u32)?;

    let camera = Camera::from_config(&config.camera);
    let map = LandmarkMap::from_body(&body);
    let csv_path = args.out.with_file_name(format!(
        "{}_landmarks.csv",
        args.out
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "frame".into())
    ));
    let mut w_csv = csv::Writer::from_path(&csv_path)
        .with_context(|| format!("writing {}", csv_path.display()))?;
    w_csv.write_record(["id", "marker_id", "corner", "u_px", "v_px", "visibility"])?;
    let mut visible = 0;
    for l in map.iter() {
        let (vis, pixel) = visibility(
            &camera,
            &body.ellipsoid,
            &sc.pose,
            l,
            config.simulator.max_incidence_deg.to_radians(),
            0.0,
        );
        visible += (vis == testbed_scene::landmarks::Visibility::Visible) as usize;
        let (u, v) = pixel.map_or((String::new(), String::new()), |p| {
            (format!("{:.4}", p.x), format!("{:.4}", p.y))
        });
        let (marker, corner) = l
            .marker
            .map_or((String::new(), String::new()), |(m, c)| (m.to_string(), c.to_string()));
        w_csv.write_record([l.id.to_string(), marker, corner, u, v, format!("{vis:?}")])?;
    }
    w_csv.flush()?;
    println!(
        "{}: {w}x{h} Mono8; {} ({visible} of {} landmarks visible)",
        args.out.display(),
        csv_path.display(),
        map.len()
    );
    Ok(())
}
