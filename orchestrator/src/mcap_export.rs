//! `testbed export --mcap RUN_DIR`: a finished run's Foxglove channels rebuilt from its
//! run.csv (and the frames it recorded) into RUN_DIR/run.mcap, the same channels a live view
//! serves (`testbed_view::topics`), without the landmark annotations, which only the live
//! pipeline has (`run --record-mcap` records those).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use testbed_config::Config;
use testbed_scene::body::Body;
use testbed_view::foxglove::{Context as FgContext, McapWriter};
use testbed_view::messages::{downsampled, stamp, StageFigures};
use testbed_view::topics::{Static, Topics};

/// The frames directory a run recorded into (`run --record DIR` in its manifest), if it is
/// still there.
fn recorded_frames(run_dir: &Path) -> Option<PathBuf> {
    let origin = crate::run_dir::RunDir::origin(run_dir).ok()?;
    let dir = crate::run_args_of(&origin.command).ok()?.recorded()?.to_path_buf();
    let dir = match (&origin.cwd, dir.is_relative()) {
        (Some(cwd), true) => cwd.join(dir),
        _ => dir,
    };
    dir.join(testbed_pipeline::frames_dir::INDEX).is_file().then_some(dir)
}

/// The run in `run_dir` into its run.mcap, with its frames from `frames` or the directory its
/// command recorded into.
pub fn export(
    config: &Config,
    run_dir: &Path,
    frames: Option<&Path>,
    downsample: usize,
) -> Result<PathBuf> {
    let out = run_dir.join("run.mcap");
    if out.exists() {
        bail!("{}: already exists (a recording is never overwritten)", out.display());
    }
    let data = testbed_analysis::read::read_run_csv(&run_dir.join("run.csv"))?;
    for w in &data.warnings {
        eprintln!("warning: {w}");
    }
    let frames = frames.map(Path::to_path_buf).or_else(|| recorded_frames(run_dir));
    let (w, h) = (config.camera.width_px, config.camera.height_px);
    let index = match &frames {
        Some(dir) => testbed_pipeline::frames_dir::read_index(dir, w, h)?,
        None => vec![],
    };
    let by_seq: std::collections::HashMap<u64, &testbed_pipeline::frames_dir::IndexRow> =
        index.iter().map(|r| (r.seq, r)).collect();
    let ctx = FgContext::new();
    let topics = Topics::new(&ctx, config, downsample)?;
    let mcap = McapWriter::new()
        .context(&ctx)
        .create_new_buffered_file(&out)
        .with_context(|| format!("creating {}", out.display()))?;
    let body = Body::from_config(&config.body)?;
    let first = data.rows.first().map_or(0, |r| r.t_captured_ns);
    topics.log_static(&Static::new(config, &body), first);
    let mut pixels = vec![0u8; w as usize * h as usize];
    let (mut images, mut station, mut begun) = (0usize, None, 0u32);
    let total = testbed_sim::sweep::stations(config).len() as u32;
    for (k, r) in data.rows.iter().enumerate() {
        let t = r.t_captured_ns;
        if let (Some(dir), Some(f)) = (&frames, by_seq.get(&r.frame_seq)) {
            testbed_pipeline::frames_dir::read_png_into(&dir.join(&f.file), w, h, &mut pixels)?;
            topics
                .log_image(&downsampled(&pixels, w as usize, h as usize, downsample, stamp(t)), t);
            images += 1;
        }
        topics.log_row(r);
        if station != Some(r.station) {
            station = Some(r.station);
            begun += 1;
        }
        let s = StageFigures {
            station: r.station,
            rail_m: r.rail_m,
            turntable_deg: r.turntable_deg,
            light_level: r.light_level,
            light_arm_deg: r.light_arm_deg,
            light_elevation_deg: r.light_elevation_deg,
            homed: true,
            settled: true,
            enabled: true,
            stations_begun: begun,
            stations_total: total,
            estimates: k as u64 + 1,
        };
        topics.log_stage(&s, t);
    }
    mcap.close().with_context(|| format!("closing {}", out.display()))?;
    println!(
        "wrote {} ({} estimates, {images} images{})",
        out.display(),
        data.rows.len(),
        match &frames {
            Some(d) => format!(" from {}", d.display()),
            None => ", no frames recorded".into(),
        }
    );
    Ok(out)
}
