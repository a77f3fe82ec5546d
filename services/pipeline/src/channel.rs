//! The pipeline's services, each opened in one place with every QoS choice it needs.
//!
//! A [`Channel`] is a publish-subscribe service and the event service of the same name,
//! bundled as iceoryx2's `event_based_communication` example does: a [`Sender`] publishes and
//! then notifies, a [`Receiver`] attaches its listener to the daemon's WaitSet and drains its
//! subscriber on every wake. A [`Commands`] service is request-response with an event for
//! requests and one for replies, so neither side polls.
//!
//! Delivery is chosen per channel here and nowhere else ([`Delivery`]): the estimator's input
//! and the run's own record never drop a sample; frames and the stage state are streams whose
//! newest sample is the one that matters.

use std::fmt::Debug;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::Builder as PubSubBuilder;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::builder::request_response::{
    RequestResponseCreateError, RequestResponseOpenError, RequestResponseOpenOrCreateError,
};
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};
use testbed_config::Config;
use testbed_ipc_types::{
    names, CaptureCommand, FrameHeader, LandmarkView, ObservationBatch, PoseEstimate, Reply,
    StageCommand, StageState,
};

pub type Svc = ipc::Service;

/// Event id a listener receives when a notifier of its service was found dead (its process
/// died without dropping it), so a consumer can say its producer is gone.
pub const NOTIFIER_DEAD: EventId = EventId::new(255);
/// Event id of a sender's "new sample" notification.
const NEW_DATA: EventId = EventId::new(1);

/// Subscribers a data service admits: the pipeline's consumer, the logger, the supervisor and
/// tools attached by hand (profiler, recorder, a second logger).
const MAX_SUBSCRIBERS: usize = 8;

/// What a publisher does when a subscriber's buffer is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// The publisher waits until the subscriber has room: nothing is ever dropped, and a
    /// subscriber that stops draining holds the publisher.
    Lossless,
    /// The oldest sample in the full buffer is overwritten: a late consumer gets the newest.
    DropOldest,
}

/// One channel's service settings.
#[derive(Debug, Clone, Copy)]
pub struct Spec {
    pub name: &'static str,
    pub delivery: Delivery,
    /// Per-subscriber buffer.
    pub buffers: usize,
    /// Samples a late subscriber receives on connecting.
    pub history: usize,
    pub max_publishers: usize,
}

/// Every data channel of the pipeline, with its settings from config.
pub mod spec {
    use super::*;

    /// Mono8 frames with a FrameHeader. A late detector drops to the newest frame rather than
    /// queueing a backlog of large samples.
    pub fn frames(c: &Config) -> Spec {
        Spec {
            name: names::FRAMES,
            delivery: Delivery::DropOldest,
            buffers: c.ipc.frame_buffers as usize,
            history: 0,
            max_publishers: 1,
        }
    }

    /// The estimator's input: lossless. Detect or the direct simulator publishes.
    pub fn observations(c: &Config) -> Spec {
        Spec {
            name: names::OBSERVATIONS,
            delivery: Delivery::Lossless,
            buffers: c.ipc.observation_buffers as usize,
            history: 0,
            max_publishers: 2,
        }
    }

    /// The run's record: lossless, so the logger writes every row.
    pub fn estimates(c: &Config) -> Spec {
        Spec {
            name: names::ESTIMATES,
            delivery: Delivery::Lossless,
            buffers: c.ipc.estimate_buffers as usize,
            history: 0,
            max_publishers: 2,
        }
    }

    /// What observers attached by hand (a second logger, the profiler) read: the estimates
    /// again, bounded. One that stops draining loses its oldest samples, never the pipeline's
    /// time; it counts them by `PoseEstimate::index`.
    pub fn observed_estimates(c: &Config) -> Spec {
        Spec {
            name: names::ESTIMATES_OBSERVED,
            delivery: Delivery::DropOldest,
            buffers: c.ipc.estimate_buffers as usize,
            history: 0,
            max_publishers: 2,
        }
    }

    /// Each frame's landmarks as the filter saw them, for a viewer: published only while
    /// something subscribes, and a few deep (64 KiB each; a viewer shows the newest).
    pub fn observed_landmarks(_: &Config) -> Spec {
        Spec {
            name: names::LANDMARKS_OBSERVED,
            delivery: Delivery::DropOldest,
            buffers: 4,
            history: 0,
            max_publishers: 2,
        }
    }

    /// History 1: a late subscriber (capture, logger, a bench tool) gets the current state at
    /// once; only the newest state matters.
    pub fn stage_state(_: &Config) -> Spec {
        Spec {
            name: names::STAGE_STATE,
            delivery: Delivery::DropOldest,
            buffers: 4,
            history: 1,
            max_publishers: 1,
        }
    }
}

/// The iceoryx2 node of a daemon or tool.
pub fn node(name: &str) -> Result<Node<Svc>> {
    // iceoryx2 warns at every start that it runs without a config file; that is intended.
    set_log_level(LogLevel::Error);
    remove_unfinished_services(&[Unfinished::Dynamic, Unfinished::Static]);
    NodeBuilder::new()
        .name(&NodeName::new(name).context("node name")?)
        .create::<Svc>()
        .context("creating the iceoryx2 node")
}

/// Remove what killed creators left unfinished of these kinds, saying so.
fn remove_unfinished_services(kinds: &[Unfinished]) {
    for &kind in kinds {
        let dir = match kind {
            Unfinished::Dynamic => PathBuf::from(SHM_DIR),
            Unfinished::Static => PathBuf::from(
                iceoryx2::config::Config::global_config().global.service_dir().to_string(),
            ),
        };
        for path in remove_unfinished(&dir, kind, UNFINISHED_AGE) {
            tracing::warn!(
                "removed {}: a service's {} that a process killed while creating it left \
                 unfinished (iceoryx2 0.10 would wait on it forever, or refuse the service as \
                 hanging in creation)",
                path.display(),
                kind.what()
            );
        }
    }
}

/// An open-or-create error that says the service hangs in creation.
trait HangsInCreation {
    fn hangs(&self) -> bool;
}

impl HangsInCreation for PublishSubscribeOpenOrCreateError {
    fn hangs(&self) -> bool {
        matches!(
            self,
            Self::PublishSubscribeOpenError(PublishSubscribeOpenError::HangsInCreation)
                | Self::PublishSubscribeCreateError(PublishSubscribeCreateError::HangsInCreation)
        )
    }
}

impl HangsInCreation for EventOpenOrCreateError {
    fn hangs(&self) -> bool {
        matches!(self, Self::EventOpenError(EventOpenError::HangsInCreation))
    }
}

impl HangsInCreation for RequestResponseOpenOrCreateError {
    fn hangs(&self) -> bool {
        matches!(
            self,
            Self::RequestResponseOpenError(RequestResponseOpenError::HangsInCreation)
                | Self::RequestResponseCreateError(RequestResponseCreateError::HangsInCreation)
        )
    }
}

/// Open or create a service past a creation that a killed process left unfinished: while the
/// service hangs in creation, wait for its static config to age past [`UNFINISHED_AGE`] (a
/// live creator finishes within microseconds), remove it and try again.
fn past_unfinished<T, E: HangsInCreation>(
    name: &str,
    mut open: impl FnMut() -> Result<T, E>,
) -> Result<T, E> {
    let until = std::time::Instant::now() + UNFINISHED_AGE + std::time::Duration::from_secs(2);
    let mut said = false;
    loop {
        match open() {
            Err(e) if e.hangs() && std::time::Instant::now() < until => {
                if !said {
                    tracing::warn!(
                        "{name} hangs in creation; waiting up to {UNFINISHED_AGE:?} for the \
                         creation to end or to be found abandoned"
                    );
                    said = true;
                }
                std::thread::sleep(std::time::Duration::from_millis(250));
                remove_unfinished_services(&[Unfinished::Static]);
            }
            other => return other,
        }
    }
}

/// Where POSIX shared memory lives on Linux.
const SHM_DIR: &str = "/dev/shm";
const SEGMENT_PREFIX: &str = "iox2_";
/// A creator finishes what it created microseconds after creating it: one this old and
/// still unfinished has no creator left.
const UNFINISHED_AGE: std::time::Duration = std::time::Duration::from_secs(10);

/// What a process SIGKILLed while creating a service can leave behind.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Unfinished {
    /// A dynamic-config segment (in /dev/shm) created and never sized: empty and still
    /// write-only (iceoryx2 grants read once it is initialized). iceoryx2 0.10 then spins
    /// forever opening it while cleaning up the dead process's node (`MappingSizeIsZero` is
    /// retried without its timeout): every later node creation on the machine hangs.
    Dynamic,
    /// A static config (in iceoryx2's service directory) written and never unlocked: still
    /// owner-writable (unlocked, it is read-only). Every later open or create of that service
    /// fails as `HangsInCreation`. Nothing else of the service exists yet at that point (its
    /// dynamic config is created after the unlock).
    Static,
}

impl Unfinished {
    fn suffix(self) -> &'static str {
        match self {
            Unfinished::Dynamic => ".dynamic",
            Unfinished::Static => ".service",
        }
    }

    fn what(self) -> &'static str {
        match self {
            Unfinished::Dynamic => "shared memory",
            Unfinished::Static => "static config",
        }
    }

    /// Whether a file of this kind, with these permission bits and length, is unfinished.
    fn is_unfinished(self, mode: u32, len: u64) -> bool {
        match self {
            Unfinished::Dynamic => len == 0 && mode & 0o444 == 0,
            Unfinished::Static => mode & 0o222 != 0,
        }
    }
}

/// Remove the services' files of `kind` in `dir` that are unfinished and older than
/// `min_age`. Returns what was removed.
pub fn remove_unfinished(
    dir: &Path,
    kind: Unfinished,
    min_age: std::time::Duration,
) -> Vec<PathBuf> {
    use std::os::unix::fs::PermissionsExt;
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let now = std::time::SystemTime::now();
    let unfinished = |e: &std::fs::DirEntry| {
        let name = e.file_name();
        let name = name.to_string_lossy();
        let Ok(meta) = e.metadata() else { return false };
        let age = meta.modified().ok().and_then(|m| now.duration_since(m).ok());
        name.starts_with(SEGMENT_PREFIX)
            && name.ends_with(kind.suffix())
            && meta.is_file()
            && kind.is_unfinished(meta.permissions().mode(), meta.len())
            && age.is_some_and(|a| a >= min_age)
    };
    entries
        .flatten()
        .filter(unfinished)
        .map(|e| e.path())
        .filter(|p| std::fs::remove_file(p).is_ok())
        .collect()
}

fn service_name(domain: &str, name: &str) -> Result<ServiceName> {
    let full = names::service(domain, name);
    ServiceName::new(&full).with_context(|| format!("service name {full:?}"))
}

fn open_event(node: &Node<Svc>, domain: &str, name: &str) -> Result<event::PortFactory<Svc>> {
    let service = service_name(domain, name)?;
    past_unfinished(service.as_str(), || {
        node.service_builder(&service).event().notifier_dead_event(NOTIFIER_DEAD).open_or_create()
    })
    .with_context(|| format!("opening the event {}", names::service(domain, name)))
}

/// A publish-subscribe service of `Payload` (a fixed-size message, or `[u8]` for frames) with
/// a user header, and its event service.
pub struct Channel<
    Payload: Debug + IceoryxSend + ?Sized + 'static,
    Header: Debug + ZeroCopySend = (),
> {
    pub spec: Spec,
    /// `testbed/<domain>/<name>`, for messages.
    pub full_name: String,
    pub data: publish_subscribe::PortFactory<Svc, Payload, Header>,
    event: event::PortFactory<Svc>,
}

pub type Frames = Channel<[u8], FrameHeader>;

impl<Payload: Debug + IceoryxSend + ?Sized + 'static, Header: Debug + ZeroCopySend>
    Channel<Payload, Header>
{
    /// Open (or create, with `spec`'s settings) the channel in `domain`.
    fn with_builder(
        node: &Node<Svc>,
        domain: &str,
        spec: Spec,
        data: impl Fn(
            &ServiceName,
        ) -> Result<
            publish_subscribe::PortFactory<Svc, Payload, Header>,
            PublishSubscribeOpenOrCreateError,
        >,
    ) -> Result<Self> {
        let full_name = names::service(domain, spec.name);
        let service = service_name(domain, spec.name)?;
        let data = past_unfinished(&full_name, || data(&service))
            .with_context(|| format!("opening {full_name}"))?;
        let event = open_event(node, domain, spec.name)?;
        Ok(Channel { spec, full_name, data, event })
    }

    pub fn receiver(&self) -> Result<Receiver<Payload, Header>> {
        let subscriber = self
            .data
            .subscriber_builder()
            .create()
            .with_context(|| format!("subscribing to {}", self.full_name))?;
        let listener = self.event.listener_builder().create()?;
        Ok(Receiver { subscriber, listener, name: self.full_name.clone() })
    }

    fn sender_from(
        &self,
        publisher: Publisher<Svc, Payload, Header>,
    ) -> Result<Sender<Payload, Header>> {
        let notifier = self.event.notifier_builder().default_event_id(NEW_DATA).create()?;
        Ok(Sender { publisher, notifier })
    }

    pub fn number_of_publishers(&self) -> usize {
        self.data.dynamic_config().number_of_publishers()
    }

    pub fn number_of_subscribers(&self) -> usize {
        self.data.dynamic_config().number_of_subscribers()
    }

    /// Publishers of processes alive (see [`Alive`]).
    pub fn live_publishers(&self, alive: &Alive) -> usize {
        let mut n = 0;
        self.data.dynamic_config().list_publishers(|p| alive.count(&p.node_id, &mut n));
        n
    }

    /// Subscribers of processes alive (see [`Alive`]).
    pub fn live_subscribers(&self, alive: &Alive) -> usize {
        let mut n = 0;
        self.data.dynamic_config().list_subscribers(|p| alive.count(&p.node_id, &mut n));
        n
    }
}

/// The nodes whose processes are alive, as iceoryx2 tells them apart. A process that died
/// leaves its ports in every service until its node is cleaned up, which another process may
/// be in the middle of: counted, a dead owner's publisher stands in for a daemon still
/// starting.
pub struct Alive(std::collections::HashSet<iceoryx2::identifiers::UniqueNodeId>);

impl Alive {
    pub fn now() -> Result<Self> {
        let mut alive = std::collections::HashSet::new();
        Node::<Svc>::list(iceoryx2::config::Config::global_config(), |state| {
            if matches!(state, NodeState::Alive(_)) {
                alive.insert(*state.node_id());
            }
            CallbackProgression::Continue
        })
        .map_err(|e| anyhow::anyhow!("listing iceoryx2's nodes: {e:?}"))?;
        Ok(Alive(alive))
    }

    fn count(
        &self,
        node: &iceoryx2::identifiers::UniqueNodeId,
        n: &mut usize,
    ) -> CallbackProgression {
        *n += self.0.contains(node) as usize;
        CallbackProgression::Continue
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Channel<T> {
    pub fn open_fixed(node: &Node<Svc>, domain: &str, spec: Spec) -> Result<Self> {
        Self::with_builder(node, domain, spec, |name| {
            configured(node.service_builder(name).publish_subscribe::<T>(), &spec).open_or_create()
        })
    }

    pub fn sender(&self) -> Result<Sender<T>> {
        let publisher = self
            .data
            .publisher_builder()
            .backpressure_strategy(backpressure(self.spec.delivery))
            .create()
            .with_context(|| format!("publishing on {}", self.full_name))?;
        self.sender_from(publisher)
    }
}

/// A publish-subscribe service builder with `spec`'s settings, the same for every channel.
/// Subscribers may borrow two samples: the viewer keeps the newest frame it has drained to
/// while it receives the next.
fn configured<P: Debug + IceoryxSend + ?Sized, H: Debug + ZeroCopySend>(
    b: PubSubBuilder<P, H, Svc>,
    spec: &Spec,
) -> PubSubBuilder<P, H, Svc> {
    b.max_publishers(spec.max_publishers)
        .max_subscribers(MAX_SUBSCRIBERS)
        .subscriber_max_buffer_size(spec.buffers)
        .history_size(spec.history)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(spec.delivery == Delivery::DropOldest)
}

/// What a publisher does when a subscriber's buffer is full, by the channel's delivery.
fn backpressure(d: Delivery) -> BackpressureStrategy {
    match d {
        Delivery::Lossless => BackpressureStrategy::RetryUntilDelivered,
        // Not consulted with safe overflow (the oldest is overwritten), but stated.
        Delivery::DropOldest => BackpressureStrategy::DiscardData,
    }
}

impl Frames {
    /// The frames publisher: one static allocation sized for `max_len` bytes, so it never
    /// reallocates, and one loan at a time (the frame being written).
    pub fn sender(&self, max_len: usize) -> Result<Sender<[u8], FrameHeader>> {
        let publisher = self
            .data
            .publisher_builder()
            .backpressure_strategy(backpressure(self.spec.delivery))
            .initial_max_slice_len(max_len)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(1)
            .create()
            .with_context(|| format!("publishing on {}", self.full_name))?;
        self.sender_from(publisher)
    }

    pub fn open(node: &Node<Svc>, domain: &str, spec: Spec) -> Result<Self> {
        Self::with_builder(node, domain, spec, |name| {
            configured(
                node.service_builder(name).publish_subscribe::<[u8]>().user_header::<FrameHeader>(),
                &spec,
            )
            .open_or_create()
        })
    }
}

/// The pipeline's fixed-size channels.
pub type Observations = Channel<ObservationBatch>;
pub type Estimates = Channel<PoseEstimate>;
pub type StageStates = Channel<StageState>;
pub type Landmarks = Channel<LandmarkView>;

pub fn frames(node: &Node<Svc>, config: &Config, domain: &str) -> Result<Frames> {
    Frames::open(node, domain, spec::frames(config))
}

pub fn observations(node: &Node<Svc>, config: &Config, domain: &str) -> Result<Observations> {
    Channel::open_fixed(node, domain, spec::observations(config))
}

pub fn estimates(node: &Node<Svc>, config: &Config, domain: &str) -> Result<Estimates> {
    Channel::open_fixed(node, domain, spec::estimates(config))
}

pub fn observed_estimates(node: &Node<Svc>, config: &Config, domain: &str) -> Result<Estimates> {
    Channel::open_fixed(node, domain, spec::observed_estimates(config))
}

pub fn observed_landmarks(node: &Node<Svc>, config: &Config, domain: &str) -> Result<Landmarks> {
    Channel::open_fixed(node, domain, spec::observed_landmarks(config))
}

pub fn stage_state(node: &Node<Svc>, config: &Config, domain: &str) -> Result<StageStates> {
    Channel::open_fixed(node, domain, spec::stage_state(config))
}

/// Publishes and notifies.
pub struct Sender<
    Payload: Debug + IceoryxSend + ?Sized + 'static,
    Header: Debug + ZeroCopySend = (),
> {
    pub publisher: Publisher<Svc, Payload, Header>,
    notifier: Notifier<Svc>,
}

impl<Payload: Debug + IceoryxSend + ?Sized + 'static, Header: Debug + ZeroCopySend>
    Sender<Payload, Header>
{
    /// Wake the receivers (after a sample was sent).
    pub fn notify(&self) -> Result<()> {
        self.notifier.notify()?;
        Ok(())
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Sender<T> {
    pub fn send(&self, value: T) -> Result<()> {
        self.publisher.send_copy(value)?;
        self.notify()
    }
}

/// Receives, with the listener a WaitSet wakes on.
pub struct Receiver<
    Payload: Debug + IceoryxSend + ?Sized + 'static,
    Header: Debug + ZeroCopySend = (),
> {
    pub subscriber: Subscriber<Svc, Payload, Header>,
    pub listener: Listener<Svc>,
    name: String,
}

impl<Payload: Debug + IceoryxSend + ?Sized + 'static, Header: Debug + ZeroCopySend>
    Receiver<Payload, Header>
{
    /// Consume the pending notifications, so the WaitSet sleeps again until the next one;
    /// a publisher whose process died (iceoryx2 found its node dead) is said in the log.
    pub fn take_wakeups(&self) -> Result<()> {
        self.wakeups(None)
    }

    /// Sleep until a notification arrives or `timeout` passes, then consume them as
    /// `take_wakeups` does.
    pub fn wait_for_wakeup(&self, timeout: std::time::Duration) -> Result<()> {
        self.wakeups(Some(timeout))
    }

    /// A wait a signal interrupts (SIGCONT after SIGSTOP, SIGCHLD) returns as a spurious
    /// wake-up: every caller waits in a loop against its own deadline, and a termination is
    /// seen by the daemon's next WaitSet wait.
    fn wakeups(&self, timeout: Option<std::time::Duration>) -> Result<()> {
        let mut publisher_died = false;
        let on = |e: EventActivation| publisher_died |= e.id == NOTIFIER_DEAD;
        let waited = match timeout {
            None => self.listener.try_wait(on),
            Some(t) => self.listener.timed_wait(on, t),
        };
        match waited {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
            Err(e) => return Err(e).with_context(|| format!("listening on {}", self.name)),
        }
        if publisher_died {
            tracing::warn!("a publisher of {} died", self.name);
        }
        Ok(())
    }

    pub fn name(&self) -> &str {
        &self.name
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static> Receiver<T> {
    pub fn receive(&self) -> Result<Option<Sample<Svc, T, ()>>> {
        self.subscriber.receive().with_context(|| format!("receiving on {}", self.name))
    }

    /// The newest pending sample's payload, if any (older ones are drained).
    pub fn latest(&self) -> Result<Option<T>> {
        let mut last = None;
        while let Some(s) = self.receive()? {
            last = Some(*s.payload());
        }
        Ok(last)
    }
}

impl Receiver<[u8], FrameHeader> {
    pub fn receive(&self) -> Result<Option<Sample<Svc, [u8], FrameHeader>>> {
        self.subscriber.receive().with_context(|| format!("receiving on {}", self.name))
    }
}

/// A request-response service (requests of `Req`, a [`Reply`] each) with an event for
/// requests and one for replies, so the server sleeps until a request arrives and the client
/// until its reply does.
pub struct Commands<Req: Debug + ZeroCopySend + Copy + 'static> {
    pub full_name: String,
    service: request_response::PortFactory<Svc, Req, (), Reply, ()>,
    requests: event::PortFactory<Svc>,
    replies: event::PortFactory<Svc>,
}

pub type StageCommands = Commands<StageCommand>;
pub type CaptureCommands = Commands<CaptureCommand>;

pub fn stage_commands(node: &Node<Svc>, domain: &str) -> Result<StageCommands> {
    Commands::open(node, domain, names::STAGE_COMMAND)
}

pub fn capture_commands(node: &Node<Svc>, domain: &str) -> Result<CaptureCommands> {
    Commands::open(node, domain, names::CAPTURE_COMMAND)
}

impl<Req: Debug + ZeroCopySend + Copy + 'static> Commands<Req> {
    pub fn open(node: &Node<Svc>, domain: &str, name: &str) -> Result<Self> {
        let full_name = names::service(domain, name);
        let service = service_name(domain, name)?;
        let service = past_unfinished(&full_name, || {
            node.service_builder(&service).request_response::<Req, Reply>().open_or_create()
        })
        .with_context(|| format!("opening {full_name}"))?;
        let requests = open_event(node, domain, name)?;
        let replies = open_event(node, domain, &format!("{name}/reply"))?;
        Ok(Commands { full_name, service, requests, replies })
    }

    pub fn server(&self) -> Result<CommandServer<Req>> {
        Ok(CommandServer {
            server: self
                .service
                .server_builder()
                .create()
                .with_context(|| format!("serving {}", self.full_name))?,
            listener: self.requests.listener_builder().create()?,
            notifier: self.replies.notifier_builder().default_event_id(NEW_DATA).create()?,
        })
    }

    pub fn client(&self) -> Result<CommandClient<Req>> {
        Ok(CommandClient {
            client: self
                .service
                .client_builder()
                .create()
                .with_context(|| format!("a client of {}", self.full_name))?,
            notifier: self.requests.notifier_builder().default_event_id(NEW_DATA).create()?,
            listener: self.replies.listener_builder().create()?,
        })
    }

    pub fn number_of_servers(&self) -> usize {
        self.service.dynamic_config().number_of_servers()
    }

    /// Servers of processes alive (see [`Alive`]).
    pub fn live_servers(&self, alive: &Alive) -> usize {
        let mut n = 0;
        self.service.dynamic_config().list_servers(|p| alive.count(&p.node_id, &mut n));
        n
    }
}

pub type ActiveRequest<Req> = iceoryx2::active_request::ActiveRequest<Svc, Req, (), Reply, ()>;
pub type PendingReply<Req> = iceoryx2::pending_response::PendingResponse<Svc, Req, (), Reply, ()>;

pub struct CommandServer<Req: Debug + ZeroCopySend + Copy + 'static> {
    server: iceoryx2::port::server::Server<Svc, Req, (), Reply, ()>,
    /// Woken by every request.
    pub listener: Listener<Svc>,
    notifier: Notifier<Svc>,
}

impl<Req: Debug + ZeroCopySend + Copy + 'static> CommandServer<Req> {
    /// The next pending request; its notifications are consumed with it.
    pub fn receive(&self) -> Result<Option<ActiveRequest<Req>>> {
        self.listener.try_wait(|_| {})?;
        Ok(self.server.receive()?)
    }

    pub fn reply(&self, request: ActiveRequest<Req>, reply: Reply) -> Result<()> {
        request.send_copy(reply)?;
        drop(request);
        self.notifier.notify()?;
        Ok(())
    }
}

pub struct CommandClient<Req: Debug + ZeroCopySend + Copy + 'static> {
    client: iceoryx2::port::client::Client<Svc, Req, (), Reply, ()>,
    notifier: Notifier<Svc>,
    /// Woken by every reply.
    pub listener: Listener<Svc>,
}

impl<Req: Debug + ZeroCopySend + Copy + 'static> CommandClient<Req> {
    pub fn send(&self, request: Req) -> Result<PendingReply<Req>> {
        let pending = self.client.send_copy(request)?;
        self.notifier.notify()?;
        Ok(pending)
    }

    /// The reply to `pending`, if it has arrived (reply notifications are consumed).
    pub fn try_reply(&self, pending: &PendingReply<Req>) -> Result<Option<Reply>> {
        self.listener.try_wait(|_| {})?;
        Ok(pending.receive()?.map(|r| *r.payload()))
    }
}

/// Bytes the frames service preallocates for its publisher: every subscriber's buffers and
/// borrowed samples, the history and the loan, one frame each. The pipeline's largest demand
/// on /dev/shm by far.
pub fn frames_shm_bytes(config: &Config) -> u64 {
    let frame = config.camera.width_px as u64 * config.camera.height_px as u64;
    let s = spec::frames(config);
    frame * (MAX_SUBSCRIBERS as u64 * (s.buffers as u64 + 2) + s.history as u64 + 1)
}

/// Free bytes of the filesystem at `path`.
pub fn free_bytes(path: &str) -> Option<u64> {
    let c = std::ffi::CString::new(path).ok()?;
    // SAFETY: statvfs is a plain C struct of integers, for which all zeroes is a valid value.
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: c is a valid C string and s a properly sized out-parameter.
    (unsafe { libc::statvfs(c.as_ptr(), &mut s) } == 0)
        .then(|| s.f_bavail as u64 * s.f_frsize as u64)
}

/// The kernel's estimate of memory available without swapping (bytes).
fn available_memory() -> Option<u64> {
    let info = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("MemAvailable:"))?;
    Some(line.split_whitespace().nth(1)?.parse::<u64>().ok()? * 1024)
}

/// Refuse a pipeline whose shared memory cannot fit: the frames service alone against the
/// free space of /dev/shm and the available memory (tmpfs pages are memory), before anything
/// starts, rather than a run that grows until the machine stops it.
pub fn check_shared_memory(config: &Config) -> Result<()> {
    let need = frames_shm_bytes(config);
    let mib = |b: u64| b >> 20;
    let (w, h, b) = (config.camera.width_px, config.camera.height_px, config.ipc.frame_buffers);
    let why = format!(
        "the frames service needs {} MiB ({w} x {h} frames, ipc.frame_buffers = {b}, up to \
         {MAX_SUBSCRIBERS} subscribers)",
        mib(need)
    );
    match free_bytes("/dev/shm") {
        None => anyhow::bail!("/dev/shm is missing: iceoryx2 needs a tmpfs there"),
        Some(free) if free < need => anyhow::bail!(
            "/dev/shm has {} MiB free but {why}: enlarge it (mount -o remount,size=...) or \
             lower the camera size or ipc.frame_buffers",
            mib(free)
        ),
        Some(_) => {}
    }
    if let Some(avail) = available_memory().filter(|a| *a < need) {
        anyhow::bail!(
            "{} MiB of memory is available but {why}: lower the camera size or ipc.frame_buffers",
            mib(avail)
        );
    }
    Ok(())
}

/// For a tool attached by hand (`testbed log`, `testbed record`): fail within `wait` when no
/// pipeline runs on `domain` (no estimator publishes), naming it, instead of waiting forever
/// on a typo.
pub fn require_pipeline(config: &Config, domain: &str, wait: std::time::Duration) -> Result<()> {
    let node = node("attach-check")?;
    let estimates = estimates(&node, config, domain)?;
    let until = std::time::Instant::now() + wait;
    while estimates.number_of_publishers() == 0 {
        if std::time::Instant::now() >= until
            || !crate::runner::sleep(&node, std::time::Duration::from_millis(50))
        {
            anyhow::bail!(
                "no pipeline on domain {domain} (nothing publishes {} after {wait:?}); start one \
                 with `testbed up` or `testbed run --simulate --domain {domain}`",
                estimates.full_name
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;
    use std::time::{Duration, SystemTime};

    /// A file in a temporary directory with these bytes, mode and age.
    fn file(dir: &Path, name: &str, bytes: usize, mode: u32, age_s: u64) -> PathBuf {
        let path = dir.join(name);
        std::fs::write(&path, vec![0u8; bytes]).unwrap();
        let f = std::fs::File::options().write(true).open(&path).unwrap();
        f.set_modified(SystemTime::now() - Duration::from_secs(age_s)).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        path
    }

    #[test]
    fn only_an_old_empty_write_only_dynamic_segment_is_removed() {
        let dir = tempfile::tempdir().unwrap();
        let make = |name: &str, bytes, mode, age_s| file(dir.path(), name, bytes, mode, age_s);
        let stale = make("iox2_a.dynamic", 0, 0o200, 3600);
        let kept = [
            make("iox2_b.dynamic", 0, 0o200, 0), // being created right now
            make("iox2_c.dynamic", 16, 0o600, 3600), // initialized
            make("iox2_d.dynamic", 0, 0o600, 3600), // readable: not iceoryx2's half-made state
            make("other_a.dynamic", 0, 0o200, 3600), // not iceoryx2's
            make("iox2_a.data", 0, 0o200, 3600), // not a dynamic config
        ];
        let removed = remove_unfinished(dir.path(), Unfinished::Dynamic, Duration::from_secs(10));
        assert_eq!(removed, vec![stale.clone()]);
        assert!(!stale.exists());
        assert!(kept.iter().all(|p| p.exists()));
    }

    /// A process killed between writing a service's static config and unlocking it leaves
    /// the config owner-writable; every later open would fail as hanging in creation.
    #[test]
    fn a_service_whose_creator_died_before_unlocking_it_opens_again() {
        let domain = format!("unfinished-{}", std::process::id());
        let full = names::service(&domain, "probe");
        let services = PathBuf::from(
            iceoryx2::config::Config::global_config().global.service_dir().to_string(),
        );
        let node = node("unfinished-test").unwrap();
        let content = {
            let _event = open_event(&node, &domain, "probe").unwrap();
            let marker = format!("service_name = \"{full}\"");
            std::fs::read_dir(&services)
                .unwrap()
                .flatten()
                .map(|e| e.path())
                .find_map(|p| {
                    let text = std::fs::read_to_string(&p).ok()?;
                    text.contains(&marker).then_some((p, text))
                })
                .expect("the service's static config")
        }; // the service is removed with its last port factory
        let (path, text) = content;
        assert!(!path.exists());
        let left = file(&services, path.file_name().unwrap().to_str().unwrap(), 0, 0o600, 60);
        std::fs::write(&left, text).unwrap();
        let f = std::fs::File::options().write(true).open(&left).unwrap();
        f.set_modified(SystemTime::now() - Duration::from_secs(60)).unwrap();
        let reopened = open_event(&node, &domain, "probe");
        assert!(reopened.is_ok(), "{:?}", reopened.err());
        assert!(
            !left.exists() || std::fs::metadata(&left).unwrap().permissions().mode() & 0o222 == 0
        );
    }

    const PROBE: Spec = Spec {
        name: "probe",
        delivery: Delivery::Lossless,
        buffers: 2,
        history: 0,
        max_publishers: 2,
    };

    /// The child half of the test below: publish on its domain's probe until killed.
    #[test]
    #[ignore = "run in a child process by a_dead_processs_publisher_does_not_count_as_live"]
    fn publish_until_killed() {
        let Ok(domain) = std::env::var("TESTBED_PROBE_DOMAIN") else { return };
        let node = node("probe-child").unwrap();
        let _sender = Channel::<u64>::open_fixed(&node, &domain, PROBE).unwrap().sender().unwrap();
        std::thread::sleep(Duration::from_secs(60));
    }

    #[test]
    fn a_dead_processs_publisher_does_not_count_as_live() {
        let domain = format!("alive-{}", std::process::id());
        let node = node("alive-test").unwrap();
        let probe = Channel::<u64>::open_fixed(&node, &domain, PROBE).unwrap();
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "channel::tests::publish_until_killed", "--ignored"])
            .env("TESTBED_PROBE_DOMAIN", &domain)
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let start = std::time::Instant::now();
        while probe.number_of_publishers() == 0 {
            assert!(start.elapsed() < Duration::from_secs(30), "the child never published");
            std::thread::sleep(Duration::from_millis(10));
        }
        assert_eq!(probe.live_publishers(&Alive::now().unwrap()), 1);
        child.kill().unwrap();
        child.wait().unwrap();
        // Until some process reclaims its node, the dead publisher stays in the service.
        assert_eq!(probe.live_publishers(&Alive::now().unwrap()), 0);
        node.try_cleanup_dead_nodes();
        assert_eq!(probe.number_of_publishers(), 0);
    }

    #[test]
    fn only_an_old_static_config_never_unlocked_is_removed() {
        let dir = tempfile::tempdir().unwrap();
        let make = |name: &str, bytes, mode, age_s| file(dir.path(), name, bytes, mode, age_s);
        let stale = make("iox2_a.service", 900, 0o600, 3600);
        let kept = [
            make("iox2_b.service", 900, 0o600, 0), // being created right now
            make("iox2_c.service", 900, 0o400, 3600), // unlocked
            make("iox2_d.service", 900, 0o444, 3600), // unlocked (iceoryx2's dev permissions)
            make("iox2_e.dynamic", 900, 0o600, 3600), // not a static config
        ];
        let removed = remove_unfinished(dir.path(), Unfinished::Static, Duration::from_secs(10));
        assert_eq!(removed, vec![stale.clone()]);
        assert!(kept.iter().all(|p| p.exists()));
    }
}
