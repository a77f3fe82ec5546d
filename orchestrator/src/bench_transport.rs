//! `testbed bench transport`: the same frames through the pipeline's iceoryx2 frames service
//! (zero copy: the publisher writes into the loaned sample, the subscriber reads it in place)
//! and through a Unix domain socket written the usual way (length-prefixed, `write_all` from
//! the frame's buffer, `read_exact` into the receiver's), publisher in this process,
//! subscriber in a child process (`bench transport-peer`).
//!
//! Latency is one way, frame ready at the publisher to frame usable at the subscriber, both
//! stamped on CLOCK_MONOTONIC (system-wide). By default the subscriber waits the way the
//! pipeline does (an iceoryx2 event listener; a blocking read on the socket), so both figures
//! include its wake-up; with `--spin` it busy-polls both (as iceoryx2's own benchmark does),
//! which leaves the transport alone. Each frame is acknowledged on the socket before the next
//! is sent: no queueing.

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use testbed_analysis::latency_figures::TransportSeries;
use testbed_estimator::record::monotonic_ns;
use testbed_ipc_types::{names, FrameHeader};
use testbed_pipeline::channel::{self, Delivery, Spec};
use testbed_pipeline::runner::{Runner, Woke};

/// The frames channel of the bench's own domain: two buffers, as a detector's.
fn bench_spec() -> Spec {
    Spec {
        name: names::FRAMES,
        delivery: Delivery::DropOldest,
        buffers: 2,
        history: 0,
        max_publishers: 1,
    }
}

#[derive(Args, Clone)]
pub struct TransportArgs {
    /// Frame sizes in KiB.
    #[arg(long, value_delimiter = ',', default_values_t = [64usize, 256, 1024, 2048, 4096, 8192])]
    pub sizes_kib: Vec<usize>,
    /// Frames per size and transport (after 20 warm-up frames).
    #[arg(long, default_value_t = 2000)]
    pub frames: usize,
    /// Busy-poll in the subscriber instead of blocking (removes the wake-up from the figures).
    #[arg(long)]
    pub spin: bool,
    /// Wait this long (us, spinning on the clock, touching no memory) after each
    /// acknowledgement before preparing the next frame. Long enough, and every frame finds the
    /// subscriber asleep, as frames 100 ms apart do in the pipeline; at 0 a small frame can
    /// reach it before it has gone to sleep, which a large frame's fill never does, and the
    /// wake-up (20 us on a VM) then looks like a cost of the frame's size (BENCHMARKS.md,
    /// "Transport").
    #[arg(long, default_value_t = 1000)]
    pub gap_us: u64,
    /// Write transport.json, transport.csv and transport.svg / .png here (must not exist).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// The peer's arguments (hidden subcommand).
#[derive(Args, Clone)]
pub struct PeerArgs {
    #[arg(long)]
    pub domain: String,
    #[arg(long)]
    pub socket: PathBuf,
    #[arg(long, value_delimiter = ',')]
    pub sizes_kib: Vec<usize>,
    #[arg(long)]
    pub frames: usize,
    #[arg(long)]
    pub spin: bool,
}

const WARM_UP: usize = 20;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Latency {
    pub transport: String,
    pub size_bytes: usize,
    pub frames: u64,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    pub mean_us: f64,
}

fn latency(transport: &str, size: usize, h: &Histogram<u64>) -> Latency {
    let us = |ns: u64| ns as f64 * 1e-3;
    Latency {
        transport: transport.into(),
        size_bytes: size,
        frames: h.len(),
        p50_us: us(h.value_at_quantile(0.5)),
        p90_us: us(h.value_at_quantile(0.9)),
        p99_us: us(h.value_at_quantile(0.99)),
        max_us: us(h.max()),
        mean_us: h.mean() * 1e-3,
    }
}

/// Fill a frame so the peer can tell it received this frame, whole: every byte is the seq.
/// The frame's content for sequence number `seq`, written into any byte buffer (an ordinary
/// one, or a loaned sample's uninitialized memory).
fn fill<P: testbed_sim::render::OutPixel + Clone>(buf: &mut [P], seq: u64) {
    buf.fill(P::from_u8(seq as u8));
}

fn intact(buf: &[u8], seq: u64, size: usize) -> bool {
    buf.len() == size
        && buf[0] == seq as u8
        && buf[size / 2] == seq as u8
        && buf[size - 1] == seq as u8
}

/// How long the subscriber process may take to start and connect.
const PEER_START: Duration = Duration::from_secs(20);

/// The subscriber's connection: accepted once it connects, or the reason it never will (it
/// exited, naming why on its stderr, or it took longer than `PEER_START`).
fn accept_peer(listener: &UnixListener, peer: &mut std::process::Child) -> Result<UnixStream> {
    listener.set_nonblocking(true)?;
    let started = std::time::Instant::now();
    loop {
        match listener.accept() {
            Ok((stream, _)) => {
                stream.set_nonblocking(false)?;
                return Ok(stream);
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
            Err(e) => return Err(e).context("waiting for the subscriber process"),
        }
        if let Some(status) = peer.try_wait()? {
            bail!("the subscriber process (`bench transport-peer`) exited ({status}) before connecting; its error is above");
        }
        if started.elapsed() > PEER_START {
            let _ = peer.kill();
            bail!("the subscriber process did not connect within {PEER_START:?}");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

pub fn run(args: &TransportArgs) -> Result<()> {
    if let Some(out) = &args.out {
        if out.exists() {
            bail!("{}: already exists; choose another --out", out.display());
        }
    }
    let sizes: Vec<usize> = args.sizes_kib.iter().map(|k| k * 1024).collect();
    let max = *sizes.iter().max().ok_or_else(|| anyhow!("--sizes-kib is empty"))?;
    let domain = format!("bench-{}", std::process::id());
    let node = channel::node("bench-pub")?;
    let frames = channel::Frames::open(&node, &domain, bench_spec())?;
    let sender = frames.sender(max)?;
    let socket = std::env::temp_dir().join(format!("testbed-{domain}.sock"));
    let _ = std::fs::remove_file(&socket);
    let listener =
        UnixListener::bind(&socket).with_context(|| format!("binding {}", socket.display()))?;
    let sizes_arg = args.sizes_kib.iter().map(|k| k.to_string()).collect::<Vec<_>>().join(",");
    let mut peer = Command::new(std::env::current_exe()?)
        .args(["bench", "transport-peer", "--domain", &domain, "--socket"])
        .arg(&socket)
        .args(["--sizes-kib", &sizes_arg, "--frames", &args.frames.to_string()])
        .args(args.spin.then_some("--spin"))
        .stdout(Stdio::piped())
        .spawn()
        .context("starting the subscriber process")?;
    let mut stream = accept_peer(&listener, &mut peer)?;
    let _ = std::fs::remove_file(&socket);
    // The peer connects the socket only after its subscriber exists.
    while frames.number_of_subscribers() < 1 {
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut ack = [0u8; 1];
    let gap = Duration::from_micros(args.gap_us);
    let idle = |since: std::time::Instant| {
        while since.elapsed() < gap {
            std::hint::spin_loop()
        }
    };
    // The publisher's time to write each size's frames (us, mean over the iceoryx2 frames).
    let mut fills: Vec<(usize, f64)> = Vec::new();
    let bar = indicatif::ProgressBar::new((sizes.len() * 2 * (args.frames + WARM_UP)) as u64);
    let mut seq = 0u64;
    let mut acked = std::time::Instant::now();
    for &size in &sizes {
        let mut fill_ns = 0u64;
        for _ in 0..args.frames + WARM_UP {
            idle(acked);
            let mut sample = sender.publisher.loan_slice_uninit(size)?;
            // The camera writes the frame into shared memory; then it is ready.
            let filling = monotonic_ns();
            fill(sample.payload_mut(), seq);
            fill_ns += monotonic_ns() - filling;
            // SAFETY: fill() wrote every byte of the payload.
            let mut sample = unsafe { sample.assume_init() };
            let header = sample.user_header_mut();
            *header = FrameHeader { seq, width: size as u32, height: 1, ..FrameHeader::default() };
            header.stamps.published_ns = monotonic_ns();
            sample.send()?;
            sender.notify()?;
            stream.read_exact(&mut ack).context("the subscriber process stopped acknowledging")?;
            acked = std::time::Instant::now();
            seq += 1;
            bar.inc(1);
        }
        fills.push((size, fill_ns as f64 * 1e-3 / (args.frames + WARM_UP) as f64));
        let mut frame = vec![0u8; size];
        for _ in 0..args.frames + WARM_UP {
            idle(acked);
            fill(&mut frame, seq);
            let mut head = [0u8; 24];
            head[..8].copy_from_slice(&seq.to_le_bytes());
            head[16..].copy_from_slice(&(size as u64).to_le_bytes());
            head[8..16].copy_from_slice(&monotonic_ns().to_le_bytes());
            stream.write_all(&head)?;
            stream.write_all(&frame)?;
            stream.read_exact(&mut ack).context("the subscriber process stopped acknowledging")?;
            acked = std::time::Instant::now();
            seq += 1;
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let mut line = String::new();
    BufReader::new(peer.stdout.take().ok_or_else(|| anyhow!("no stdout from the peer"))?)
        .read_line(&mut line)?;
    let status = peer.wait()?;
    if !status.success() {
        bail!("the subscriber process failed ({status})");
    }
    let results: Vec<Latency> =
        serde_json::from_str(&line).context("reading the subscriber's results")?;
    report(&results, &fills, args, args.out.as_deref())
}

pub fn peer(args: &PeerArgs) -> Result<()> {
    let runner = Runner::new(channel::node("bench-sub")?)?;
    let input = channel::Frames::open(runner.node(), &args.domain, bench_spec())?.receiver()?;
    let _input = runner.waitset.attach_notification(&input.listener)?;
    let mut stream = UnixStream::connect(&args.socket)
        .with_context(|| format!("connecting {}", args.socket.display()))?;
    let mut results = Vec::new();
    let mut seq = 0u64;
    for &kib in &args.sizes_kib {
        let size = kib * 1024;
        let mut h = crate::profile::latency_histogram();
        let mut got = 0;
        while got < args.frames + WARM_UP {
            // Spinning drains the listener's queue so it cannot fill, but never blocks on it.
            if !args.spin && runner.wait(Duration::MAX, |_| Ok(()))? == Woke::Stop {
                bail!("interrupted");
            }
            input.take_wakeups()?;
            while let Some(sample) = input.receive()? {
                let now = monotonic_ns();
                let header = *sample.user_header();
                if !intact(sample.payload(), seq, size) || header.seq != seq {
                    bail!("iceoryx2 frame {seq} of {size} bytes arrived damaged or out of order");
                }
                drop(sample);
                if got >= WARM_UP {
                    h.record(now.saturating_sub(header.stamps.published_ns).max(1))?;
                }
                stream.write_all(&[1])?;
                got += 1;
                seq += 1;
            }
        }
        results.push(latency("iceoryx2", size, &h));

        let mut h = crate::profile::latency_histogram();
        let mut frame = vec![0u8; size];
        stream.set_nonblocking(args.spin)?;
        for i in 0..args.frames + WARM_UP {
            let mut head = [0u8; 24];
            read_all(&mut stream, &mut head)?;
            read_all(&mut stream, &mut frame)?;
            let now = monotonic_ns();
            let word =
                |k: usize| u64::from_le_bytes(head[k * 8..k * 8 + 8].try_into().unwrap_or([0; 8]));
            if word(0) != seq || word(2) as usize != size || !intact(&frame, seq, size) {
                bail!("socket frame {seq} of {size} bytes arrived damaged or out of order");
            }
            if i >= WARM_UP {
                h.record(now.saturating_sub(word(1)).max(1))?;
            }
            write_ack(&mut stream)?;
            seq += 1;
        }
        stream.set_nonblocking(false)?;
        results.push(latency("unix socket", size, &h));
    }
    println!("{}", serde_json::to_string(&results)?);
    Ok(())
}

/// `read_exact` that also works on a non-blocking socket (spinning on WouldBlock).
fn read_all(stream: &mut UnixStream, mut buf: &mut [u8]) -> std::io::Result<()> {
    while !buf.is_empty() {
        match stream.read(buf) {
            Ok(0) => return Err(std::io::ErrorKind::UnexpectedEof.into()),
            Ok(n) => buf = &mut buf[n..],
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted
                ) =>
            {
                std::hint::spin_loop()
            }
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

fn write_ack(stream: &mut UnixStream) -> std::io::Result<()> {
    loop {
        match stream.write(&[1]) {
            Ok(1) => return Ok(()),
            Ok(_) => continue,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted
                ) =>
            {
                std::hint::spin_loop()
            }
            Err(e) => return Err(e),
        }
    }
}

fn report(
    results: &[Latency],
    fills: &[(usize, f64)],
    args: &TransportArgs,
    out: Option<&Path>,
) -> Result<()> {
    let spin = args.spin;
    let fill_us = |size: usize| fills.iter().find(|f| f.0 == size).map_or(f64::NAN, |f| f.1);
    if args.gap_us > 0 {
        println!("each frame prepared {} us after the last acknowledgement", args.gap_us);
    }
    let find =
        |t: &str, size: usize| results.iter().find(|r| r.transport == t && r.size_bytes == size);
    let mut sizes: Vec<usize> = results.iter().map(|r| r.size_bytes).collect();
    sizes.dedup();
    println!(
        "{:>8}  {:>22}  {:>22}  {:>14}  {:>12}",
        "size", "iceoryx2 p50 / p99 us", "socket p50 / p99 us", "socket / iox2", "fill (us)"
    );
    for &s in &sizes {
        if let (Some(i), Some(u)) = (find("iceoryx2", s), find("unix socket", s)) {
            println!(
                "{:>5} KiB  {:>10.1} / {:>9.1}  {:>10.1} / {:>9.1}  {:>13.1}x  {:>12.1}",
                s / 1024,
                i.p50_us,
                i.p99_us,
                u.p50_us,
                u.p99_us,
                u.p50_us / i.p50_us,
                fill_us(s)
            );
        }
    }
    let (Some(&small), Some(&large)) = (sizes.first(), sizes.last()) else { return Ok(()) };
    if let (Some(a), Some(b)) = (find("iceoryx2", small), find("iceoryx2", large)) {
        let flat = b.p50_us / a.p50_us;
        println!(
            "iceoryx2 p50 at {} KiB / at {} KiB: {flat:.2} (target at most 1.5: {})",
            large / 1024,
            small / 1024,
            if flat <= 1.5 { "met" } else { "missed" }
        );
    }
    if let (Some(i), Some(u)) = (find("iceoryx2", 2 << 20), find("unix socket", 2 << 20)) {
        let ratio = u.p50_us / i.p50_us;
        println!(
            "socket / iceoryx2 at 2 MiB: {ratio:.1}x (target at least 20x: {})",
            if ratio >= 20.0 { "met" } else { "missed" }
        );
    }
    if let Some(out) = out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        std::fs::write(out.join("transport.json"), serde_json::to_string_pretty(results)?)?;
        let mut w = csv::Writer::from_path(out.join("transport.csv"))?;
        for r in results {
            w.serialize(r)?;
        }
        w.flush()?;
        let series: Vec<TransportSeries> = ["iceoryx2", "unix socket"]
            .iter()
            .map(|t| TransportSeries {
                name: t.to_string(),
                points: results
                    .iter()
                    .filter(|r| r.transport == *t)
                    .map(|r| (r.size_bytes as f64, r.p50_us, r.p99_us))
                    .collect(),
            })
            .collect();
        let waits = if spin {
            "subscriber busy-polls"
        } else {
            "subscriber woken by an event / a blocking read"
        };
        testbed_analysis::latency_figures::transport(
            &series,
            &format!("One-way frame latency, iceoryx2 (zero copy) and a Unix socket ({waits})"),
            out,
        )?;
        println!("wrote {}", out.display());
    }
    Ok(())
}
