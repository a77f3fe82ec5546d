//! The detect daemon: frames -> observations. Each frame is wrapped as an OpenCV Mat over the
//! shared-memory payload (no copy; the data pointer is checked), and the Mat is dropped before
//! the sample is released.
//!
//! Fiducial mode: ArUco, landmark id = marker id * 4 + corner. Natural mode: ORB + KLT against
//! the natural map. KLT needs the previous frame's image pyramid, which the tracker
//! keeps from that frame (OpenCV's flow builds its pyramids from a copy with borders anyway),
//! so each sample is released as soon as its frame is processed.
//!
//! Both modes are guided by a prior: the estimate of the frame before (waited for, see
//! [`PRIOR_WAIT`]) carried to this frame by the filter's own prediction
//! ([`testbed_estimator::estimator::carry`]). The fiducial detector tracks the markers it
//! found from it between whole-frame searches (`testbed_vision::guided`); the natural one
//! associates with it.

use std::time::{Duration, Instant};

use anyhow::Result;
use testbed_config::Config;
use testbed_estimator::estimator::carry;
use testbed_estimator::record::monotonic_ns;
use testbed_ipc_types::*;
use testbed_scene::body::Body;
use testbed_scene::landmarks::LandmarkMap;
use testbed_scene::lighting::InView;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::guided::{GuidedDetector, Path};
use testbed_vision::natural::NaturalTracker;
use testbed_vision::Prior;

use crate::args::DetectArgs;
use crate::channel::{self, Svc};
use crate::natural::{load_map, Detection};
use crate::runner::Runner;
use crate::wire;

pub fn run(config: &Config, args: &DetectArgs) -> Result<()> {
    match args.detection.resolve(config) {
        Detection::Aruco => run_aruco(config, &args.domain),
        d @ Detection::Natural(_) => run_natural(config, &args.domain, &d),
    }
}

fn run_aruco(config: &Config, domain: &str) -> Result<()> {
    // Everything slow (the relief's bake, about a second) before the ports open: once they
    // are connected the supervisor starts sending frames.
    let body = Body::from_config(&config.body)?.with_relief(&config.body, &config.simulator.render);
    let corners = LandmarkMap::from_body(&body);
    let mut detector = GuidedDetector::new(config, &body)?;
    let in_view = InView::new(config, body);
    let runner = Runner::new(channel::node("detect")?)?;
    let frames = channel::frames(runner.node(), config, domain)?.receiver()?;
    let mut priors = Priors::new(config, &Detection::Aruco, runner.node(), domain)?;
    let output = channel::observations(runner.node(), config, domain)?.sender()?;
    let _frames = runner.waitset.attach_notification(&frames.listener)?;
    let markers = config.body.placement.count;
    let mut found = Vec::new();
    let mut counted = InViewCount::default();
    tracing::info!("detect (aruco) ready on {}", frames.name());
    runner.run(|_| {
        frames.take_wakeups()?;
        while let Some(sample) = frames.receive()? {
            let mut header = *sample.user_header();
            header.stamps.detect_in_ns = monotonic_ns();
            let prior = priors.for_frame(&header)?;
            let path = {
                let (w, h) = (header.width as usize, header.height as usize);
                let mat = borrow_mono8(sample.payload(), w, h)?;
                detector.detect(&mat, header.station, prior.as_ref(), &mut found)?
            }; // the Mat header is gone before the sample is released
            drop(sample);
            let mut batch = ObservationBatch { header, ..ObservationBatch::default() };
            batch.detection.unrefined = 4 * detector.unrefined();
            batch.detection.searched_whole = matches!(path, Path::Searched(_)) as u32;
            (batch.detection.lit_in_view, batch.detection.shadowed_in_view) =
                counted.get(&header, || count_in_view(&in_view, &corners, &header));
            for m in found.iter().filter(|m| m.id < markers) {
                for (k, c) in m.corners.iter().enumerate() {
                    batch.push(Observation { id: m.id * 4 + k as u32, u: c.x, v: c.y })?;
                }
            }
            batch.header.stamps.detect_out_ns = monotonic_ns();
            output.send(batch)?;
            priors.sent(header.seq);
        }
        Ok(())
    })
}

/// The prior of each frame: the estimate of the frame before, waited for, carried to it
/// exactly as the estimate daemon's filter carries it.
struct Priors {
    estimates: channel::Receiver<PoseEstimate>,
    params: testbed_estimator::mekf::MekfParams,
    feed_forward: bool,
    latest: Option<PoseEstimate>,
    /// The last frame whose observations went to the filter.
    sent: Option<u64>,
}

impl Priors {
    fn new(
        config: &Config,
        detection: &Detection,
        node: &iceoryx2::node::Node<Svc>,
        domain: &str,
    ) -> Result<Self> {
        Ok(Priors {
            estimates: channel::estimates(node, config, domain)?.receiver()?,
            params: detection.filter_params(config),
            feed_forward: config.estimator.stage_feed_forward,
            latest: None,
            sent: None,
        })
    }

    /// The prior for the frame of `header`: the estimate of the frame sent before it (so that
    /// a frame's detection does not depend on how fast the filter answered), or after
    /// [`PRIOR_WAIT`] the latest one (said in the log); none before the first estimate.
    fn for_frame(&mut self, header: &FrameHeader) -> Result<Option<Prior>> {
        take_estimates(&self.estimates, &mut self.latest)?;
        if let Some(seq) = self.sent {
            if !wait_for_estimate(&self.estimates, &mut self.latest, seq)? {
                tracing::warn!(
                    "frame {}: no estimate of frame {seq} after {PRIOR_WAIT:?}; going on from \
                     the latest",
                    header.seq
                );
            }
        }
        let frame = wire::frame_meta(header);
        Ok(self.latest.filter(|e| e.header.seq < header.seq).map(|e| {
            let from = wire::frame_meta(&e.header);
            let b = carry(&self.params, self.feed_forward, &from, &wire::belief(&e), &frame);
            Prior { pose: b.state.pose(), cov: b.cov }
        }))
    }

    fn sent(&mut self, seq: u64) {
        self.sent = Some(seq);
    }
}

/// The map's landmarks in view from the frame's truth, lit and shadowed.
/// The truth's (lit, shadowed) landmarks in view, counted once per stage pose and light
/// setting: at rest every frame of a station has the same truth, and the count (a shadow march
/// per landmark in view) was a tenth of the natural detector's time.
#[derive(Default)]
struct InViewCount {
    key: Option<[u64; 10]>,
    count: (u32, u32),
}

impl InViewCount {
    fn get(&mut self, h: &FrameHeader, count: impl FnOnce() -> (u32, u32)) -> (u32, u32) {
        let (p, q) = (h.truth.p, h.truth.q);
        let key = [
            p[0],
            p[1],
            p[2],
            q[0],
            q[1],
            q[2],
            q[3],
            h.turntable_rad,
            h.light_arm_rad,
            h.light_elevation_rad,
        ]
        .map(f64::to_bits);
        if self.key != Some(key) {
            self.count = count();
            self.key = Some(key);
        }
        self.count
    }
}

fn count_in_view(in_view: &InView, map: &LandmarkMap, h: &FrameHeader) -> (u32, u32) {
    let pose = wire::from_wire(&h.truth);
    in_view.count(map, &pose, &wire::light_of_frame(h), h.turntable_rad)
}

fn run_natural(config: &Config, domain: &str, detection: &Detection) -> Result<()> {
    let Detection::Natural(map_path) = detection else { unreachable!("natural detection") };
    let map = load_map(config, map_path)?;
    // The tracker (it bakes the relief) before the ports open, as in `run_aruco`.
    let mut tracker = NaturalTracker::new(config, &map)?;
    let in_view = InView::new(config, tracker.body().clone());
    let runner = Runner::new(channel::node("detect")?)?;
    let frames = channel::frames(runner.node(), config, domain)?.receiver()?;
    let mut priors = Priors::new(config, detection, runner.node(), domain)?;
    let output = channel::observations(runner.node(), config, domain)?.sender()?;
    let _frames = runner.waitset.attach_notification(&frames.listener)?;
    let mut prev_station: Option<u32> = None;
    let mut counted = InViewCount::default();
    tracing::info!(
        "detect (natural, {} landmarks from {}) ready on {}",
        map.landmarks.len(),
        map_path.display(),
        frames.name()
    );
    runner.run(|_| {
        frames.take_wakeups()?;
        while let Some(sample) = frames.receive()? {
            let mut header = *sample.user_header();
            header.stamps.detect_in_ns = monotonic_ns();
            let frame = wire::frame_meta(&header);
            let prior = priors.for_frame(&header)?;
            let shadows = in_view.shadows(&wire::light_of_frame(&header), header.turntable_rad);
            // KLT only between frames at rest at one station; a stage move re-associates.
            let at_rest = prev_station == Some(header.station);
            prev_station = Some(header.station);
            // Off the map's survey nothing is associated: the filter coasts (predicted 0).
            let covered = tracker.covers(header.turntable_rad);
            let report = if covered {
                let (w, h) = (header.width as usize, header.height as usize);
                let mat = borrow_mono8(sample.payload(), w, h)?;
                tracker.process(at_rest, &mat, prior.as_ref(), shadows.as_ref())?
            } else {
                tracker.reset();
                Default::default()
            }; // the Mat header is gone before the sample is released
            drop(sample);
            let mut batch = ObservationBatch { header, ..ObservationBatch::default() };
            for t in tracker.tracks() {
                batch.push(Observation { id: t.id, u: t.pixel.x, v: t.pixel.y })?;
            }
            // In view: of the landmarks this frame's light uses.
            let (lit_in_view, shadowed_in_view) = counted.get(&header, || {
                tracker
                    .landmarks(shadows.as_ref())
                    .iter()
                    .map(|m| count_in_view(&in_view, m, &header))
                    .fold((0, 0), |(a, b), (c, d)| (a + c, b + d))
            });
            batch.detection = DetectionStats {
                predicted: report.predicted,
                searched: report.searched,
                missed: report.missed,
                not_predicted: report.not_predicted,
                tracks_lost: report.lost,
                new_tracks: report.new,
                truth_mismatches: tracker.truth_mismatches(&frame.stage_pose),
                global: report.global as u32,
                unrefined: report.unrefined,
                searched_whole: 0,
                lit_in_view,
                shadowed_in_view,
            };
            batch.header.stamps.detect_out_ns = monotonic_ns();
            output.send(batch)?;
            priors.sent(header.seq);
        }
        Ok(())
    })
}

/// The longest a frame's detection waits for the estimate of the frame before it. At
/// time-scale 0 the next frame can arrive first (one frame in twenty did), and associating
/// it from the estimate before that made two runs of the same frames differ. An estimate follows its observations within milliseconds; past this the
/// filter is not answering, and the frame goes on from the latest estimate (said in the log).
const PRIOR_WAIT: Duration = Duration::from_millis(500);

/// Until `latest` holds the estimate of frame `seq` (or a later one), for at most
/// `PRIOR_WAIT`: sleep on the estimates' listener and take what arrives. Whether it came.
fn wait_for_estimate(
    estimates: &channel::Receiver<PoseEstimate>,
    latest: &mut Option<PoseEstimate>,
    seq: u64,
) -> Result<bool> {
    let deadline = Instant::now() + PRIOR_WAIT;
    while latest.is_none_or(|l| l.header.seq < seq) {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(false);
        }
        estimates.wait_for_wakeup(left)?;
        take_estimates(estimates, latest)?;
    }
    Ok(true)
}

/// Keep the newest of the pending estimates in `latest`.
fn take_estimates(
    estimates: &channel::Receiver<PoseEstimate>,
    latest: &mut Option<PoseEstimate>,
) -> Result<()> {
    while let Some(e) = estimates.receive()? {
        if latest.is_none_or(|l| e.header.seq >= l.header.seq) {
            *latest = Some(*e.payload());
        }
    }
    Ok(())
}
