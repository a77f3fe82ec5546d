//! `testbed bench view`: what the Foxglove view costs the pipeline. The same recorded frames
//! are replayed through the pipeline without a viewer and with `testbed view` serving a
//! client (in this process) subscribed to every channel, in alternating pairs on the same
//! machine; the report is capture-to-estimate p50 and p99 of each and their ratio.

use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use serde::Serialize;
use testbed_config::Config;

#[derive(Args)]
pub struct ViewBenchArgs {
    /// A frames directory (`run --record`) matching the config's stations.
    #[arg(long)]
    pub frames: PathBuf,
    /// Pairs of runs (without, with the viewer), alternated.
    #[arg(long, default_value_t = 3)]
    pub pairs: u32,
    /// Where the runs and view.json go (must not exist).
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Serialize)]
struct Side {
    runs: usize,
    frames: usize,
    capture_to_estimate_p50_ms: f64,
    capture_to_estimate_p99_ms: f64,
    /// Messages the client received (0 without the viewer).
    messages_received: u64,
}

#[derive(Debug, Serialize)]
struct ViewBench {
    without_view: Side,
    with_view: Side,
    /// With over without, p50 (target at most 1.05).
    p50_ratio: f64,
    p99_ratio: f64,
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]
}

/// A Foxglove client that subscribes to everything the server advertises and counts what
/// it receives until the server closes.
fn client(log: PathBuf, stop: Arc<AtomicBool>) -> Result<u64> {
    use tungstenite::{ClientRequestBuilder, Message};
    let started = Instant::now();
    let port = loop {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        if let Some(p) = text
            .split("on ws://")
            .nth(1)
            .and_then(|r| r.split_whitespace().next())
            .and_then(|a| a.rsplit_once(':'))
            .and_then(|(_, p)| p.parse::<u16>().ok())
        {
            break p;
        }
        if stop.load(Ordering::Relaxed) || started.elapsed() > Duration::from_secs(60) {
            bail!("{}: the view never said where it listens", log.display());
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let stream = TcpStream::connect(("127.0.0.1", port))?;
    stream.set_read_timeout(Some(Duration::from_millis(200)))?;
    let uri: tungstenite::http::Uri = format!("ws://127.0.0.1:{port}").parse()?;
    let request = ClientRequestBuilder::new(uri).with_sub_protocol("foxglove.sdk.v1");
    let (mut ws, _) = tungstenite::client(request, stream).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut received = 0u64;
    let mut next_id = 1u64;
    loop {
        match ws.read() {
            Ok(Message::Text(t)) => {
                let v: serde_json::Value = serde_json::from_str(&t)?;
                if v["op"] == "advertise" {
                    let subs: Vec<_> = v["channels"]
                        .as_array()
                        .into_iter()
                        .flatten()
                        .map(|c| {
                            next_id += 1;
                            serde_json::json!({ "id": next_id, "channelId": c["id"] })
                        })
                        .collect();
                    let s = serde_json::json!({ "op": "subscribe", "subscriptions": subs });
                    ws.send(Message::text(s.to_string()))?;
                }
            }
            Ok(Message::Binary(_)) => received += 1,
            Ok(Message::Close(_)) => break,
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
            }
            Err(_) => break,
        }
    }
    Ok(received)
}

/// One replay; with the viewer, the client's message count.
fn replay(
    config_path: &Path,
    config: &Config,
    args: &ViewBenchArgs,
    run_dir: &Path,
    view: bool,
) -> Result<(Vec<f64>, u64)> {
    let opts = crate::supervisor::PipelineOptions {
        domain: format!("bench-view-{}", std::process::id()),
        input: crate::supervisor::Input::Frames {
            source: testbed_pipeline::args::FrameSource::Replay,
            replay: Some(args.frames.clone()),
        },
        record: None,
        view: view.then(|| crate::supervisor::View {
            listen: Some("127.0.0.1:0".into()),
            record_mcap: false,
        }),
        stage: testbed_pipeline::stage::Backend::Sim,
        // Stage moves fast, as `make demo` runs them; frames keep their interval.
        time_scale: 0.05,
        seed: config.simulator.seed,
        detection: testbed_pipeline::natural::Detection::Aruco,
        initial_seed: None,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let watcher = view.then(|| {
        let (log, stop) = (run_dir.join("logs/view.log"), stop.clone());
        std::thread::spawn(move || client(log, stop))
    });
    let ran = crate::supervisor::run(config_path, config, run_dir, &opts);
    stop.store(true, Ordering::Relaxed);
    let received = match watcher.map(|w| w.join()) {
        Some(Ok(r)) => r?,
        Some(Err(_)) => bail!("the client thread panicked"),
        None => 0,
    };
    ran?;
    let rows = testbed_analysis::read::read_run_csv(&run_dir.join("run.csv"))?.rows;
    Ok((rows.iter().map(|r| r.stamps().spans()[5] as f64 * 1e-6).collect(), received))
}

pub fn run(config_path: &Path, config: &Config, args: &ViewBenchArgs) -> Result<()> {
    if args.out.exists() {
        bail!("{}: already exists; choose another --out", args.out.display());
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let (mut without, mut with) = ((vec![], 0u64, 0usize), (vec![], 0u64, 0usize));
    for k in 0..args.pairs {
        for view in [false, true] {
            let dir = args.out.join(format!("{}-{k}", if view { "with" } else { "without" }));
            let (lat, received) = replay(config_path, config, args, &dir, view)?;
            let side = if view { &mut with } else { &mut without };
            side.0.extend(lat);
            side.1 += received;
            side.2 += 1;
        }
    }
    let side = |s: &mut (Vec<f64>, u64, usize)| Side {
        runs: s.2,
        frames: s.0.len(),
        capture_to_estimate_p50_ms: quantile(&mut s.0, 0.5),
        capture_to_estimate_p99_ms: quantile(&mut s.0, 0.99),
        messages_received: s.1,
    };
    let (a, b) = (side(&mut without), side(&mut with));
    if b.messages_received == 0 {
        bail!("the client received nothing from the view: nothing was measured");
    }
    let report = ViewBench {
        p50_ratio: b.capture_to_estimate_p50_ms / a.capture_to_estimate_p50_ms,
        p99_ratio: b.capture_to_estimate_p99_ms / a.capture_to_estimate_p99_ms,
        without_view: a,
        with_view: b,
    };
    println!(
        "capture to estimate, {} frames each: without the view p50 {:.3} ms p99 {:.3} ms; with \
         a client on every channel ({} messages) p50 {:.3} ms p99 {:.3} ms; ratio p50 {:.3}, p99 {:.3}",
        report.with_view.frames,
        report.without_view.capture_to_estimate_p50_ms,
        report.without_view.capture_to_estimate_p99_ms,
        report.with_view.messages_received,
        report.with_view.capture_to_estimate_p50_ms,
        report.with_view.capture_to_estimate_p99_ms,
        report.p50_ratio,
        report.p99_ratio
    );
    std::fs::write(args.out.join("view.json"), serde_json::to_string_pretty(&report)?)?;
    println!("wrote {}", args.out.display());
    Ok(())
}
