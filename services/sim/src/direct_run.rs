//! The direct simulated sweep, in process: the stage visits every station, the direct
//! simulator reports landmarks at rest, the MEKF updates, and every frame becomes a `RunRow`.

use testbed_config::Config;
use testbed_estimator::estimator::{Belief, Estimator, EstimatorError, FrameMeta, Model};
use testbed_estimator::mekf::MekfParams;
use testbed_estimator::record::{monotonic_ns, FrameContext, RunRow, Stamps};
use testbed_scene::body::{Body, BodyError};
use testbed_scene::camera::Camera;
use testbed_scene::landmarks::LandmarkMap;
use testbed_scene::lighting;

use crate::direct::{DirectSimulator, SimObservation};
use crate::sweep::{stations, Station};

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Body(#[from] BodyError),
    #[error("simulator.pixel_noise_px: {0}")]
    Noise(#[from] rand_distr::NormalError),
    #[error("run.stations_m: the sweep has no station")]
    NoStations,
    #[error(transparent)]
    Estimator(#[from] EstimatorError),
}

/// How the filter's initial guess is made.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InitialGuess {
    /// The configured offset from the first station's nominal pose (114 mm / 10 deg by default).
    Config,
    /// An error drawn from the initial covariance, as a Monte Carlo consistency test needs.
    Sampled,
}

#[derive(Debug, Clone)]
pub struct DirectRunOptions {
    pub seed: u64,
    pub initial: InitialGuess,
}

#[derive(Debug, Clone, Default)]
pub struct DirectRun {
    pub rows: Vec<RunRow>,
    /// Reported observations, and how many of them carried another landmark's pixel.
    pub observations: u64,
    pub mis_associated: u64,
}

/// Run the sweep. `on_row` sees every row as it is made (progress display).
/// `config` under the original Python testbed's simulated conditions, whatever it says: a
/// rig exactly as believed, 140 landmarks (35 markers), isotropic 0.7 px noise that the filter
/// assumes too, 5% dropout, no outliers, 0.6 to 0.2 m at one turntable angle and one light.
/// Its published results (0.31 mm, 0.085 deg) came from there.
pub fn original_conditions(config: &Config) -> Config {
    let mut c = config.clone();
    c.simulator.as_built = None;
    c.simulator.pixel_noise_px = 0.7;
    c.simulator.oblique_noise = false;
    c.simulator.dropout = 0.05;
    c.simulator.outlier_fraction = 0.0;
    c.estimator.sigma_pixel = 0.7;
    c.estimator.oblique_noise = false;
    c.body.placement.count = 35;
    c.run.stations_m = vec![0.6, 0.5, 0.4, 0.3, 0.2];
    c.run.turntable_deg = vec![0.0];
    c.run.light_levels = vec![1.0];
    c.run.light_arm_deg.truncate(1);
    c.run.light_elevation_deg.truncate(1);
    c
}

pub fn run_direct(
    config: &Config,
    opts: &DirectRunOptions,
    mut on_row: impl FnMut(&RunRow),
) -> Result<DirectRun, SimError> {
    let body = Body::from_config(&config.body)?;
    let map = LandmarkMap::from_body(&body);
    let camera = Camera::from_config(&config.camera);
    let schedule: Vec<Station> = stations(config);
    let first = schedule.first().ok_or(SimError::NoStations)?;
    // The initial error's stream is apart from the pixel noise's, so changing one does not
    // reshuffle the other.
    let sample = (opts.initial == InitialGuess::Sampled).then_some(opts.seed);
    let initial = Belief::initial(&config.estimator.initial, &first.pose, sample);
    let model = Model {
        params: MekfParams::from_config(&config.estimator),
        camera: camera.clone(),
        map: map.clone(),
        map_sigma_m: None,
        feed_forward: config.estimator.stage_feed_forward,
        // The direct simulator draws independent noise per frame (simulator.pixel_noise_px),
        // and the filter models exactly that: the rendered corners' repeated error
        // (estimator.repeat_noise) is not in this simulator.
        repeat: None,
        survey_lights: None,
        survey_poses: Default::default(),
        shared_off_survey: None,
    };
    let mut estimator = Estimator::new(model, initial);
    let mut sim = DirectSimulator::new(
        camera,
        body.ellipsoid.clone(),
        map.clone(),
        &config.simulator,
        opts.seed,
    )?;

    let mut run = DirectRun::default();
    let mut obs: Vec<SimObservation> = Vec::new();
    let mut t = 0.0;
    let mut prev: Option<&Station> = None;
    let interval = config.run.frame_interval_s;
    for st in &schedule {
        for k in 0..config.run.frames_per_station {
            // The schedule's clock: the move's duration before a station's first frame.
            if prev.is_some() {
                t += if k == 0 { st.move_s } else { interval };
            }
            prev = Some(st);
            let t_captured_ns = monotonic_ns();
            sim.observe(&st.actual, &mut obs);
            run.observations += obs.len() as u64;
            run.mis_associated += obs.iter().filter(|o| o.id != o.true_id).count() as u64;
            let t_estimate_in_ns = monotonic_ns();
            let frame = FrameMeta {
                seq: run.rows.len() as u64,
                station: st.index,
                t_s: t,
                stage_pose: st.pose,
                light: st.light,
                turntable_rad: st.turntable_rad,
            };
            let estimate = estimator.step(&frame, obs.iter().map(|o| (o.id, o.pixel)), None)?;
            let stamps = Stamps {
                t_captured_ns,
                t_published_ns: t_captured_ns,
                t_estimate_in_ns,
                t_estimate_out_ns: monotonic_ns(),
                ..Stamps::default()
            };
            let ctx = FrameContext {
                frame_seq: run.rows.len() as u64,
                station: st.index,
                attempt: 1,
                t_s: t,
                range_m: st.standoff_m,
                rail_m: st.rail_m,
                turntable_deg: st.turntable_rad.to_degrees(),
                light: st.light,
                illumination: lighting::of_frame(config, &st.light, st.turntable_rad, &st.pose.p),
            };
            let b = &estimate.belief;
            let row =
                RunRow::new(&ctx, &st.pose, &b.state.pose(), &b.cov, &estimate.report, stamps);
            on_row(&row);
            run.rows.push(row);
        }
    }
    Ok(run)
}
