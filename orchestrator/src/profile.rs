//! `testbed profile`: per-stage latency of a running pipeline, from the stamps every estimate
//! carries (CLOCK_MONOTONIC is system-wide, so each message alone gives every span). It is an
//! observer on `estimates/observed`, the bounded copy: it adds no work to the pipeline, and if
//! it falls behind it loses its oldest samples rather than holding the estimator.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use hdrhistogram::Histogram;
use serde::Serialize;
use testbed_analysis::latency_figures::{distributions, StageDistribution};
use testbed_config::Config;
use testbed_estimator::record::{monotonic_ns, STAGES};
use testbed_ipc_types::PoseEstimate;
use testbed_pipeline::channel;
use testbed_pipeline::runner::{Runner, Woke};
use testbed_pipeline::wire;

#[derive(Args)]
pub struct ProfileArgs {
    /// The pipeline's domain (default: ipc.domain).
    #[arg(long, value_parser = testbed_pipeline::args::domain)]
    pub domain: Option<String>,
    /// Stop after this many estimates (default: until Ctrl-C or --duration).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Stop after this long (e.g. 30s).
    #[arg(long, value_parser = humantime::parse_duration)]
    pub duration: Option<Duration>,
    /// Write latency.csv, latency.json and latency.png / .svg here (must not exist).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Latencies from 1 ns to 100 s at 3 significant digits: constant bounds that hdrhistogram
/// accepts (low >= 1, high >= 2 low, sigfig <= 5), so this cannot fail.
#[allow(clippy::expect_used)]
pub fn latency_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 100_000_000_000, 3).expect("valid histogram bounds")
}

/// The stages of `STAGES`, then the last hop (to this subscriber) and capture to here.
fn stage_names() -> Vec<&'static str> {
    let mut n = STAGES.to_vec();
    n.extend(["estimates transport", "capture to profiler"]);
    n
}

#[derive(Debug, Serialize)]
struct StageReport {
    stage: &'static str,
    frames: u64,
    p50_us: f64,
    p90_us: f64,
    p99_us: f64,
    max_us: f64,
    /// (latency us, fraction at or below) at every recorded value step.
    cdf: Vec<(f64, f64)>,
}

#[derive(Debug, Serialize)]
struct Report {
    domain: String,
    estimates: u64,
    seconds: f64,
    frames_per_second: f64,
    dropped_frames: u64,
    stages: Vec<StageReport>,
}

struct Profile {
    hist: Vec<Histogram<u64>>,
    estimates: u64,
    dropped: u64,
    last_seq: Option<u64>,
    started: Instant,
    first_at: Option<Instant>,
}

impl Profile {
    fn new() -> Self {
        Profile {
            hist: stage_names().iter().map(|_| latency_histogram()).collect(),
            estimates: 0,
            dropped: 0,
            last_seq: None,
            started: Instant::now(),
            first_at: None,
        }
    }

    fn add(&mut self, e: &PoseEstimate, received_ns: u64) {
        let stamps = wire::row_stamps(&e.header.stamps);
        let mut spans = stamps.spans().to_vec();
        spans.extend([
            received_ns.saturating_sub(stamps.t_estimate_out_ns),
            received_ns.saturating_sub(stamps.t_captured_ns),
        ]);
        for (h, ns) in self.hist.iter_mut().zip(spans) {
            h.saturating_record(ns.max(1));
        }
        // Capture numbers frames consecutively: a gap is a frame that never became an estimate.
        if let Some(last) = self.last_seq {
            self.dropped += e.header.seq.saturating_sub(last + 1);
        }
        self.last_seq = Some(e.header.seq);
        self.estimates += 1;
        self.first_at.get_or_insert_with(Instant::now);
    }

    fn seconds(&self) -> f64 {
        self.first_at.map_or(0.0, |t| t.elapsed().as_secs_f64())
    }

    fn report(&self, domain: &str) -> Report {
        let us = |ns: u64| ns as f64 * 1e-3;
        let stages = stage_names()
            .into_iter()
            .zip(&self.hist)
            .map(|(stage, h)| StageReport {
                stage,
                frames: h.len(),
                p50_us: us(h.value_at_quantile(0.5)),
                p90_us: us(h.value_at_quantile(0.9)),
                p99_us: us(h.value_at_quantile(0.99)),
                max_us: us(h.max()),
                cdf: h
                    .iter_recorded()
                    .map(|v| (us(v.value_iterated_to()), v.quantile_iterated_to()))
                    .collect(),
            })
            .collect();
        let s = self.seconds();
        Report {
            domain: domain.into(),
            estimates: self.estimates,
            seconds: s,
            frames_per_second: if s > 0.0 {
                (self.estimates.saturating_sub(1)) as f64 / s
            } else {
                0.0
            },
            dropped_frames: self.dropped,
            stages,
        }
    }
}

fn table(r: &Report) -> String {
    let mut s = format!(
        "testbed/{}: {} estimates in {:.1} s, {:.1} frames/s, {} dropped\n{:<26} {:>10} {:>10} {:>10} {:>10}\n",
        r.domain, r.estimates, r.seconds, r.frames_per_second, r.dropped_frames, "stage (us)", "p50", "p90", "p99", "max"
    );
    for st in &r.stages {
        s += &format!(
            "{:<26} {:>10.1} {:>10.1} {:>10.1} {:>10.1}\n",
            st.stage, st.p50_us, st.p90_us, st.p99_us, st.max_us
        );
    }
    s
}

pub fn run(config: &Config, args: &ProfileArgs) -> Result<()> {
    if let Some(out) = &args.out {
        if out.exists() {
            bail!("{}: already exists; choose another --out", out.display());
        }
    }
    let domain = args.domain.clone().unwrap_or_else(|| config.ipc.domain.clone());
    let runner = Runner::new(channel::node("profile")?)?;
    let estimates = channel::observed_estimates(runner.node(), config, &domain)?;
    if estimates.number_of_publishers() == 0 {
        bail!(
            "no pipeline on domain {domain} (nothing publishes {}); start one with `testbed up` \
             or `testbed run --simulate`",
            estimates.full_name
        );
    }
    let input = estimates.receiver()?;
    let _input = runner.waitset.attach_notification(&input.listener)?;
    // The table refreshes and the duration is checked on this tick, between estimates too.
    let _tick = runner.waitset.attach_interval(Duration::from_millis(100))?;
    let live = std::io::stdout().is_terminal();
    let mut ended = testbed_pipeline::observer::PipelineEnd::new(&estimates);
    let mut p = Profile::new();
    let mut shown = Instant::now();
    loop {
        let running = runner.wait(Duration::MAX, |_| Ok(()))? == Woke::Handled;
        input.take_wakeups()?;
        while let Some(e) = input.receive()? {
            p.add(e.payload(), monotonic_ns());
        }
        if shown.elapsed() >= Duration::from_secs(1) && p.estimates > 0 {
            shown = Instant::now();
            let t = table(&p.report(&domain));
            if live {
                print!("\x1b[2J\x1b[H{t}");
            } else {
                println!("{t}");
            }
        }
        let done = args.frames.is_some_and(|n| p.estimates >= n)
            || args.duration.is_some_and(|d| p.started.elapsed() >= d);
        if !running || done {
            break;
        }
        if ended.check() {
            if let Some(why) = ended.why() {
                tracing::info!("{why}: the profile stops");
            }
            break;
        }
    }
    let report = p.report(&domain);
    print!("{}", table(&report));
    if let Some(out) = &args.out {
        if report.estimates == 0 {
            return Err(anyhow!("no estimates received: nothing to write"));
        }
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        std::fs::write(out.join("latency.json"), serde_json::to_string_pretty(&report)?)?;
        let mut w = csv::Writer::from_path(out.join("latency.csv"))?;
        w.write_record(["stage", "latency_us", "quantile"])?;
        for st in &report.stages {
            for (v, q) in &st.cdf {
                w.write_record([st.stage.to_string(), format!("{v:.3}"), format!("{q:.6}")])?;
            }
        }
        w.flush()?;
        let stages: Vec<StageDistribution> = report
            .stages
            .iter()
            .map(|s| StageDistribution { name: s.stage.to_string(), cdf: s.cdf.clone() })
            .collect();
        distributions(
            &stages,
            &format!("Per-stage latency over {} frames (testbed/{domain})", report.estimates),
            out,
        )?;
        println!("wrote {}", out.display());
    }
    Ok(())
}
