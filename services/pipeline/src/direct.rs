//! The direct daemon: the direct landmark simulator (no images) as a publisher on
//! `observations`, in place of capture and detect. It serves `capture/command` like capture
//! does, and for each frame projects the landmark map from where the simulated stage really
//! is, with the simulator's noise, dropout and mis-association.

use anyhow::Result;
use testbed_config::Config;
use testbed_estimator::record::monotonic_ns;
use testbed_ipc_types::*;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::landmarks::LandmarkMap;
use testbed_scene::rig::Rig;
use testbed_sim::direct::{DirectSimulator, SimObservation};

use crate::args::DirectArgs;
use crate::capture::{frame_header, serve};
use crate::channel;
use crate::runner::Runner;

pub fn run(config: &Config, args: &DirectArgs) -> Result<()> {
    let runner = Runner::new(channel::node("direct")?)?;
    let output = channel::observations(runner.node(), config, &args.domain)?.sender()?;
    let body = Body::from_config(&config.body)?;
    let mut sim = DirectSimulator::new(
        Camera::from_config(&config.camera),
        body.ellipsoid.clone(),
        LandmarkMap::from_body(&body),
        &config.simulator,
        args.seed,
    )?;
    // The rig as built: the stage's truth (the header) keeps what the rig believes.
    let rig = Rig::from_config(&config.true_geometry());
    let (w, h) = (config.camera.width_px as usize, config.camera.height_px as usize);
    let mut obs: Vec<SimObservation> = Vec::new();
    tracing::info!(
        "direct simulator ready on {}: observations without images",
        names::service(&args.domain, names::OBSERVATIONS)
    );
    serve(&runner, config, &args.domain, |take| {
        let st = take.state;
        let (rail, table) = if st.sim_rail_m.is_finite() {
            (st.sim_rail_m, st.sim_turntable_rad)
        } else {
            (st.rail_m, st.turntable_rad)
        };
        sim.observe(&rig.camera_pose(rail, table), &mut obs);
        let now = monotonic_ns();
        let mut header = frame_header(&take, w, h, now);
        // No image and no detector: published, detect in and out all at once.
        header.stamps.published_ns = now;
        header.stamps.detect_in_ns = now;
        let mut batch = ObservationBatch { header, ..ObservationBatch::default() };
        for o in &obs {
            batch.push(Observation { id: o.id, u: o.pixel.x, v: o.pixel.y })?;
        }
        batch.header.stamps.detect_out_ns = monotonic_ns();
        output.send(batch)
    })
}
