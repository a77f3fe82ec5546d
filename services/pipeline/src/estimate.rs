//! The estimate daemon: observations -> estimates, through core's [`Estimator`] (the one
//! filter step). The first batch initializes the filter: from config (the stage's pose offset
//! by `estimator.initial`), or with `source: pnp` from a PnP solution on that batch (falling
//! back to config, with a warning, when PnP cannot solve it).
//!
//! With `--resume` (a restarted daemon, a resumed run) it goes on from the supervisor's
//! checkpoint of the last published estimate instead (see `Belief::restarted`).
//!
//! On the natural path the landmarks are the natural map's, the first batch always
//! initializes by PnP (the detector associated it by PnP already), each landmark's pixel noise
//! includes the map's position error, and a frame on which the detector predicted too few
//! landmarks in view is coasted through (see [`Estimator::step`]).

use anyhow::{Context, Result};
use nalgebra::Vector2;
use testbed_config::Config;
use testbed_config::InitialSource;
use testbed_estimator::estimator::{Belief, Estimator, Model};
use testbed_estimator::mekf::State;
use testbed_estimator::record::monotonic_ns;
use testbed_ipc_types::*;

use crate::args::EstimateArgs;
use crate::channel;
use crate::checkpoint::Checkpoint;
use crate::natural::Detection;
use crate::runner::Runner;
use crate::viewed::{landmark_view, InViewTest};
use crate::wire;

pub fn run(config: &Config, args: &EstimateArgs) -> Result<()> {
    let domain = &args.domain;
    let detection = args.detection.resolve(config);
    let mut model = detection.filter_model(config)?;
    if args.direct {
        model.repeat = None;
    }
    let natural = matches!(detection, Detection::Natural(_));
    let source = if natural { InitialSource::Pnp } else { config.estimator.initial.source };
    let runner = Runner::new(channel::node("estimate")?)?;
    let input = channel::observations(runner.node(), config, domain)?.receiver()?;
    let output = channel::estimates(runner.node(), config, domain)?.sender()?;
    let observed = channel::observed_estimates(runner.node(), config, domain)?.sender()?;
    let viewers = channel::observed_landmarks(runner.node(), config, domain)?;
    let landmarks = viewers.sender()?;
    let in_view = InViewTest {
        ellipsoid: testbed_scene::body::Body::from_config(&config.body)?.ellipsoid,
        max_incidence_rad: config.simulator.max_incidence_deg.to_radians(),
        margin_px: config.simulator.edge_margin_px,
    };
    let mut published = 0u64;
    let _input = runner.waitset.attach_notification(&input.listener)?;
    let mut filter: Option<Estimator> = None;
    if let Some(path) = &args.resume {
        let c = Checkpoint::read(path)?;
        let (belief, last) = c.belief();
        let inflation = config.estimator.restart_inflation;
        tracing::info!(
            "resuming after frame {} (station {}) from {}, covariance x {inflation}",
            c.seq,
            c.station,
            path.display()
        );
        filter = Some(Estimator::resume(model.clone(), belief.restarted(inflation), last));
        published = c.next_index;
    }
    tracing::info!("estimate (MEKF) ready on {}", input.name());
    runner.run(|_| {
        input.take_wakeups()?;
        while let Some(sample) = input.receive()? {
            let batch: &ObservationBatch = sample.payload();
            let mut header = batch.header;
            header.stamps.estimate_in_ns = monotonic_ns();
            let frame = wire::frame_meta(&header);
            let filter = filter.get_or_insert_with(|| {
                let seed = args.initial_seed;
                let pixels: Vec<_> =
                    batch.observations().iter().map(|o| (o.id, Vector2::new(o.u, o.v))).collect();
                let at = (batch.header.seq, &frame.stage_pose);
                let initial = initial(config, source, &model, at, &pixels, seed);
                Estimator::new(model.clone(), initial)
            });
            let pixels = batch.observations().iter().map(|o| (o.id, Vector2::new(o.u, o.v)));
            let predicted = natural.then_some(batch.detection.predicted);
            // Only for a viewer: the prior the update starts from, which the view shows.
            let prior = (viewers.number_of_subscribers() > 0)
                .then(|| filter.predict_to(&frame).state.pose());
            let estimate = filter.step(&frame, pixels, predicted).context("the filter failed")?;
            let detection = batch.detection;
            header.stamps.estimate_out_ns = monotonic_ns();
            let message = wire::pose_estimate(header, &estimate, detection, published);
            output.send(message)?;
            // The observers' copy: 1 KB, bounded, never waits.
            observed.send(message)?;
            published += 1;
            if let Some(prior) = prior {
                let (seq, obs) = (header.seq, batch.observations());
                landmarks.send(landmark_view(
                    seq,
                    filter.model(),
                    &in_view,
                    obs,
                    filter.used(),
                    &prior,
                ))?;
            }
            drop(sample);
        }
        Ok(())
    })
}

/// The first frame's prior, at frame `seq` whose stage pose is `nominal`, from its observed
/// `pixels` (landmark id, pixel) with `source: pnp`. PnP keeps the configured 1-sigma: the
/// iterated update refines it on the same frame, and an optimistic prior from one frame would
/// be overconfident.
pub fn initial(
    config: &Config,
    source: InitialSource,
    model: &Model,
    (seq, nominal): (u64, &testbed_scene::geometry::Pose),
    pixels: &[(u32, Vector2<f64>)],
    sample_seed: Option<u64>,
) -> Belief {
    let configured = Belief::initial(&config.estimator.initial, nominal, sample_seed);
    if source != InitialSource::Pnp {
        return configured;
    }
    let (camera, map) = (&model.camera, &model.map);
    let points: Vec<_> =
        pixels.iter().filter_map(|(id, px)| map.get(*id).map(|l| (l.position, *px))).collect();
    match testbed_vision::pnp::solve(camera, &points) {
        Ok(s) => {
            let d = s.pose.p - nominal.p;
            tracing::info!(
                "initialized from PnP on frame {}: {} of {} landmarks, {:.2} px RMS, {:.1} mm \
                 from the stage's pose",
                seq,
                s.inliers,
                points.len(),
                s.rms_px,
                d.norm() * 1e3
            );
            let state = State { p: s.pose.p, v: nalgebra::Vector3::zeros(), q: s.pose.q };
            Belief { state, cov: configured.cov }
        }
        Err(e) => {
            tracing::warn!("frame {seq}: {e}; initialized from config instead");
            configured
        }
    }
}
