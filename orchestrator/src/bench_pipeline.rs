//! `testbed bench pipeline`: the rendered simulation end to end at the configured resolution,
//! capture running back to back at one station, so the pipeline runs as fast as its slowest
//! stage lets it. Reports each stage's time, the throughput, and the pipelining efficiency:
//! throughput against the inverse of the slowest stage's time (1 when the stages overlap
//! perfectly, 1/3 when they run one after another).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use serde::Serialize;
use testbed_config::Config;
use testbed_estimator::record::STAGES;

#[derive(Args)]
pub struct PipelineBenchArgs {
    /// Frames to push through (one station).
    #[arg(long, default_value_t = 60)]
    pub frames: u32,
    /// Stand-off of the station (m).
    #[arg(long, default_value_t = 0.35)]
    pub standoff_m: f64,
    /// Where the run and pipeline.json go (must not exist).
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Serialize)]
struct StageTime {
    stage: &'static str,
    p50_ms: f64,
    p90_ms: f64,
}

#[derive(Debug, Serialize)]
struct PipelineBench {
    frames: usize,
    width_px: u32,
    height_px: u32,
    supersample: u32,
    /// Capture's cycle: the time between consecutive frames leaving the renderer (it renders
    /// back to back, so this is the render time plus the publish).
    capture_cycle_ms: StageTime,
    stages: Vec<StageTime>,
    throughput_fps: f64,
    slowest_stage: &'static str,
    slowest_stage_ms: f64,
    pipelining_efficiency: f64,
}

fn quantiles(mut v: Vec<f64>, stage: &'static str) -> StageTime {
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    StageTime { stage, p50_ms: at(0.5), p90_ms: at(0.9) }
}

pub fn run(config_path: &Path, config: &Config, args: &PipelineBenchArgs) -> Result<()> {
    if args.out.exists() {
        bail!("{}: already exists; choose another --out", args.out.display());
    }
    if args.frames < 3 {
        bail!("--frames: needs at least 3 to measure a rate");
    }
    let mut c = config.clone();
    c.run.stations_m = vec![args.standoff_m];
    c.run.turntable_deg = vec![0.0];
    c.run.light_levels = vec![1.0];
    c.run.frames_per_station = args.frames;
    // Back to back: the capture loop never waits for the interval.
    c.run.frame_interval_s = 1e-6;
    c.run.steady_state_after = c.run.steady_state_after.min(args.frames - 1);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let derived = args.out.join("config.yaml");
    std::fs::write(
        &derived,
        format!(
            "# testbed bench pipeline: {} with one station, frames back to back\n{}",
            config_path.display(),
            serde_yaml_ng::to_string(&c)?
        ),
    )?;
    // What runs is the file, validated like any other (a stand-off off the rail is refused).
    let c = Config::load(&derived)?;
    let opts = crate::supervisor::PipelineOptions {
        domain: format!("bench-pipeline-{}", std::process::id()),
        input: crate::supervisor::Input::Frames {
            source: testbed_pipeline::args::FrameSource::Render,
            replay: None,
        },
        record: None,
        view: None,
        stage: testbed_pipeline::stage::Backend::Sim,
        time_scale: 0.0,
        seed: c.simulator.seed,
        detection: testbed_pipeline::natural::Detection::Aruco,
        initial_seed: None,
    };
    let run_dir = args.out.join("run");
    crate::supervisor::run(&derived, &c, &run_dir, &opts)?;

    let rows = testbed_analysis::read::read_run_csv(&run_dir.join("run.csv"))?.rows;
    let spans: Vec<[u64; 6]> = rows.iter().map(|r| r.stamps().spans()).collect();
    let ms = |ns: u64| ns as f64 * 1e-6;
    let stages: Vec<StageTime> = STAGES
        .iter()
        .enumerate()
        .map(|(k, name)| quantiles(spans.iter().map(|s| ms(s[k])).collect(), name))
        .collect();
    let captured: Vec<u64> = rows.iter().map(|r| r.t_captured_ns).collect();
    let cycle = quantiles(
        captured.windows(2).map(|w| ms(w[1].saturating_sub(w[0]))).collect(),
        "capture cycle",
    );
    let out_ns: Vec<u64> = rows.iter().map(|r| r.t_estimate_out_ns).collect();
    let span_s = (out_ns[out_ns.len() - 1].saturating_sub(out_ns[0])) as f64 * 1e-9;
    let throughput = (rows.len() - 1) as f64 / span_s;
    // The three stages that do work: capture (render), detect, estimate.
    let candidates =
        [("capture", cycle.p50_ms), ("detect", stages[2].p50_ms), ("estimate", stages[4].p50_ms)];
    let (slowest, slowest_ms) =
        candidates.into_iter().fold(("capture", 0.0), |a, b| if b.1 > a.1 { b } else { a });
    let report = PipelineBench {
        frames: rows.len(),
        width_px: c.camera.width_px,
        height_px: c.camera.height_px,
        supersample: c.simulator.render.supersample,
        capture_cycle_ms: cycle,
        stages,
        throughput_fps: throughput,
        slowest_stage: slowest,
        slowest_stage_ms: slowest_ms,
        pipelining_efficiency: throughput * slowest_ms * 1e-3,
    };
    println!(
        "{} frames of {}x{} (supersample {}) at {} m",
        report.frames, report.width_px, report.height_px, report.supersample, args.standoff_m
    );
    println!("{:<26} {:>9} {:>9}", "stage (ms)", "p50", "p90");
    for s in std::iter::once(&report.capture_cycle_ms).chain(&report.stages) {
        println!("{:<26} {:>9.3} {:>9.3}", s.stage, s.p50_ms, s.p90_ms);
    }
    println!(
        "throughput {:.2} frames/s; slowest stage {} at {:.1} ms (at most {:.2} frames/s); pipelining efficiency {:.2}",
        report.throughput_fps, report.slowest_stage, report.slowest_stage_ms, 1e3 / report.slowest_stage_ms, report.pipelining_efficiency
    );
    std::fs::write(args.out.join("pipeline.json"), serde_json::to_string_pretty(&report)?)?;
    println!("wrote {}", args.out.display());
    Ok(())
}
