//! One iterated MEKF update with 140 landmarks (the default map's count, all treated as
//! visible so the batch is the worst case), from a converged prior and from the poor initial
//! guess (114 mm / 10 deg), each with the gate on.

// A benchmark states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{UnitQuaternion, Vector2, Vector3};
use testbed_estimator::mekf::{chi2_2dof_quantile, Measurement, Mekf, MekfParams, State};
use testbed_scene::camera::{Camera, Distortion};
use testbed_scene::geometry::{axis_angle, Pose};

fn scene() -> (Camera, Pose, Vec<Measurement>) {
    let camera = Camera {
        width: 1536,
        height: 864,
        fx: 1182.61,
        fy: 1182.61,
        cx: 767.5,
        cy: 431.5,
        dist: Distortion { k1: 0.012, k2: -0.03, p1: 0.0005, p2: -0.0003, k3: 0.0 },
        max_normalized_radius: 1.0,
    };
    let truth = Pose::new(
        Vector3::new(0.4, 0.0, 0.0),
        UnitQuaternion::rotation_between(&-Vector3::x(), &Vector3::z()).unwrap_or_default(),
    );
    // 140 points on the camera-facing cap of the body, deterministic sub-pixel "noise".
    let ms = (0..140)
        .map(|k| {
            let az = -1.0 + 2.0 * (k % 14) as f64 / 13.0;
            let el = -0.7 + 1.4 * (k / 14) as f64 / 9.0;
            let l = Vector3::new(
                0.08 * az.cos() * el.cos(),
                0.065 * az.sin() * el.cos(),
                0.05 * el.sin(),
            );
            let pixel = camera.project(&truth.to_camera(&l)).unwrap_or_default()
                + Vector2::new((k as f64).sin() * 0.7, (k as f64 * 1.3).cos() * 0.7);
            Measurement { landmark: l, pixel, sigma_px: 0.7, marker: None }
        })
        .collect();
    (camera, truth, ms)
}

fn params() -> MekfParams {
    MekfParams {
        at_rest_sigma_mps: None,
        sigma_pixel: 0.7,
        oblique_noise: false,
        accel_psd: 1e-9,
        attitude_psd: 1e-10,
        feed_forward_fraction: 0.02,
        max_iterations: 10,
        tol_position_m: 1e-7,
        tol_attitude_rad: 1e-7,
        gate_enabled: true,
        gate_chi2: chi2_2dof_quantile(0.999),
        starvation_enabled: true,
        min_accepted: 4,
        min_accepted_wide: 4,
        wide_attitude_rad: 1.0,
        max_sigma: [1.0, 1.0],
        shared_px: 0.0,
        gate_growth: 1.5,
        max_gate_factor: 1000.0,
        covariance_inflation: 10.0,
        floor_position_m: 2e-5,
        floor_attitude_rad: 0.002f64.to_radians(),
    }
}

fn bench(c: &mut Criterion) {
    let (camera, truth, ms) = scene();
    let converged =
        State { p: truth.p + Vector3::new(1e-4, -1e-4, 2e-4), v: Vector3::zeros(), q: truth.q };
    let cov = Mekf::initial_covariance(3e-4, 1e-4, 1e-3);
    let filter = Mekf::new(params(), camera.clone(), converged, cov);
    c.bench_function("mekf_update_140_converged", |b| {
        b.iter_batched_ref(
            || filter.clone(),
            |f| black_box(f.update(black_box(&ms))),
            criterion::BatchSize::SmallInput,
        )
    });
    let poor = State {
        p: truth.p + Vector3::new(0.066, -0.066, 0.066),
        v: Vector3::zeros(),
        q: truth.q * axis_angle(&Vector3::new(1.0, -1.0, 1.0), 10f64.to_radians()),
    };
    let filter =
        Mekf::new(params(), camera, poor, Mekf::initial_covariance(0.1, 0.01, 10f64.to_radians()));
    c.bench_function("mekf_update_140_from_114mm_10deg", |b| {
        b.iter_batched_ref(
            || filter.clone(),
            |f| black_box(f.update(black_box(&ms))),
            criterion::BatchSize::SmallInput,
        )
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
