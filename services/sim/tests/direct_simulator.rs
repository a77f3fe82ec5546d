//! The direct simulator's statistics are the configured ones.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use testbed_config::Config;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::landmarks::LandmarkMap;
use testbed_scene::rig::Rig;
use testbed_sim::direct::{DirectSimulator, SimObservation};

fn setup(
    outlier: f64,
    seed: u64,
) -> (DirectSimulator, Camera, LandmarkMap, testbed_scene::geometry::Pose) {
    let mut config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    config.simulator.outlier_fraction = outlier;
    let body = Body::from_config(&config.body).unwrap();
    let map = LandmarkMap::from_body(&body);
    let camera = Camera::from_config(&config.camera);
    let rig = Rig::from_config(&config.stage.geometry);
    let pose = rig.camera_pose(rig.rail_for_standoff(0.4), 0.0);
    (
        DirectSimulator::new(camera.clone(), body.ellipsoid, map.clone(), &config.simulator, seed)
            .unwrap(),
        camera,
        map,
        pose,
    )
}

fn frames(
    sim: &mut DirectSimulator,
    pose: &testbed_scene::geometry::Pose,
    n: usize,
) -> Vec<Vec<SimObservation>> {
    (0..n)
        .map(|_| {
            let mut v = Vec::new();
            sim.observe(pose, &mut v);
            v
        })
        .collect()
}

#[test]
fn noise_dropout_and_mis_association_rates_match_config() {
    let (mut sim, camera, map, pose) = setup(0.05, 3);
    let fs = frames(&mut sim, &pose, 400);
    let visible = fs.iter().map(|f| f.len()).max().unwrap() as f64 / 0.95; // about the visible count
    let (mut sq, mut raw_sq, mut n, mut outliers, mut total) = (0.0, 0.0, 0.0, 0, 0);
    for f in &fs {
        for o in f {
            total += 1;
            if o.id != o.true_id {
                outliers += 1;
                continue;
            }
            let l = map.get(o.id).unwrap();
            let exact = camera.project(&pose.to_camera(&l.position)).unwrap();
            // The shipped noise model: 0.7 px face-on, divided by cos(incidence).
            let scale = testbed_scene::landmarks::oblique_scale(&l.position, &l.normal, &pose.p);
            sq += ((o.pixel - exact) / scale).norm_squared();
            raw_sq += (o.pixel - exact).norm_squared();
            n += 2.0;
        }
    }
    let sigma = (sq / n).sqrt();
    assert!((sigma - 0.7).abs() < 0.02, "face-on pixel noise {sigma}");
    assert!(
        (raw_sq / n).sqrt() > 1.2,
        "oblique landmarks must be noisier: {}",
        (raw_sq / n).sqrt()
    );
    let outlier_rate = outliers as f64 / total as f64;
    assert!((outlier_rate - 0.05).abs() < 0.01, "mis-association rate {outlier_rate}");
    let mean_reported = total as f64 / fs.len() as f64;
    let dropout = 1.0 - mean_reported / (visible * 0.95 / 0.95);
    assert!(dropout > 0.02 && dropout < 0.10, "dropout {dropout}");
}

#[test]
fn same_seed_same_observations_different_seed_different_noise() {
    let (mut a, _, _, pose) = setup(0.0, 9);
    let (mut b, _, _, _) = setup(0.0, 9);
    let (mut c, _, _, _) = setup(0.0, 10);
    let (fa, fb, fc) =
        (frames(&mut a, &pose, 3), frames(&mut b, &pose, 3), frames(&mut c, &pose, 3));
    assert_eq!(fa, fb);
    assert_ne!(fa, fc);
}
