//! Opening the pipeline's services with one set of settings, so whoever comes first (the
//! supervisor, or a daemon started by hand) creates them as every other participant expects.

use std::time::Duration;

use anyhow::{Context, Result};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};
use testbed_ipc_types::{
    names, CaptureCommand, FrameHeader, ObservationBatch, PoseEstimate, Reply, StageCommand,
    StageState,
};

pub type Svc = ipc::Service;
pub type Frames = publish_subscribe::PortFactory<Svc, [u8], FrameHeader>;
pub type PubSub<T> = publish_subscribe::PortFactory<Svc, T, ()>;
pub type Event = event::PortFactory<Svc>;
pub type Commands<Req> = request_response::PortFactory<Svc, Req, (), Reply, ()>;

/// How long a consumer blocks on its listener before checking for shutdown.
pub const WAKE: Duration = Duration::from_millis(100);
/// Cadence of the command servers.
pub const COMMAND_POLL: Duration = Duration::from_millis(2);
/// Subscribers a data service admits: the pipeline's consumer, the logger, the supervisor and
/// tools attached by hand (profiler, recorder, a second logger).
const MAX_SUBSCRIBERS: usize = 8;

/// Block on `listener` until an event or `WAKE`; `false` once a termination signal
/// (SIGINT, SIGTERM) has arrived, which is how a daemon is asked to stop. The wait itself
/// reports the signal as an error, so the node's flag decides which it was.
pub fn wake(node: &Node<Svc>, listener: &iceoryx2::port::listener::Listener<Svc>) -> Result<bool> {
    let waited = listener.timed_wait(|_| {}, WAKE);
    let running = node.wait(Duration::ZERO).is_ok();
    match waited {
        Err(e) if running => Err(anyhow::anyhow!("waiting for events: {e:?}")),
        _ => Ok(running),
    }
}

pub fn node(name: &str) -> Result<Node<Svc>> {
    // iceoryx2 warns at every start that it runs without a config file; that is intended.
    set_log_level(LogLevel::Error);
    NodeBuilder::new()
        .name(&NodeName::new(name).context("node name")?)
        .create::<Svc>()
        .context("creating the iceoryx2 node")
}

fn service_name(domain: &str, name: &str) -> Result<ServiceName> {
    ServiceName::new(&names::service(domain, name))
        .with_context(|| format!("service name for domain {domain:?}"))
}

/// `frames`: Mono8 slices with a FrameHeader. Subscribers hold few buffers: a frame is big
/// and a late detector should drop to the newest, not queue a backlog.
pub fn frames(node: &Node<Svc>, domain: &str, buffers: usize) -> Result<Frames> {
    node.service_builder(&service_name(domain, names::FRAMES)?)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .max_publishers(1)
        .max_subscribers(MAX_SUBSCRIBERS)
        .subscriber_max_buffer_size(buffers)
        .history_size(0)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(true)
        .open_or_create()
        .context("opening testbed/<domain>/frames")
}

fn pubsub<T: std::fmt::Debug + ZeroCopySend>(
    node: &Node<Svc>,
    domain: &str,
    name: &str,
    buffers: usize,
    history: usize,
) -> Result<PubSub<T>> {
    node.service_builder(&service_name(domain, name)?)
        .publish_subscribe::<T>()
        .max_publishers(2)
        .max_subscribers(MAX_SUBSCRIBERS)
        .subscriber_max_buffer_size(buffers)
        .history_size(history)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(false)
        .open_or_create()
        .with_context(|| format!("opening testbed/<domain>/{name}"))
}

pub fn observations(
    node: &Node<Svc>,
    domain: &str,
    buffers: usize,
) -> Result<PubSub<ObservationBatch>> {
    pubsub(node, domain, names::OBSERVATIONS, buffers, 0)
}

/// Estimates are never dropped: a full subscriber buffer blocks the publisher briefly
/// (safe overflow off), so the logger writes every row.
pub fn estimates(node: &Node<Svc>, domain: &str, buffers: usize) -> Result<PubSub<PoseEstimate>> {
    pubsub(node, domain, names::ESTIMATES, buffers, 0)
}

/// History 1: a late subscriber (capture, logger) gets the current stage state at once.
pub fn stage_state(node: &Node<Svc>, domain: &str) -> Result<PubSub<StageState>> {
    pubsub(node, domain, names::STAGE_STATE, 4, 1)
}

pub type StageStateSubscriber = iceoryx2::port::subscriber::Subscriber<Svc, StageState, ()>;

/// The newest stage state the subscriber holds, if any (older ones are drained).
pub fn latest_stage_state(sub: &StageStateSubscriber) -> Result<Option<StageState>> {
    let mut last = None;
    while let Some(s) = sub.receive()? {
        last = Some(*s.payload());
    }
    Ok(last)
}

/// The current stage state for a new subscriber: the stage daemon hands over its history
/// sample on its next wake, so wait for it up to `timeout`.
pub fn current_stage_state(
    node: &Node<Svc>,
    sub: &StageStateSubscriber,
    timeout: Duration,
) -> Result<Option<StageState>> {
    let started = std::time::Instant::now();
    let mut state = None;
    while state.is_none() && started.elapsed() < timeout {
        node.wait(Duration::from_millis(10))
            .map_err(|_| anyhow::anyhow!("interrupted (SIGINT or SIGTERM)"))?;
        state = latest_stage_state(sub)?;
    }
    Ok(state)
}

/// The event service that accompanies a data service of the same name.
pub fn event(node: &Node<Svc>, domain: &str, name: &str) -> Result<Event> {
    node.service_builder(&service_name(domain, name)?)
        .event()
        .open_or_create()
        .with_context(|| format!("opening the event testbed/<domain>/{name}"))
}

pub fn stage_commands(node: &Node<Svc>, domain: &str) -> Result<Commands<StageCommand>> {
    node.service_builder(&service_name(domain, names::STAGE_COMMAND)?)
        .request_response::<StageCommand, Reply>()
        .open_or_create()
        .context("opening testbed/<domain>/stage/command")
}

pub fn capture_commands(node: &Node<Svc>, domain: &str) -> Result<Commands<CaptureCommand>> {
    node.service_builder(&service_name(domain, names::CAPTURE_COMMAND)?)
        .request_response::<CaptureCommand, Reply>()
        .open_or_create()
        .context("opening testbed/<domain>/capture/command")
}

/// A pose to the wire and back.
pub fn to_wire(p: &testbed_core::geometry::Pose) -> testbed_ipc_types::WirePose {
    let q = p.q.quaternion();
    testbed_ipc_types::WirePose { p: [p.p.x, p.p.y, p.p.z], q: [q.w, q.i, q.j, q.k] }
}

pub fn from_wire(w: &testbed_ipc_types::WirePose) -> testbed_core::geometry::Pose {
    testbed_core::geometry::Pose::new(
        nalgebra::Vector3::from(w.p),
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            w.q[0], w.q[1], w.q[2], w.q[3],
        )),
    )
}

/// The wire stamps as the record's (same fields, CSV names).
pub fn row_stamps(s: &testbed_ipc_types::Stamps) -> testbed_core::record::Stamps {
    testbed_core::record::Stamps {
        t_captured_ns: s.captured_ns,
        t_published_ns: s.published_ns,
        t_detect_in_ns: s.detect_in_ns,
        t_detect_out_ns: s.detect_out_ns,
        t_estimate_in_ns: s.estimate_in_ns,
        t_estimate_out_ns: s.estimate_out_ns,
    }
}
