//! The estimator closed around the direct simulator: convergence, gating, starvation
//! recovery and Monte Carlo consistency on the shipped config.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use nalgebra::Vector3;
use testbed_analysis::monte_carlo::consistency;
use testbed_analysis::summary::{summarize, Summary, SummaryParams};
use testbed_config::Config;
use testbed_estimator::mekf::{Measurement, Mekf, MekfParams, State};
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::landmarks::LandmarkMap;
use testbed_scene::rig::Rig;
use testbed_sim::direct::DirectSimulator;
use testbed_sim::direct_run::{run_direct, DirectRunOptions, InitialGuess};

/// The shipped config on a rig built exactly as it believes itself: these tests are of the
/// filter, and the as-built rig's geometry error would sit in every truth.
fn shipped() -> Config {
    let mut c =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    c.simulator.as_built = None;
    c
}

/// The original testbed's conditions: isotropic pixel noise in the simulator and the filter.
fn config() -> Config {
    let mut c = shipped();
    c.simulator.oblique_noise = false;
    c.estimator.oblique_noise = false;
    c
}

fn summary(config: &Config, seed: u64) -> Summary {
    let run = run_direct(config, &DirectRunOptions { seed, initial: InitialGuess::Config }, |_| {})
        .unwrap();
    let p = SummaryParams {
        steady_state_after: config.run.steady_state_after,
        converged_position_m: config.run.converged_position_m,
        sigma_pixel: config.estimator.sigma_pixel,
        truth: None,
    };
    summarize(&run.rows, &p).unwrap()
}

#[test]
fn converges_from_114_mm_and_10_deg_on_the_first_update_and_beats_the_original() {
    let config = config();
    let i = &config.estimator.initial;
    assert!(
        (Vector3::from(i.position_offset_m).norm() - 0.114).abs() < 0.001
            && i.attitude_offset_deg == 10.0
    );
    // The original Python testbed: 0.31 +/- 0.19 mm, 0.085 deg, 0.67 px against 0.7. One
    // run's mean depends on its noise draw, so compare the mean over eight seeds.
    let seeds = 1..=8u64;
    let summaries: Vec<Summary> = seeds.clone().map(|seed| summary(&config, seed)).collect();
    for (seed, s) in seeds.zip(&summaries) {
        let first = s.first_update.clone().unwrap();
        assert!(
            first.position_error_mm < 5.0 && first.attitude_error_deg < 0.5,
            "seed {seed}: {first:?}"
        );
        assert_eq!(s.updates_to_converge, Some(1), "seed {seed}");
        assert!(s.position_error_mm.mean < 0.5, "seed {seed}: {:?}", s.position_error_mm);
        assert!((s.residual_rms_px - 0.7).abs() < 0.05, "seed {seed}: {}", s.residual_rms_px);
        assert!(
            s.nis_per_dof.mean > 0.9 && s.nis_per_dof.mean < 1.1,
            "seed {seed}: {:?}",
            s.nis_per_dof
        );
        assert_eq!(s.starved_frames, 0);
    }
    let n = summaries.len() as f64;
    let position = summaries.iter().map(|s| s.position_error_mm.mean).sum::<f64>() / n;
    let attitude = summaries.iter().map(|s| s.attitude_error_deg.mean).sum::<f64>() / n;
    assert!(position < 0.31, "mean steady-state position error {position} mm");
    assert!(attitude < 0.085, "mean steady-state attitude error {attitude} deg");
}

#[test]
fn gating_holds_the_estimate_against_mis_association_and_its_absence_does_not() {
    let mut config = config();
    config.simulator.outlier_fraction = 0.05;
    let gated = summary(&config, 1);
    config.estimator.gate.enabled = false;
    let ungated = summary(&config, 1);
    assert!(gated.position_error_mm.mean < 1.0, "gated: {:?}", gated.position_error_mm);
    assert!(
        gated.inside_3sigma > 0.9,
        "gated filter should stay consistent: {}",
        gated.inside_3sigma
    );
    assert!(
        ungated.position_error_mm.mean > 10.0 * gated.position_error_mm.mean,
        "ungated: {:?}",
        ungated.position_error_mm
    );
    // Confidently wrong: the ungated filter's error is far outside its own 3 sigma.
    assert!(ungated.inside_3sigma < 0.2, "ungated inside 3 sigma: {}", ungated.inside_3sigma);
    let last = ungated.stations.last().unwrap();
    assert!(
        last.gated_mean == 0.0 && gated.stations.iter().map(|s| s.gated_mean).sum::<f64>() > 0.0
    );
}

/// Collapse the covariance to micrometres while the estimate is 3 mm off (a model mismatch:
/// the stage moved, or the map is off), then feed 40 frames at one station.
fn collapsed_run(starvation_enabled: bool) -> (Vec<u32>, f64) {
    let mut config = config();
    config.estimator.starvation.enabled = starvation_enabled;
    // No floor, so the collapse is total: the floor is the other half of the cure.
    config.estimator.covariance_floor.position_m = 1e-9;
    config.estimator.covariance_floor.attitude_deg = 1e-9;
    let body = Body::from_config(&config.body).unwrap();
    let map = LandmarkMap::from_body(&body);
    let camera = Camera::from_config(&config.camera);
    let rig = Rig::from_config(&config.stage.geometry);
    let truth = rig.camera_pose(rig.rail_for_standoff(0.4), 0.0);
    let x =
        State { p: truth.p + Vector3::new(0.002, -0.002, 0.001), v: Vector3::zeros(), q: truth.q };
    let cov = Mekf::initial_covariance(1e-5, 1e-6, 1e-5);
    let params = MekfParams::from_config(&config.estimator);
    let mut mekf = Mekf::new(params.clone(), camera.clone(), x, cov);
    let mut sim =
        DirectSimulator::new(camera, body.ellipsoid.clone(), map.clone(), &config.simulator, 7)
            .unwrap();
    let mut obs = Vec::new();
    let mut starvation = Vec::new();
    for _ in 0..40 {
        mekf.propagate(0.1, None);
        sim.observe(&truth, &mut obs);
        let c = mekf.state().p;
        let ms: Vec<Measurement> = obs
            .iter()
            .filter_map(|o| map.get(o.id).map(|l| params.measurement(l, o.pixel, &c)))
            .collect();
        starvation.push(mekf.update(&ms).unwrap().starvation);
    }
    (starvation, (mekf.state().p - truth.p).norm())
}

#[test]
fn starvation_recovery_reacquires_after_a_covariance_collapse() {
    let (with, err_with) = collapsed_run(true);
    let (without, err_without) = collapsed_run(false);
    // Without recovery: every update is empty and the estimate never moves.
    assert!(without.iter().all(|&s| s > 0), "{without:?}");
    assert_eq!(*without.last().unwrap(), 40);
    assert!((err_without - 0.003).abs() < 1e-4, "{err_without}");
    // With it: a few empty updates widen the gate and inflate the covariance until the
    // landmarks are accepted again, and the estimate returns to the truth.
    assert!(with[0] == 1, "the collapse must starve the first update: {with:?}");
    let reacquired = with.iter().position(|&s| s == 0).expect("never re-acquired");
    assert!(reacquired < 15, "{with:?}");
    assert!(with[reacquired..].iter().all(|&s| s == 0), "{with:?}");
    assert!(err_with < 0.5e-3, "{err_with}");
}

#[test]
fn monte_carlo_anees_sits_inside_its_chi_square_bounds() {
    // Isotropic noise, and the shipped model (noise / cos(incidence) in both): consistent
    // either way, as long as the filter assumes what the simulator does.
    for config in [config(), shipped()] {
        anees_inside(&config);
    }
}

fn anees_inside(config: &Config) {
    let runs: Vec<_> = (0..30)
        .map(|i| {
            run_direct(
                config,
                &DirectRunOptions { seed: 100 + i, initial: InitialGuess::Sampled },
                |_| {},
            )
            .unwrap()
            .rows
        })
        .collect();
    let c = consistency(&runs, None).unwrap();
    let from = config.run.steady_state_after as usize;
    for (name, s) in [("position", &c.anees_position), ("attitude", &c.anees_attitude)] {
        let mean = s.mean(from);
        assert!(
            mean > s.lower[from] && mean < s.upper[from],
            "{name}: ANEES {mean} outside [{}, {}]",
            s.lower[from],
            s.upper[from]
        );
        assert!(
            s.inside_fraction(from) > 0.85,
            "{name}: only {} of updates inside",
            s.inside_fraction(from)
        );
    }
    assert!(c.anis.inside_fraction(from) > 0.8, "ANIS inside {}", c.anis.inside_fraction(from));
}
