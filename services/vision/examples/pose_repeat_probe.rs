//! Whether the corners' repeated-error model is right where it matters, at the pose (issue
//! 15): per view, the corners averaged over FRAMES frames at rest (what is left is their held
//! bias) go through one update of the filter's own estimator from the true pose with a wide
//! prior; its error against the truth, weighed by the covariance it reports, is that view's
//! NEES. Over many views (stand-offs x turntable angles) the mean is 3 for a noise model that
//! is right, below for one too wide, above for one too narrow: no filter dynamics, no
//! calibration error (the shipped config, the rig as built, the truth exact). Printed for the
//! configured model, for it without its fixed part (`bias_px`), and for the one before session
//! 14 (the bias face-on, 0.166 px per m, grown by 1 / cos(incidence)).
//!
//! `cargo run --release -p testbed-vision --example pose_repeat_probe -- [FRAMES [TURNTABLE_DEG...]]`

// A probe states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Matrix3, Vector2, Vector3};
use testbed_core::body::Body;
use testbed_core::camera::Camera;
use testbed_core::estimator::{Belief, Estimator, FrameMeta, Model, RepeatNoise};
use testbed_core::geometry::log_map;
use testbed_core::landmarks::LandmarkMap;
use testbed_core::mekf::{Mekf, MekfParams, State};
use testbed_core::rig::Rig;
use testbed_core::Config;
use testbed_sim::scene;
use testbed_vision::aruco::ArucoDetector;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::markers::marker_bitmaps;

fn main() {
    let args: Vec<f64> = std::env::args().skip(1).map(|a| a.parse().expect("numbers")).collect();
    let frames = args.first().map_or(6, |f| *f as u64);
    let turntable: Vec<f64> = if args.len() > 1 { args[1..].to_vec() } else { vec![0.0] };

    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml");
    let config = Config::load(&path).unwrap();
    let body = Body::from_config(&config.body).unwrap();
    let markers = marker_bitmaps(config.body.marker_dictionary, body.pads.len()).unwrap();
    let mut renderer = scene::renderer(&config, &body, markers).unwrap();
    let mut detector = ArucoDetector::new(config.body.marker_dictionary, &config.detector).unwrap();
    let map = LandmarkMap::from_body(&body);
    let camera = Camera::from_config(&config.camera);
    let rig = Rig::from_config(&config.stage.geometry);
    let configured = RepeatNoise::from_config(&config.estimator.repeat_noise).expect("enabled");
    let before = RepeatNoise {
        bias_px: 0.0,
        bias_px_per_m: 0.166,
        oblique_bias: true,
        marker_shared: Some(0.17),
        ..configured
    };
    let model = |repeat: RepeatNoise| Model {
        params: MekfParams::from_config(&config.estimator),
        camera: camera.clone(),
        map: map.clone(),
        map_sigma_m: None,
        feed_forward: false,
        repeat: Some(repeat),
        survey_lights: None,
    };
    let depth_only = RepeatNoise { bias_px: 0.0, ..configured };
    let models = [
        ("configured", model(configured)),
        ("configured without bias_px", model(depth_only)),
        ("before session 14", model(before)),
    ];

    println!("{frames} frames at rest per view, turntable {turntable:?} deg; NEES of one update on the mean corners");
    println!("| stand-off (m) | views | model | mean NEES position | mean NEES attitude | RMS error (um) | reported 1-sigma (um) |");
    println!("|---|---|---|---|---|---|---|");
    let mut px = vec![0u8; renderer.width() * renderer.height()];
    for &standoff in &config.run.stations_m {
        let rail = rig.rail_for_standoff(standoff);
        // Per model: (NEES position, NEES attitude, error^2, trace P / 3) per view.
        let mut per: Vec<Vec<(f64, f64, f64, f64)>> = vec![Vec::new(); models.len()];
        for tt in &turntable {
            let mut seen: BTreeMap<u32, Vec<Vector2<f64>>> = BTreeMap::new();
            let mut truth = None;
            for frame in 0..frames {
                let sc = scene::scene(
                    &config,
                    rail,
                    tt.to_radians(),
                    &config.run.first_light(),
                    1,
                    frame,
                );
                renderer.render(&sc, &mut px).unwrap();
                let mut found = Vec::new();
                let image = borrow_mono8(&px, renderer.width(), renderer.height()).unwrap();
                detector.detect(&image, &mut found).unwrap();
                for d in found.iter().filter(|d| (d.id as usize) < body.pads.len()) {
                    for (k, c) in d.corners.iter().enumerate() {
                        seen.entry(d.id * 4 + k as u32).or_default().push(*c);
                    }
                }
                truth = Some(sc.pose);
            }
            let truth = truth.expect("a frame");
            // Whole markers seen in every frame, their corners in order (one block each).
            let mut whole: BTreeMap<u32, u32> = BTreeMap::new();
            for (id, v) in &seen {
                if v.len() as u64 == frames {
                    *whole.entry(id / 4).or_default() += 1;
                }
            }
            let pixels: Vec<(u32, Vector2<f64>)> = seen
                .iter()
                .filter(|(id, _)| whole.get(&(*id / 4)) == Some(&4))
                .map(|(id, v)| (*id, v.iter().sum::<Vector2<f64>>() / v.len() as f64))
                .collect();
            if pixels.len() < 24 {
                continue;
            }
            let light = config.run.first_light();
            let meta = FrameMeta {
                seq: 0,
                station: 0,
                t_s: 0.0,
                stage_pose: truth,
                light,
                turntable_rad: tt.to_radians(),
            };
            let start = Belief {
                state: State { p: truth.p, v: Vector3::zeros(), q: truth.q },
                cov: Mekf::initial_covariance(0.01, 0.01, 1f64.to_radians()),
            };
            for (k, (_, m)) in models.iter().enumerate() {
                let mut est = Estimator::new(m.clone(), start);
                let b = est.step(&meta, pixels.clone(), None).unwrap().belief;
                let ep = b.state.p - truth.p;
                let eq = log_map(&(truth.q.inverse() * b.state.q));
                let pp: Matrix3<f64> = b.cov.fixed_view::<3, 3>(0, 0).into_owned();
                let pq: Matrix3<f64> = b.cov.fixed_view::<3, 3>(6, 6).into_owned();
                let nees = |e: &Vector3<f64>, p: &Matrix3<f64>| {
                    e.dot(&p.cholesky().expect("a covariance").solve(e))
                };
                per[k].push((nees(&ep, &pp), nees(&eq, &pq), ep.norm_squared(), pp.trace() / 3.0));
            }
        }
        for (k, (name, _)) in models.iter().enumerate() {
            let v = &per[k];
            let n = v.len().max(1) as f64;
            let mean = |f: fn(&(f64, f64, f64, f64)) -> f64| v.iter().map(f).sum::<f64>() / n;
            println!(
                "| {standoff:.2} | {} | {name} | {:.2} | {:.2} | {:.1} | {:.1} |",
                v.len(),
                mean(|x| x.0),
                mean(|x| x.1),
                (mean(|x| x.2) / 3.0).sqrt() * 1e6,
                mean(|x| x.3).sqrt() * 1e6
            );
        }
    }
}
