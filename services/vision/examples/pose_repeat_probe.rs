//! Whether the corners' repeated-error model is right where it matters, at the pose: per view, the corners averaged over FRAMES frames at rest (what is left is their held
//! bias) go through one update of the filter's own estimator from the true pose with a wide
//! prior; its error against the truth, weighed by the covariance it reports, is that view's
//! NEES. Over many views (stand-offs x turntable angles) the mean is 3 for a noise model that
//! is right, below for one too wide, above for one too narrow: no filter dynamics, no
//! calibration error (the shipped config, the rig as built, the truth exact). Printed for the
//! configured model, for it with the fixed part per corner `calibrate rig` fits beside it
//! (0.056 px in quadrature), and for a model that takes the bias face-on and grows it by
//! 1 / cos(incidence) (0.166 px per m).
//!
//! `cargo run --release -p testbed-vision --example pose_repeat_probe -- [--config FILE] [FRAMES [TURNTABLE_DEG...]]`
//! (FILE: another config, e.g. the shipped one with `testbed config set` of its light,
//! stations or relief; the stations are its `run.stations_m`, the light its first).

// A probe states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Vector2, Vector3};
use testbed_estimator::estimator::{Belief, Estimator, FrameMeta, Model, RepeatNoise};
use testbed_estimator::mekf::{Mekf, MekfParams, State};
use testbed_scene::geometry::log_map;

fn main() {
    let (config, args) = common::config_and_numbers();
    let frames = args.first().map_or(6, |f| *f as u64);
    let turntable: Vec<f64> = if args.len() > 1 { args[1..].to_vec() } else { vec![0.0] };

    let mut probe = common::Probe::new(config);
    let config = probe.config.clone();
    let configured = RepeatNoise::from_config(&config.estimator.repeat_noise).expect("enabled");
    let before = RepeatNoise {
        bias_px: 0.0,
        bias_px_per_m: 0.166,
        oblique_bias: true,
        marker_shared: Some(0.17),
        ..configured
    };
    // The update sees the mean of `frames` frames: their white noise averaged.
    let averaged =
        |r: RepeatNoise| RepeatNoise { white_px: r.white_px / (frames as f64).sqrt(), ..r };
    let model = |repeat: RepeatNoise| Model {
        params: MekfParams::from_config(&config.estimator),
        camera: probe.camera.clone(),
        map: probe.map.clone(),
        map_sigma_m: None,
        feed_forward: false,
        repeat: Some(averaged(repeat)),
        survey_lights: None,
        survey_poses: Default::default(),
        shared_off_survey: None,
    };
    // The fixed part `calibrate rig` fits beside the slope, which the estimator leaves out.
    let with_fixed = RepeatNoise { bias_px: 0.0558, ..configured };
    let models = [
        ("configured", model(configured)),
        ("with a fixed 0.056 px", model(with_fixed)),
        ("face-on, grown by 1 / cos", model(before)),
    ];

    println!("{frames} frames at rest per view, turntable {turntable:?} deg; NEES of one update on the mean corners");
    println!("| stand-off (m) | views | model | mean NEES position | mean NEES attitude | RMS error (um) | reported 1-sigma (um) |");
    println!("|---|---|---|---|---|---|---|");
    for &standoff in &config.run.stations_m {
        let rail = probe.rig.rail_for_standoff(standoff);
        // Per model: (NEES position, NEES attitude, error^2, trace P / 3) per view.
        let mut per: Vec<Vec<(f64, f64, f64, f64)>> = vec![Vec::new(); models.len()];
        for tt in &turntable {
            let common::AtRest { corners: seen, pose: truth, .. } =
                probe.at_rest(rail, tt.to_radians(), frames);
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
