//! The estimate daemon: observations -> estimates, with the core MEKF. The first batch
//! initializes the filter: from config (the stage's pose offset by `estimator.initial`), or
//! with `source: pnp` from a PnP solution on that batch (falling back to config, with a
//! warning, when PnP cannot solve it). Each station change feeds the commanded stage move
//! forward.
//!
//! On the natural path the landmarks are the natural map's, the first batch always
//! initializes by PnP (the detector associated it by PnP already), each landmark's pixel noise
//! includes the map's position error, and a frame on which the detector predicted too few
//! landmarks in view (and too few were seen) is coasted through: propagated, not starved,
//! since nothing failed.

use anyhow::Result;
use testbed_core::association::landmark_sigma_px;
use testbed_core::body::Body;
use testbed_core::camera::Camera;
use testbed_core::config::InitialSource;
use testbed_core::geometry::Pose;
use testbed_core::landmarks::LandmarkMap;
use testbed_core::mekf::{Mat9, Measurement, Mekf, State};
use testbed_core::record::monotonic_ns;
use testbed_core::rig::BodyMotion;
use testbed_core::Config;
use testbed_ipc_types::*;

use crate::ipc;
use crate::natural::{load_map, Detection};

pub fn run(config: &Config, domain: &str, detection: &Detection) -> Result<()> {
    let node = ipc::node("estimate")?;
    let sub = ipc::observations(&node, domain, config.ipc.observation_buffers as usize)?
        .subscriber_builder()
        .create()?;
    let listener = ipc::event(&node, domain, names::OBSERVATIONS)?.listener_builder().create()?;
    let publisher = ipc::estimates(&node, domain, config.ipc.estimate_buffers as usize)?
        .publisher_builder()
        .create()?;
    let notifier = ipc::event(&node, domain, names::ESTIMATES)?.notifier_builder().create()?;
    let (map, natural) = match detection {
        Detection::Aruco => (LandmarkMap::from_body(&Body::from_config(&config.body)?), false),
        Detection::Natural(path) => (load_map(config, path)?.landmark_map(), true),
    };
    let camera = Camera::from_config(&config.camera);
    let map_sigma = config.natural.association.map_sigma_m;
    let params = detection.filter_params(config);
    let mut filter: Option<(Mekf, FrameHeader)> = None;
    let mut ms: Vec<Measurement> = Vec::with_capacity(MAX_OBSERVATIONS);
    tracing::info!("estimate (MEKF) ready on testbed/{domain}");
    while ipc::wake(&node, &listener)? {
        while let Some(sample) = sub.receive()? {
            let batch: &ObservationBatch = sample.payload();
            let mut header = batch.header;
            header.stamps.estimate_in_ns = monotonic_ns();
            let truth = ipc::from_wire(&header.truth);
            let (mekf, prev) = filter.get_or_insert_with(|| {
                let source =
                    if natural { InitialSource::Pnp } else { config.estimator.initial.source };
                let (x, cov) = initial(config, source, &camera, &map, batch, &truth);
                (Mekf::new(params.clone(), camera.clone(), x, cov), header)
            });
            if prev.seq != header.seq {
                let dt =
                    header.stamps.captured_ns.saturating_sub(prev.stamps.captured_ns) as f64 * 1e-9;
                let motion = (config.estimator.stage_feed_forward
                    && prev.station != header.station)
                    .then(|| BodyMotion::between(&ipc::from_wire(&prev.truth), &truth));
                mekf.propagate(dt, motion.as_ref());
            }
            ms.clear();
            let c = mekf.state().p;
            ms.extend(batch.observations().iter().filter_map(|o| {
                let l = map.get(o.id)?;
                let mut m = params.measurement(l, nalgebra::Vector2::new(o.u, o.v), &c);
                if natural {
                    m.sigma_px =
                        landmark_sigma_px(&camera, m.sigma_px, map_sigma, (l.position - c).norm());
                }
                Some(m)
            }));
            let detection = batch.detection;
            drop(sample);
            // Coast only when the detector expected too few landmarks and saw too few: a frame
            // without a prior (no estimate yet) predicts nothing but may carry tracks.
            let blind = natural
                && detection.predicted < params.min_accepted
                && (ms.len() as u32) < params.min_accepted;
            let report = if blind { mekf.coast(ms.len()) } else { mekf.update(&ms) };
            *prev = header;
            let s = mekf.state();
            header.stamps.estimate_out_ns = monotonic_ns();
            let mut covariance = [0.0; 81];
            for (k, v) in mekf.covariance().transpose().iter().enumerate() {
                covariance[k] = *v; // row-major
            }
            publisher.send_copy(PoseEstimate {
                header,
                estimate: ipc::to_wire(&s.pose()),
                velocity: [s.v.x, s.v.y, s.v.z],
                covariance,
                nis: report.nis,
                residual_rms_px: report.residual_rms_px,
                nis_dof: report.nis_dof,
                n_obs: report.n_obs,
                n_accepted: report.n_accepted,
                n_gated: report.n_gated,
                iterations: report.iterations,
                starvation: report.starvation,
                detection,
                coasted: report.coasted as u32,
            })?;
            notifier.notify()?;
        }
    }
    Ok(())
}

/// The first frame's prior. PnP keeps the configured 1-sigma: the iterated update refines it
/// on the same frame, and an optimistic prior from one frame would be overconfident.
fn initial(
    config: &Config,
    source: InitialSource,
    camera: &Camera,
    map: &LandmarkMap,
    batch: &ObservationBatch,
    nominal: &Pose,
) -> (State, Mat9) {
    let i = &config.estimator.initial;
    let (configured, cov) = Mekf::configured_prior(i, nominal);
    if source != InitialSource::Pnp {
        return (configured, cov);
    }
    let points: Vec<_> = batch
        .observations()
        .iter()
        .filter_map(|o| map.get(o.id).map(|l| (l.position, nalgebra::Vector2::new(o.u, o.v))))
        .collect();
    match testbed_vision::pnp::solve(camera, &points) {
        Ok(s) => {
            let d = s.pose.p - nominal.p;
            tracing::info!(
                "initialized from PnP on frame {}: {} of {} landmarks, {:.2} px RMS, {:.1} mm from the stage's pose",
                batch.header.seq, s.inliers, points.len(), s.rms_px, d.norm() * 1e3
            );
            (State { p: s.pose.p, v: nalgebra::Vector3::zeros(), q: s.pose.q }, cov)
        }
        Err(e) => {
            tracing::warn!("frame {}: {e}; initialized from config instead", batch.header.seq);
            (configured, cov)
        }
    }
}
