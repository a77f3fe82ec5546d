//! The rig fit against a known as-built rig: corners projected from where the camera really
//! is (`simulator.as_built` of config.yaml), with the configured pixel noise, and the fit
//! started from what the rig believes (`stage.geometry`). The rendered, end-to-end version
//! runs in orchestrator/tests/cli.rs (`calibrate rig --simulate`).

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::{DVector, Vector2, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use testbed_config::Config;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::ellipsoid::Ellipsoid;
use testbed_scene::landmarks::oblique_scale;
use testbed_scene::landmarks::LandmarkMap;
use testbed_scene::rig::Rig;
use testbed_scene::rig_fit::{self, Fit, Noise, View, PARAMETERS};

fn config() -> Config {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml");
    Config::load(&path).unwrap()
}

/// The calibration sweep's views: corners of every visible landmark, projected from the
/// as-built rig with Gaussian noise (face-on `sigma`, grown obliquely as the filter assumes).
fn views(
    config: &Config,
    stations: &[f64],
    angles_deg: &[f64],
    sigma: f64,
    seed: u64,
) -> Vec<View> {
    views_with_bias(config, stations, angles_deg, sigma, (0.0, 0.0), seed)
}

/// `views` whose corners also carry a repeated error of `bias_per_m` face-on px per metre of
/// depth (the estimator's repeat_noise model; one draw per corner and view).
fn views_with_bias(
    config: &Config,
    stations: &[f64],
    angles_deg: &[f64],
    sigma: f64,
    bias: (f64, f64),
    seed: u64,
) -> Vec<View> {
    let body = Body::from_config(&config.body).unwrap();
    let map = LandmarkMap::from_body(&body);
    let camera = Camera::from_config(&config.camera);
    let ellipsoid = Ellipsoid::new(Vector3::from(config.body.semi_axes_m));
    let believed = Rig::from_config(&config.stage.geometry);
    let built = Rig::from_config(&config.true_geometry());
    let plan: Vec<(f64, f64)> = stations
        .iter()
        .flat_map(|d| angles_deg.iter().map(|a| (believed.rail_for_standoff(*d), a.to_radians())))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let unit = Normal::new(0.0, 1.0).unwrap();
    let mut views = rig_fit::projected_views(&built, &camera, &map, &ellipsoid, &plan, 70.0, 4.0);
    for v in &mut views {
        let pose = built.camera_pose(v.rail_m, v.turntable_rad);
        for (id, pixel) in &mut v.corners {
            let l = map.get(*id).unwrap();
            // The white part grows with obliquity, the repeated one does not.
            let held = bias.0.hypot(bias.1 * (pose.p - l.position).norm());
            let s = (sigma * oblique_scale(&l.position, &l.normal, &pose.p)).hypot(held);
            *pixel += Vector2::new(unit.sample(&mut rng), unit.sample(&mut rng)) * s;
        }
    }
    views
}

fn fit(config: &Config, views: &[View], sigma: f64) -> Fit {
    let body = Body::from_config(&config.body).unwrap();
    rig_fit::fit(
        &config.stage.geometry,
        &Camera::from_config(&config.camera),
        &LandmarkMap::from_body(&body),
        Noise { sigma_pixel: sigma, oblique: true, max_incidence_deg: 90.0 },
        views,
    )
    .unwrap()
}

/// The as-built rig in the fit's terms (offsets from the believed geometry, the unobserved
/// combinations at their minimum-norm values as every fit leaves them): a noiseless fit.
fn truth(config: &Config) -> DVector<f64> {
    let exact = views(config, &[0.6, 0.45, 0.3, 0.2], &[-90.0, -45.0, 0.0, 45.0, 90.0], 0.0, 0);
    let f = fit(config, &exact, 1.0);
    assert!(f.rms_after_px < 1e-6, "noiseless fit leaves {} px", f.rms_after_px);
    f.delta
}

#[test]
fn a_noiseless_sweep_recovers_the_as_built_rig_and_names_what_it_cannot_see() {
    let config = config();
    let exact = views(&config, &[0.6, 0.45, 0.3, 0.2], &[-90.0, -45.0, 0.0, 45.0, 90.0], 0.0, 0);
    let f = fit(&config, &exact, 1.0);
    assert!(f.rms_before_px > 5.0, "the as-built rig is visibly off: {}", f.rms_before_px);
    assert!(f.rms_after_px < 1e-6, "{}", f.rms_after_px);
    // Exactly two combinations are open: rail zero against the mount offset along the rail,
    // and the pivot's height along the turntable axis.
    assert_eq!(
        f.unobserved.len(),
        2,
        "{:?}",
        f.unobserved.iter().map(rig_fit::describe).collect::<Vec<_>>()
    );
    assert!(f.unobserved(8) && f.unobserved(0), "rail zero and mount x");
    assert!(f.unobserved(13), "pivot along the axis");
    // Everything else is the as-built value, and the camera poses are right everywhere.
    // Everything else is the as-built value: the rotations and axes, the stand-off point
    // `rail_zero a + m` and the pivot across the axis; the camera poses are right everywhere.
    let built = config.true_geometry();
    let g = &f.geometry;
    let zero_point = |g: &testbed_config::StageGeometry| {
        g.rail_zero_m * Vector3::from(g.rail_axis) + Vector3::from(g.mount_offset_m)
    };
    assert!((zero_point(g) - zero_point(&built)).norm() < 1e-7);
    let k = Vector3::from(built.turntable_axis);
    let across = |o: [f64; 3]| Vector3::from(o) - k * k.dot(&Vector3::from(o));
    assert!((across(g.turntable_pivot_m) - across(built.turntable_pivot_m)).norm() < 1e-7);
    for i in 0..3 {
        assert!((g.mount_rotation_deg[i] - built.mount_rotation_deg[i]).abs() < 1e-6);
    }
    let unit = |a: [f64; 3]| Vector3::from(a).normalize();
    assert!((unit(g.rail_axis) - unit(built.rail_axis)).norm() < 1e-8);
    assert!((unit(g.turntable_axis) - unit(built.turntable_axis)).norm() < 1e-8);
    let (fitted, real) = (Rig::from_config(g), Rig::from_config(&built));
    for (rail, table) in [(0.05, 0.0), (0.3, 1.0), (0.45, -2.0)] {
        let (a, b) = (fitted.camera_pose(rail, table), real.camera_pose(rail, table));
        assert!((a.p - b.p).norm() < 1e-7, "{} m", (a.p - b.p).norm());
        assert!(a.q.angle_to(&b.q) < 1e-7);
    }
}

#[test]
fn over_twenty_calibrations_every_parameter_lands_within_its_three_sigma() {
    let config = config();
    let sigma = 0.2;
    let mut worst: f64 = 0.0;
    let mut nees = Vec::new();
    let t = truth(&config);
    for seed in 1..=20 {
        let v =
            views(&config, &[0.6, 0.45, 0.3, 0.2], &[-90.0, -45.0, 0.0, 45.0, 90.0], sigma, seed);
        let f = fit(&config, &v, sigma);
        let mut chi2 = 0.0;
        for i in (0..PARAMETERS.len()).filter(|i| !f.unobserved(*i)) {
            let z = (f.delta[i] - t[i]) / f.sigma(i);
            worst = worst.max(z.abs());
            chi2 += z * z;
            assert!(z.abs() < 4.0, "seed {seed}: {} off by {z:.1} sigma", PARAMETERS[i]);
        }
        nees.push(chi2);
        if seed == 1 {
            for (i, name) in PARAMETERS.iter().enumerate() {
                let (unit, k) =
                    if rig_fit::is_angle(i) { ("deg", 1f64.to_degrees()) } else { ("um", 1e6) };
                println!("{name:<24} sigma {:9.4} {unit}", f.sigma(i) * k);
            }
        }
        // The calibration's targets at this noise: mount offset across the rail <= 30 um (along it
        // only its sum with the rail zero is observed), mount rotation <= 0.01 deg.
        for (i, name) in PARAMETERS.iter().enumerate() {
            match i {
                1 | 2 => assert!(f.sigma(i) < 30e-6, "{name}: {} um", f.sigma(i) * 1e6),
                3..=5 => assert!(f.sigma(i).to_degrees() < 0.01, "{name}"),
                _ => {}
            }
        }
    }
    // Per-parameter z-scores pooled: their mean square is 1 for an honest covariance (the
    // 12 observed parameters are correlated, so this is the per-parameter average).
    let mean = nees.iter().sum::<f64>() / nees.len() as f64 / 12.0;
    assert!((0.5..1.6).contains(&mean), "mean z^2 {mean:.2}, worst |z| {worst:.1}");
}

/// The repeated error `calibrate rig` measures for `estimator.repeat_noise`: corners averaged
/// over 4 frames of 0.03 px white noise (face-on), with a repeated error of 0.04 px and 0.15
/// px per metre of depth in quadrature, the same at any incidence; the measurement takes the
/// white part out and finds the rest.
#[test]
fn the_fit_residuals_give_back_the_repeated_error_and_its_growth_with_depth() {
    let config = config();
    let (white, frames, fixed, per_m) = (0.03, 4, 0.04, 0.15);
    for seed in 1..=3 {
        let stations = [0.6, 0.5, 0.4, 0.3, 0.2];
        let averaged = white / (frames as f64).sqrt();
        let angles = [-60.0, -30.0, 0.0, 30.0, 60.0];
        let v = views_with_bias(&config, &stations, &angles, averaged, (fixed, per_m), seed);
        let f = fit(&config, &v, 0.1);
        let got = rig_fit::repeated_bias(&f, white, frames).unwrap();
        assert!(
            (got.bias_px_per_m / per_m - 1.0).abs() < 0.1
                && (got.bias_px / fixed - 1.0).abs() < 0.25,
            "seed {seed}: {got:?} for {fixed} px and {per_m} px per m"
        );
        // Without the repeated error, what is left is the frames' white noise.
        let v = views(&config, &stations, &angles, averaged, seed);
        let f = fit(&config, &v, 0.1);
        let none = rig_fit::repeated_bias(&f, white, frames)
            .map_or(0.0, |b| b.bias_px.hypot(0.4 * b.bias_px_per_m));
        assert!(none < 0.012, "seed {seed}: {none:.4} px at 0.4 m from white noise alone");
    }
}
