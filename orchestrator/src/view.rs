//! `testbed view`: an observer on a running pipeline that serves it to Foxglove over its
//! WebSocket protocol and/or records it into MCAP (see docs/viewer.md).
//!
//! It never holds the pipeline back: it reads only drop-oldest channels (`estimates/observed`,
//! `landmarks/observed`, `frames`, `stage/state`), holds a frame's sample only while it
//! downsamples it, and hands everything to the Foxglove side through a bounded queue that
//! overwrites its oldest entry, where a second thread encodes and logs. The server is
//! read-only by construction: it advertises no capability (no client publish, services,
//! parameters or assets), so what a client sends is refused by the SDK and reaches nothing.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use crossbeam_queue::ArrayQueue;
use testbed_config::Config;
use testbed_estimator::record::{monotonic_ns, RunRow};
use testbed_ipc_types::{landmark_status, FrameHeader, LandmarkView, StageState};
use testbed_pipeline::args::ViewArgs;
use testbed_pipeline::channel;
use testbed_pipeline::runner::{Runner, Woke};
use testbed_pipeline::wire;
use testbed_scene::body::Body;
use testbed_scene::lighting::InView;
use testbed_view::foxglove::messages::RawImage;
use testbed_view::foxglove::websocket::{ChannelView, Client, ServerListener};
use testbed_view::foxglove::{Context as FgContext, McapWriter, WebSocketServer};
use testbed_view::messages::{downsampled, stamp, Drawn, Fate, StageFigures};
use testbed_view::topics::{topic, Static, Topics};

/// What the iceoryx2 side hands the Foxglove side.
enum Item {
    Row(Box<RunRow>),
    Image(RawImage, u64),
    Landmarks(Vec<Drawn>, u64),
    Stage(StageFigures, u64),
}

/// Entries the hand-off holds: a few frames' worth (an image is at most a quarter of a frame).
const QUEUE: usize = 64;

/// Sets a flag when a client subscribes to the rig's scene: it is logged again for them.
struct SceneOnSubscribe(Arc<AtomicBool>);

impl ServerListener for SceneOnSubscribe {
    fn on_subscribe(&self, _client: Client, channel: ChannelView) {
        if channel.topic() == topic::RIG_SCENE {
            self.0.store(true, Ordering::Relaxed);
        }
    }
}

/// What a landmark view becomes on the image: shadowed where a missed landmark is out of the
/// light (`None`: the light's setting is unknown, shadows are not told apart).
fn drawn(
    view: &LandmarkView,
    shadows: Option<&testbed_scene::lighting::Shadows<'_>>,
) -> Vec<Drawn> {
    view.landmarks()
        .iter()
        .map(|l| {
            let fate = match l.status {
                landmark_status::ACCEPTED => Fate::Accepted,
                landmark_status::GATED => Fate::Gated,
                _ if shadows.is_some_and(|s| !s.lit(&l.position.into())) => Fate::Shadowed,
                _ => Fate::Missed,
            };
            let predicted = (l.predicted_u.is_finite() && l.predicted_v.is_finite())
                .then_some([l.predicted_u, l.predicted_v]);
            Drawn { fate, pixel: [l.u, l.v], predicted }
        })
        .collect()
}

/// The Foxglove side: logs what the queue holds until told to stop and the queue is empty.
fn log_loop(
    topics: &Topics,
    scene: &Static,
    queue: &ArrayQueue<Item>,
    resend: &AtomicBool,
    stop: &AtomicBool,
) {
    loop {
        if resend.swap(false, Ordering::Relaxed) {
            topics.log_static(scene, monotonic_ns());
        }
        match queue.pop() {
            Some(Item::Row(r)) => topics.log_row(&r),
            Some(Item::Image(img, t)) => topics.log_image(&img, t),
            Some(Item::Landmarks(d, t)) => topics.log_landmarks(&d, t),
            Some(Item::Stage(s, t)) => topics.log_stage(&s, t),
            None if stop.load(Ordering::Relaxed) => return,
            None => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

fn stage_figures(s: &StageState, begun: u32, total: u32, estimates: u64) -> StageFigures {
    StageFigures {
        station: s.station,
        rail_m: s.rail_m,
        turntable_deg: s.turntable_rad.to_degrees(),
        light_level: s.light_level,
        light_arm_deg: s.light_arm_rad.to_degrees(),
        light_elevation_deg: s.light_elevation_rad.to_degrees(),
        homed: s.homed != 0,
        settled: s.settled != 0,
        enabled: s.enabled != 0,
        stations_begun: begun,
        stations_total: total,
        estimates,
    }
}

pub fn run(config: &Config, args: &ViewArgs) -> Result<()> {
    if let Some(f) = args.record_mcap.as_ref().filter(|f| f.exists()) {
        bail!("{}: already exists; choose another --record-mcap", f.display());
    }
    let domain = &args.domain;
    // Started with a run, the view comes up beside the daemons: give them time.
    channel::require_pipeline(config, domain, Duration::from_secs(30))?;
    // Everything slow first (the relief's bake for the shadows, the body's mesh).
    let body = Body::from_config(&config.body)?;
    let scene = Static::new(config, &body);
    let in_view = InView::new(config, body.with_relief(&config.body, &config.simulator.render));
    let ctx = FgContext::new();
    let topics = Arc::new(Topics::new(&ctx, config, args.downsample)?);
    let resend = Arc::new(AtomicBool::new(true));
    let server = if args.no_listen {
        None
    } else {
        let (host, port) = args
            .listen
            .rsplit_once(':')
            .and_then(|(h, p)| Some((h.to_string(), p.parse::<u16>().ok()?)))
            .with_context(|| format!("--listen {}: expected HOST:PORT", args.listen))?;
        let handle = WebSocketServer::new()
            .name(format!("testbed/{domain}"))
            .context(&ctx)
            .bind(host.clone(), port)
            .listener(Arc::new(SceneOnSubscribe(resend.clone())))
            .start_blocking()
            .with_context(|| format!("serving Foxglove on {}", args.listen))?;
        // Said on stdout (and so in a run's logs/view.log): a test or a person reads it.
        println!("Foxglove view of testbed/{domain} on ws://{host}:{}", handle.port());
        Some(handle)
    };
    let mcap = match &args.record_mcap {
        Some(f) => Some(
            McapWriter::new()
                .context(&ctx)
                .create_new_buffered_file(f)
                .with_context(|| format!("creating {}", f.display()))?,
        ),
        None => None,
    };
    let runner = Runner::new(channel::node("view")?)?;
    let node = runner.node();
    let estimates_channel = channel::observed_estimates(node, config, domain)?;
    let estimates = estimates_channel.receiver()?;
    let landmarks = channel::observed_landmarks(node, config, domain)?.receiver()?;
    let frames = channel::frames(node, config, domain)?.receiver()?;
    let stage = channel::stage_state(node, config, domain)?.receiver()?;
    let _attached = [
        runner.waitset.attach_notification(&estimates.listener)?,
        runner.waitset.attach_notification(&landmarks.listener)?,
        runner.waitset.attach_notification(&stage.listener)?,
    ];
    let _tick = runner.waitset.attach_interval(Duration::from_millis(200))?;

    let queue = Arc::new(ArrayQueue::new(QUEUE));
    let stop = Arc::new(AtomicBool::new(false));
    let logger = {
        let (topics, queue, resend, stop) =
            (topics.clone(), queue.clone(), resend.clone(), stop.clone());
        std::thread::Builder::new()
            .name("foxglove-log".into())
            .spawn(move || log_loop(&topics, &scene, &queue, &resend, &stop))?
    };
    let push = |item: Item| {
        // A full queue: the oldest entry goes, never this side's time.
        let _ = queue.force_push(item);
    };

    let stations_total = testbed_sim::sweep::stations(config).len() as u32;
    let image_every = (args.image_hz > 0.0).then(|| Duration::from_secs_f64(1.0 / args.image_hz));
    let mut next_image = Instant::now();
    let mut recent: VecDeque<FrameHeader> = VecDeque::with_capacity(32);
    let (mut t0, mut last_index, mut lost, mut shown) = (None::<u64>, None::<u64>, 0u64, 0u64);
    let mut estimated = None::<u64>;
    let (mut station, mut begun) = (None::<u32>, 0u32);
    let mut ended = testbed_pipeline::observer::PipelineEnd::new(&estimates_channel);
    loop {
        let woke = runner.wait(Duration::MAX, |_| Ok(()))?;
        estimates.take_wakeups()?;
        landmarks.take_wakeups()?;
        stage.take_wakeups()?;
        while let Some(e) = estimates.receive()? {
            let e = *e.payload();
            if let Some(last) = last_index {
                lost += e.index.saturating_sub(last + 1);
            }
            last_index = Some(e.index);
            let t0 = *t0.get_or_insert(e.header.stamps.captured_ns);
            if station != Some(e.header.station) {
                station = Some(e.header.station);
                begun += 1;
            }
            if recent.len() == recent.capacity() {
                recent.pop_front();
            }
            recent.push_back(e.header);
            estimated = Some(e.header.seq);
            shown += 1;
            push(Item::Row(Box::new(testbed_pipeline::logger::row(config, &e, t0))));
        }
        while let Some(v) = landmarks.receive()? {
            let v = v.payload();
            let Some(h) = recent.iter().rev().find(|h| h.seq == v.seq) else { continue };
            let shadows = in_view.shadows(&wire::light_of_frame(h), h.turntable_rad);
            push(Item::Landmarks(drawn(v, shadows.as_ref()), h.stamps.captured_ns));
        }
        // The image is taken once the pipeline is done with its frame (its estimate is here):
        // never beside the detector. Frames are not woken on; the newest is in the queue.
        let due = image_every.filter(|_| topics.wants_image() && Instant::now() >= next_image);
        if let (Some(every), Some(seq)) = (due, estimated.take()) {
            let mut newest = None;
            while let Some(sample) = frames.receive()? {
                newest = Some(sample);
            }
            if let Some(sample) = newest.filter(|s| s.user_header().seq <= seq) {
                next_image = Instant::now() + every;
                let h = *sample.user_header();
                let (w, ht) = (h.width as usize, h.height as usize);
                let t = h.stamps.captured_ns;
                let img = downsampled(sample.payload(), w, ht, args.downsample, stamp(t));
                drop(sample); // held only while downsampled
                push(Item::Image(img, t));
            }
        }
        if let Some(s) = stage.latest()? {
            push(Item::Stage(stage_figures(&s, begun, stations_total, shown), s.stamp_ns));
        }
        if woke == Woke::Stop || ended.check() {
            if let Some(why) = ended.why() {
                tracing::info!("{why}: the view stops");
            }
            break;
        }
    }
    stop.store(true, Ordering::Relaxed);
    if logger.join().is_err() {
        bail!("the Foxglove logging thread panicked");
    }
    if let Some(handle) = server {
        handle.stop().wait_blocking();
    }
    if let (Some(m), Some(f)) = (mcap, &args.record_mcap) {
        m.close().with_context(|| format!("closing {}", f.display()))?;
        println!("recorded {shown} estimates into {}", f.display());
    }
    if lost > 0 {
        tracing::warn!("the view fell behind and lost {lost} of the estimates (drop oldest)");
    }
    println!("viewed {shown} estimates of testbed/{domain}, {lost} lost");
    Ok(())
}
