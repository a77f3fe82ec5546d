//! The detect daemon: frames -> observations. Each frame is wrapped as an OpenCV Mat over the
//! shared-memory payload (no copy; the data pointer is checked), and the Mat is dropped before
//! the sample is released.
//!
//! Fiducial mode: ArUco, landmark id = marker id * 4 + corner. Natural mode: ORB + KLT against
//! the natural map. KLT needs the previous frame: its sample is held (the frames service lets a
//! subscriber borrow two) until the next frame has been tracked, so tracking copies nothing
//! either. The prior for association is the latest estimate carried to this frame exactly as
//! the filter will carry it (propagation and the stage move fed forward).

use anyhow::Result;
use testbed_core::camera::Camera;
use testbed_core::mekf::{Mat9, Mekf, MekfParams, State};
use testbed_core::record::monotonic_ns;
use testbed_core::rig::BodyMotion;
use testbed_core::Config;
use testbed_ipc_types::*;
use testbed_vision::aruco::ArucoDetector;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::natural::{NaturalTracker, Prior};

use crate::ipc;
use crate::natural::{load_map, Detection};

pub fn run(config: &Config, domain: &str, detection: &Detection) -> Result<()> {
    match detection {
        Detection::Aruco => run_aruco(config, domain),
        Detection::Natural(map) => run_natural(config, domain, detection, map),
    }
}

fn run_aruco(config: &Config, domain: &str) -> Result<()> {
    let node = ipc::node("detect")?;
    let frames = ipc::frames(&node, domain, config.ipc.frame_buffers as usize)?
        .subscriber_builder()
        .create()?;
    let listener = ipc::event(&node, domain, names::FRAMES)?.listener_builder().create()?;
    let publisher = ipc::observations(&node, domain, config.ipc.observation_buffers as usize)?
        .publisher_builder()
        .create()?;
    let notifier = ipc::event(&node, domain, names::OBSERVATIONS)?.notifier_builder().create()?;
    let mut detector = ArucoDetector::new(&config.body.marker_dictionary, &config.detector)?;
    let markers = config.body.placement.count;
    let mut found = Vec::new();
    tracing::info!("detect (aruco) ready on testbed/{domain}");
    while ipc::wake(&node, &listener)? {
        while let Some(sample) = frames.receive()? {
            let mut header = *sample.user_header();
            header.stamps.detect_in_ns = monotonic_ns();
            {
                let mat =
                    borrow_mono8(sample.payload(), header.width as usize, header.height as usize)?;
                detector.detect(&mat, &mut found)?;
            } // the Mat header is gone before the sample is released
            drop(sample);
            let mut batch = ObservationBatch { header, ..ObservationBatch::default() };
            for m in found.iter().filter(|m| m.id < markers) {
                for (k, c) in m.corners.iter().enumerate() {
                    batch.push(Observation {
                        id: m.id * 4 + k as u32,
                        quality: 1.0,
                        u: c.x,
                        v: c.y,
                    });
                }
            }
            batch.header.stamps.detect_out_ns = monotonic_ns();
            publisher.send_copy(batch)?;
            notifier.notify()?;
        }
    }
    Ok(())
}

fn run_natural(
    config: &Config,
    domain: &str,
    detection: &Detection,
    map_path: &std::path::Path,
) -> Result<()> {
    let map = load_map(config, map_path)?;
    let node = ipc::node("detect")?;
    let frames = ipc::frames(&node, domain, config.ipc.frame_buffers as usize)?
        .subscriber_builder()
        .create()?;
    let listener = ipc::event(&node, domain, names::FRAMES)?.listener_builder().create()?;
    let estimates = ipc::estimates(&node, domain, config.ipc.estimate_buffers as usize)?
        .subscriber_builder()
        .create()?;
    let publisher = ipc::observations(&node, domain, config.ipc.observation_buffers as usize)?
        .publisher_builder()
        .create()?;
    let notifier = ipc::event(&node, domain, names::OBSERVATIONS)?.notifier_builder().create()?;
    let mut tracker = NaturalTracker::new(config, &map)?;
    // The prior is carried exactly as the estimate daemon's filter carries it.
    let params = detection.filter_params(config);
    let camera = Camera::from_config(&config.camera);
    let mut latest: Option<PoseEstimate> = None;
    let mut prev: Option<iceoryx2::sample::Sample<ipc::Svc, [u8], FrameHeader>> = None;
    tracing::info!(
        "detect (natural, {} landmarks from {}) ready on testbed/{domain}",
        map.landmarks.len(),
        map_path.display()
    );
    while ipc::wake(&node, &listener)? {
        while let Some(sample) = frames.receive()? {
            let mut header = *sample.user_header();
            header.stamps.detect_in_ns = monotonic_ns();
            while let Some(e) = estimates.receive()? {
                if latest.is_none_or(|l| e.header.seq >= l.header.seq) {
                    latest = Some(*e.payload());
                }
            }
            let prior = latest
                .filter(|e| e.header.seq < header.seq)
                .map(|e| carried(&params, &camera, config, &e, &header));
            let report = {
                let mat =
                    borrow_mono8(sample.payload(), header.width as usize, header.height as usize)?;
                // KLT only between frames at rest at one station; a stage move re-associates.
                let prev_mat =
                    match prev.as_ref().filter(|p| p.user_header().station == header.station) {
                        Some(p) => Some(borrow_mono8(
                            p.payload(),
                            header.width as usize,
                            header.height as usize,
                        )?),
                        None => None,
                    };
                tracker.process(prev_mat.as_ref(), &mat, prior.as_ref())?
            }; // both Mat headers are gone before either sample is released
            prev = Some(sample); // the previous frame's sample is released here
            let mut batch = ObservationBatch { header, ..ObservationBatch::default() };
            for t in tracker.tracks() {
                batch.push(Observation { id: t.id, quality: 1.0, u: t.pixel.x, v: t.pixel.y });
            }
            batch.detection = DetectionStats {
                predicted: report.predicted,
                searched: report.searched,
                missed: report.missed,
                not_predicted: report.not_predicted,
                tracks_lost: report.lost,
                new_tracks: report.new,
                truth_mismatches: tracker.truth_mismatches(&ipc::from_wire(&header.truth)),
                global: report.global as u32,
            };
            batch.header.stamps.detect_out_ns = monotonic_ns();
            publisher.send_copy(batch)?;
            notifier.notify()?;
        }
    }
    Ok(())
}

/// The latest estimate carried to this frame by the filter's own propagation, with the stage
/// move fed forward when the station changed.
fn carried(
    params: &MekfParams,
    camera: &Camera,
    config: &Config,
    e: &PoseEstimate,
    frame: &FrameHeader,
) -> Prior {
    let pose = ipc::from_wire(&e.estimate);
    let state = State { p: pose.p, v: nalgebra::Vector3::from(e.velocity), q: pose.q };
    let mut m =
        Mekf::new(params.clone(), camera.clone(), state, Mat9::from_row_slice(&e.covariance));
    let dt = frame.stamps.captured_ns.saturating_sub(e.header.stamps.captured_ns) as f64 * 1e-9;
    let motion =
        (config.estimator.stage_feed_forward && e.header.station != frame.station).then(|| {
            BodyMotion::between(&ipc::from_wire(&e.header.truth), &ipc::from_wire(&frame.truth))
        });
    m.propagate(dt, motion.as_ref());
    Prior { pose: m.state().pose(), cov: *m.covariance() }
}
