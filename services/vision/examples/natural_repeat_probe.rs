//! How a natural landmark's error splits into what repeats at rest and what does not, per
//! stand-off (`natural.repeat_noise`; BENCHMARKS.md prints its output): the natural front end
//! as the detect daemon runs it (KLT between frames at rest, ORB and guided matching when too
//! few tracks survive) on frames rendered at the true pose, the prior the truth with a small
//! covariance, each track's pixel against its map landmark projected from the truth. Per
//! landmark, the mean over a station's frames is the part that repeats, the scatter about it
//! the part that does not; both per axis, RMS, in units of the oblique scale like
//! `natural.sigma_px`. Associations off by more than `OUTLIER_PX` (wrong matches) are left out
//! and counted.
//!
//! `cargo run --release -p testbed-vision --example natural_repeat_probe -- MAP [FRAMES [keypoints]]`
//! (MAP: a natural map of the shipped body on the aligned rig, `simulator.as_built: null`).

// A probe states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::Vector2;
use testbed_config::Config;
use testbed_estimator::mekf::Mekf;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::landmarks::oblique_scale;
use testbed_scene::lighting::InView;
use testbed_scene::natural_map::NaturalMap;
use testbed_scene::rig::Rig;
use testbed_sim::scene;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::markers::marker_bitmaps;
use testbed_vision::natural::NaturalTracker;
use testbed_vision::Prior;

/// The oblique scales (1 / cos incidence) the held error is binned by, each bin from its value.
const SCALE_BINS: [f64; 4] = [1.0, 1.25, 1.6, 2.2];

/// A track this far from its landmark's true projection is a wrong association.
const OUTLIER_PX: f64 = 5.0;

fn main() {
    let mut args = std::env::args().skip(1);
    let map_path = args.next().expect("the natural map's path");
    let frames: u64 = args.next().map_or(10, |f| f.parse().expect("a frame count"));
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml");
    let mut config = Config::load(&path).unwrap();
    config.simulator.as_built = None;
    // `keypoints`: the landmarks where ORB and KLT put them, not aligned (`natural.direct`).
    if args.next().as_deref() == Some("keypoints") {
        config.natural.direct.enabled = false;
    }
    let body = Body::from_config(&config.body).unwrap();
    let markers = marker_bitmaps(config.body.marker_dictionary, body.pads.len()).unwrap();
    let mut renderer = scene::renderer(&config, &body, markers).unwrap();
    let map = NaturalMap::read(Path::new(&map_path)).unwrap();
    let landmarks = map.landmark_map();
    let camera = Camera::from_config(&config.camera);
    let rig = Rig::from_config(&config.stage.geometry);
    let in_view = InView::new(&config, body.clone());
    let light = config.run.first_light();
    let (w, h) = (renderer.width(), renderer.height());

    println!("{frames} frames at rest per stand-off, turntable 0; per axis RMS, face-on (px)");
    println!("| stand-off (m) | landmarks | held (px) | white (px) | held / sigma_px | wrong associations | held in px by oblique scale 1, 1.25, 1.6, 2.2 (landmarks) |");
    println!("|---|---|---|---|---|---|---|");
    for &standoff in &config.run.stations_m {
        let rail = rig.rail_for_standoff(standoff);
        let mut tracker = NaturalTracker::new(&config, &map).unwrap();
        let mut per: BTreeMap<u32, Vec<Vector2<f64>>> = BTreeMap::new();
        let mut scales: BTreeMap<u32, f64> = BTreeMap::new();
        let (mut prev, mut wrong) = (None::<Vec<u8>>, 0);
        for frame in 0..frames {
            let sc = scene::scene(&config, rail, 0.0, &light, 1, frame);
            let mut px = vec![0u8; w * h];
            renderer.render(&sc, &mut px).unwrap();
            let image = borrow_mono8(&px, w, h).unwrap();
            let before = prev.as_ref().map(|p| borrow_mono8(p, w, h).unwrap());
            let prior = Prior { pose: sc.pose, cov: Mekf::initial_covariance(2e-4, 1e-4, 2e-4) };
            let shadows = in_view.shadows(&light, 0.0);
            tracker.process(before.is_some(), &image, Some(&prior), shadows.as_ref()).unwrap();
            for t in tracker.tracks() {
                let l = landmarks.get(t.id).unwrap();
                let Some(o) = camera.observe(&sc.pose, &l.position) else { continue };
                let e = t.pixel - o.pixel;
                if e.norm() > OUTLIER_PX {
                    wrong += 1;
                    continue;
                }
                let scale = oblique_scale(&l.position, &l.normal, &sc.pose.p);
                per.entry(t.id).or_default().push(e / scale);
                scales.insert(t.id, scale);
            }
            prev = Some(px);
        }
        let (mut held, mut white, mut n_held, mut n_white) = (0.0, 0.0, 0usize, 0usize);
        // The held error in pixels (not divided by the oblique scale), by that scale.
        let mut by_scale = [(0.0, 0usize); 4];
        for (id, errs) in per.iter().filter(|(_, e)| e.len() >= frames as usize / 2) {
            let mean = errs.iter().sum::<Vector2<f64>>() / errs.len() as f64;
            let s = scales[id];
            let bin = &mut by_scale[SCALE_BINS.iter().take_while(|&&b| s >= b).count().min(4) - 1];
            bin.0 += (mean * s).norm_squared();
            bin.1 += 1;
            held += mean.norm_squared();
            white += errs.iter().map(|e| (e - mean).norm_squared()).sum::<f64>();
            n_held += 1;
            n_white += errs.len() - 1;
        }
        // Per axis: two components per landmark.
        let held = (held / (2 * n_held.max(1)) as f64).sqrt();
        let white = (white / (2 * n_white.max(1)) as f64).sqrt();
        let by_scale: Vec<String> = by_scale
            .iter()
            .map(|(sum, n)| format!("{:.3} ({n})", (sum / (2 * (*n).max(1)) as f64).sqrt()))
            .collect();
        println!(
            "| {standoff:.2} | {n_held} | {held:.3} | {white:.3} | {:.2} | {wrong} | {} |",
            held / config.natural.sigma_px,
            by_scale.join(" / ")
        );
    }
}
