//! How a fiducial corner's error splits into what repeats at rest and what does not, per
//! stand-off (the repeated-error noise model; BENCHMARKS.md prints its output): the shipped config,
//! the rig as built (its truth exact), frames at rest, detected corners against the map
//! projected from the camera's true pose. Per landmark, its mean over the frames is the part
//! that repeats (`bias`), its scatter about that mean the part that does not (`white`); both
//! are given per axis as RMS, in pixels and in units of the oblique scale (1 / cos(incidence),
//! face-on). Per stand-off and incidence, the held bias and the part a marker's corners share:
//! whether the bias grows with obliquity (it does not: `estimator.repeat_noise` takes it in
//! pixels).
//!
//! `cargo run --release -p testbed-vision --example corner_repeat_probe -- [FRAMES [TURNTABLE_DEG...]]`

// A probe states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeMap;

use nalgebra::Vector2;
use testbed_config::Config;
use testbed_scene::landmarks::oblique_scale;

/// One landmark in one view: its residuals over the frames, oblique scale, marker cell (px).
type Seen = (Vec<Vector2<f64>>, f64, f64);

fn main() {
    let args: Vec<f64> = std::env::args().skip(1).map(|a| a.parse().expect("numbers")).collect();
    let frames = args.first().map_or(12, |f| *f as u64);
    let turntable: Vec<f64> = if args.len() > 1 { args[1..].to_vec() } else { vec![0.0] };

    let mut probe = common::Probe::new(Config::load(&common::shipped()).unwrap());
    let config = probe.config.clone();
    let cells = config.body.marker_dictionary.bits() as f64 + 2.0;

    println!(
        "{frames} frames at rest per view, turntable {turntable:?} deg; per axis RMS (px, and x cos(incidence))"
    );
    println!("| stand-off (m) | corners | cell (px) | bias (px) | white (px) | bias face-on | white face-on | bias face-on, shared by a marker's corners | unrefined markers x frames |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for &standoff in &config.run.stations_m {
        let rail = probe.rig.rail_for_standoff(standoff);
        let mut per: BTreeMap<(usize, u32), Seen> = BTreeMap::new();
        let mut unrefined = 0;
        for (view, tt) in turntable.iter().enumerate() {
            let at = probe.at_rest(rail, tt.to_radians(), frames);
            unrefined += at.unrefined;
            for (id, seen) in &at.corners {
                // The marker's cell from its first frame's shortest side.
                let first = |k: u32| at.corners.get(&(id / 4 * 4 + k)).map(|v| v[0]);
                let side = (0..4)
                    .filter_map(|k| Some((first(k)? - first((k + 1) % 4)?).norm()))
                    .fold(f64::INFINITY, f64::min);
                let l = probe.map.get(*id).unwrap();
                let projected = probe.camera.observe(&at.pose, &l.position).unwrap().pixel;
                let scale = oblique_scale(&l.position, &l.normal, &at.pose.p);
                let errs = seen.iter().map(|c| c - projected).collect();
                per.insert((view, *id), (errs, scale, side / cells));
            }
        }
        // The part of the repeated error a marker's four corners share (the marker shifted),
        // face-on: what moves a pose; the rest (a marker shrunk, grown or sheared) mostly
        // does not.
        let mut shared: BTreeMap<(usize, u32), (Vector2<f64>, u32)> = BTreeMap::new();
        for ((view, id), (errs, scale, _)) in per.iter().filter(|(_, (e, _, _))| e.len() >= 2) {
            let mean = errs.iter().sum::<Vector2<f64>>() / errs.len() as f64;
            let m = shared.entry((*view, id / 4)).or_insert((Vector2::zeros(), 0));
            m.0 += mean / *scale;
            m.1 += 1;
        }
        let full: Vec<_> = shared.values().filter(|(_, n)| *n == 4).collect();
        let shared_rms = (full.iter().map(|(s, n)| (s / *n as f64).norm_squared()).sum::<f64>()
            / (2 * full.len().max(1)) as f64)
            .sqrt();
        let (mut bias, mut white, mut bias_n, mut white_n) = (0.0, 0.0, 0.0, 0.0);
        let (mut n_bias, mut n_white, mut cell) = (0usize, 0usize, 0.0);
        for (errs, scale, cell_px) in per.values().filter(|(e, _, _)| e.len() >= 2) {
            let mean = errs.iter().sum::<Vector2<f64>>() / errs.len() as f64;
            let spread: f64 = errs.iter().map(|e| (e - mean).norm_squared()).sum();
            bias += mean.norm_squared();
            bias_n += (mean / *scale).norm_squared();
            white += spread;
            white_n += spread / (scale * scale);
            n_bias += 1;
            n_white += errs.len() - 1;
            cell += cell_px;
        }
        // By incidence: whether the held bias grows as the model's 1 / cos(incidence), and how
        // much of it a marker's corners share. Per bin: corners, the held bias per axis (px and
        // face-on), and the markers' shift (their four corners' mean bias) per axis (px).
        let bins = [0.0, 30.0, 45.0, 60.0, 70.0, 90.0];
        let mut by_bin = vec![(0usize, 0.0, 0.0, 0usize, 0.0); bins.len() - 1];
        let bin_of = |scale: f64| {
            let inc = (1.0 / scale).clamp(-1.0, 1.0).acos().to_degrees();
            bins.windows(2).position(|w| inc >= w[0] && inc < w[1])
        };
        for (errs, scale, _) in per.values().filter(|(e, _, _)| e.len() >= 2) {
            let mean = errs.iter().sum::<Vector2<f64>>() / errs.len() as f64;
            if let Some(b) = bin_of(*scale) {
                by_bin[b].0 += 1;
                by_bin[b].1 += mean.norm_squared();
                by_bin[b].2 += (mean / *scale).norm_squared();
            }
        }
        let mut marker_shift: BTreeMap<(usize, u32), (Vector2<f64>, f64, u32)> = BTreeMap::new();
        for ((view, id), (errs, scale, _)) in per.iter().filter(|(_, (e, _, _))| e.len() >= 2) {
            let mean = errs.iter().sum::<Vector2<f64>>() / errs.len() as f64;
            let m = marker_shift.entry((*view, id / 4)).or_insert((Vector2::zeros(), 0.0, 0));
            m.0 += mean;
            m.1 += scale;
            m.2 += 1;
        }
        for (sum, scales, n) in marker_shift.values().filter(|(_, _, n)| *n == 4) {
            if let Some(b) = bin_of(scales / *n as f64) {
                by_bin[b].3 += 1;
                by_bin[b].4 += (sum / *n as f64).norm_squared();
            }
        }
        let total = by_bin
            .iter()
            .fold((0, 0.0, 0, 0.0), |t, b| (t.0 + b.0, t.1 + b.1, t.2 + b.3, t.3 + b.4));
        println!(
            "  {standoff:.2} m, every incidence: bias {:.3} px, markers' shift {:.3} px: shared {:.2} (in px)",
            (total.1 / (2 * total.0.max(1)) as f64).sqrt(),
            (total.3 / (2 * total.2.max(1)) as f64).sqrt(),
            (total.3 / (2 * total.2.max(1)) as f64).sqrt() / (total.1 / (2 * total.0.max(1)) as f64).sqrt()
        );
        for (k, (n, bias, face_on, markers, shift)) in by_bin.iter().enumerate() {
            let per_axis = |s: f64, n: usize| (s / (2 * n.max(1)) as f64).sqrt();
            println!(
                "  {standoff:.2} m, incidence {:.0}..{:.0} deg: {n} corners, bias {:.3} px ({:.3} face-on); {markers} markers, shift {:.3} px",
                bins[k],
                bins[k + 1],
                per_axis(*bias, *n),
                per_axis(*face_on, *n),
                per_axis(*shift, *markers)
            );
        }
        // Per axis: two components per corner.
        let rms = |s: f64, n: usize| (s / (2 * n.max(1)) as f64).sqrt();
        println!(
            "| {standoff:.2} | {n_bias} | {:.1} | {:.3} | {:.3} | {:.3} | {:.3} | {shared_rms:.3} | {unrefined} |",
            cell / n_bias.max(1) as f64,
            rms(bias, n_bias),
            rms(white, n_white),
            rms(bias_n, n_bias),
            rms(white_n, n_white),
        );
    }
}
