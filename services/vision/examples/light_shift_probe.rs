//! How far a change of light moves natural features on the body, and the pose with them
//! (the natural path's realistic case; BENCHMARKS.md prints its output). At one stand-off and the
//! true pose, a frame under the survey's light and one under another: ORB keypoints of both,
//! each cast from the true pose onto the map's ellipsoid, paired across the two frames (the
//! same descriptor within a few pixels). Per pair, the shift of the apparent feature on the
//! body; over the pairs, its mean (the coherent part, which a pose absorbs) and the scatter
//! about it. Then the pose a solver finds from the second frame's pixels against the first
//! frame's points, as a filter with a map surveyed under the first light would: its error is
//! what the light change does to the estimate. The fit's NEES, each pair's noise the two
//! frames' ORB jitter (the first row's scatter) and `natural.repeat_noise.light_px_per_deg`
//! per degree, tests the light's term: about 3 when it holds.
//!
//! `cargo run --release -p testbed-vision --example light_shift_probe -- [STANDOFF_M...]`

// A probe states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use nalgebra::Vector3;
use testbed_config::Config;
use testbed_config::Light;
use testbed_estimator::association::{cast, Cast, Feature};
use testbed_estimator::mekf::{Measurement, Mekf, MekfParams, State};
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::geometry::Pose;
use testbed_scene::rig::Rig;
use testbed_sim::scene;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::markers::marker_bitmaps;
use testbed_vision::natural::OrbDetector;
use testbed_vision::pnp;

/// Pairing across the two frames: within this many pixels and Hamming bits.
const PAIR_PX: f64 = 4.0;
const PAIR_BITS: u32 = 40;

fn hamming(a: &[u8; 32], b: &[u8; 32]) -> u32 {
    a.iter().zip(b).map(|(x, y)| (x ^ y).count_ones()).sum()
}

fn main() {
    let args: Vec<f64> = std::env::args().skip(1).map(|a| a.parse().expect("numbers")).collect();
    let standoffs = if args.is_empty() { vec![0.5, 0.3] } else { args };
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml");
    let mut config = Config::load(&path).unwrap();
    config.simulator.as_built = None;
    let body = Body::from_config(&config.body).unwrap();
    let markers = marker_bitmaps(config.body.marker_dictionary, body.pads.len()).unwrap();
    let mut renderer = scene::renderer(&config, &body, markers).unwrap();
    let mut orb = OrbDetector::new(&config.natural).unwrap();
    let camera = Camera::from_config(&config.camera);
    let rig = Rig::from_config(&config.stage.geometry);
    let light = |arm: f64, el: f64| Light {
        level: 1.0,
        arm_rad: f64::to_radians(arm),
        elevation_rad: f64::to_radians(el),
    };
    let survey = light(40.0, 30.0);
    let mut detect = |rail: f64, l: &Light, frame: u64| -> (Pose, Vec<(Feature, Vector3<f64>)>) {
        let sc = scene::scene(&config, rail, 0.0, l, 1, frame);
        let mut px = vec![0u8; renderer.width() * renderer.height()];
        renderer.render(&sc, &mut px).unwrap();
        let image = borrow_mono8(&px, renderer.width(), renderer.height()).unwrap();
        let mut found = Vec::new();
        orb.detect(&image, None, &mut found).unwrap();
        let (margin, max_inc) =
            (config.natural.marker_margin_m, config.natural.max_incidence_deg.to_radians());
        let cast_ok = |f: &Feature| match cast(&camera, &body, &sc.pose, &f.pixel, margin, max_inc)
        {
            Cast::Surface(x, _) => Some((*f, x)),
            _ => None,
        };
        let out = found.iter().filter_map(cast_ok).collect();
        (sc.pose, out)
    };
    println!("survey light arm 40 / elevation 30 deg, turntable 0; shifts on the body (mm)");
    println!("| stand-off (m) | arm / elevation (deg) | angle to the survey's light (deg) | pairs | mean shift (mm) | scatter per axis (mm) | scatter per axis (px) | pose error (mm) | along the line of sight (mm) | NEES of the fit |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    // The repeat model under test: the shipped natural.repeat_noise.
    let per_deg = config.natural.repeat_noise.light_px_per_deg;
    let mut changed = Vec::new();
    for &standoff in &standoffs {
        let rail = rig.rail_for_standoff(standoff);
        let (truth, reference) = detect(rail, &survey, 0);
        // ORB's jitter between two frames detected afresh (per axis, px): the first row's.
        let mut jitter = 0.0;
        // The first row: the survey's light again, the next frame (its own render noise).
        let settings = [(40.0, 30.0), (50.0, 30.0), (20.0, 30.0), (80.0, 30.0), (40.0, 12.0)];
        let settings = settings.into_iter().chain([(50.0, 12.0), (20.0, 12.0), (80.0, 12.0)]);
        for (arm, el) in settings {
            let run = light(arm, el);
            let (_, features) = detect(rail, &run, 1);
            let mut shifts = Vec::new();
            let mut points = Vec::new();
            for (f, x) in &features {
                let best = reference
                    .iter()
                    .filter(|(r, _)| (r.pixel - f.pixel).norm() < PAIR_PX)
                    .map(|(r, rx)| (hamming(&r.descriptor, &f.descriptor), rx))
                    .min_by_key(|(d, _)| *d);
                if let Some((_, rx)) = best.filter(|(d, _)| *d <= PAIR_BITS) {
                    shifts.push(x - rx);
                    points.push((*rx, f.pixel));
                }
            }
            let n = shifts.len().max(1) as f64;
            let mean = shifts.iter().sum::<Vector3<f64>>() / n;
            let scatter =
                (shifts.iter().map(|s| (s - mean).norm_squared()).sum::<f64>() / (3.0 * n)).sqrt();
            let at = rig.light_position_body(&run, config.light.distance_m, 0.0);
            let from = rig.light_position_body(&survey, config.light.distance_m, 0.0);
            let angle = at.cross(&from).norm().atan2(at.dot(&from)).to_degrees();
            let (err, los) = match pnp::solve(&camera, &points) {
                Ok(s) => {
                    let e = s.pose.p - truth.p;
                    let u = truth.p.normalize();
                    (e.norm() * 1e3, e.dot(&u) * 1e3)
                }
                Err(_) => (f64::NAN, f64::NAN),
            };
            if angle < 1e-9 {
                jitter = scatter * camera.fx / standoff;
            }
            // The filter's view: the pairs as independent measurements with the jitter of two
            // fresh detections and the light's term, from a wide prior at the truth; how far
            // the fit lands, in its own sigmas.
            let sigma = jitter.hypot(per_deg * angle);
            let ms: Vec<Measurement> = points
                .iter()
                .map(|(l, px)| Measurement {
                    landmark: *l,
                    pixel: *px,
                    sigma_px: sigma,
                    marker: None,
                })
                .collect();
            let mut params = MekfParams::from_config(&config.estimator);
            params.gate_enabled = false;
            params.min_accepted = 6;
            params.floor_position_m = 0.0;
            let state = State { p: truth.p, v: Vector3::zeros(), q: truth.q };
            let mut mekf =
                Mekf::new(params, camera.clone(), state, Mekf::initial_covariance(0.1, 0.1, 0.2));
            let nees = match mekf.update(&ms) {
                Ok(r) if r.accepted() => {
                    let e = mekf.state().p - truth.p;
                    let c = mekf.covariance().fixed_view::<3, 3>(0, 0).into_owned();
                    c.try_inverse().map_or(f64::NAN, |ci| (e.transpose() * ci * e)[0])
                }
                _ => f64::NAN,
            };
            if angle > 1.0 && nees.is_finite() {
                changed.push(nees);
            }
            println!(
                "| {standoff:.2} | {arm:.0} / {el:.0} | {angle:.1} | {} | {:.3} | {:.3} | {:.2} | {err:.3} | {los:.3} | {nees:.1} |",
                shifts.len(),
                mean.norm() * 1e3,
                scatter * 1e3,
                scatter * camera.fx / standoff,
            );
        }
    }
    let n = changed.len().max(1) as f64;
    println!(
        "\nmean NEES of the fit over the {} light changes: {:.2} (3 when the model holds)",
        changed.len(),
        changed.iter().sum::<f64>() / n
    );
}
