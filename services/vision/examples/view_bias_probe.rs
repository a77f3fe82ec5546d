//! Which markers carry the repeated corner error of one view (the turned Monte
//! Carlo's outlying views): render FRAMES at rest at a stand-off and turntable angle with the
//! shipped config (the rig as built, the camera's true pose exact), detect, and per marker
//! print its corners' mean residual against the projection from the true pose: the part its
//! four corners share (a shift: what moves a pose) and the rest, in pixels, beside the held
//! bias the noise model gives a corner there (`estimator.repeat_noise.bias_px_per_m` times its
//! depth). Then the pose PnP finds from the mean corners (the error a filter converges to
//! when the frames' noise averages away), and again without each marker in turn, and how far
//! the rig as believed (the config's `stage.geometry`, which the truth comes from) puts the
//! camera from where it really is.
//!
//! `cargo run --release -p testbed-vision --example view_bias_probe -- STANDOFF_M TURNTABLE_DEG [FRAMES [CONFIG]]`
//! (CONFIG: another config.yaml, such as a calibrated copy; the shipped one by default).

// A probe states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeMap;

use nalgebra::{Vector2, Vector3};
use testbed_config::Config;
use testbed_scene::landmarks::oblique_scale;

fn main() {
    let raw: Vec<String> = std::env::args().skip(1).collect();
    assert!(raw.len() >= 2, "usage: view_bias_probe STANDOFF_M TURNTABLE_DEG [FRAMES [CONFIG]]");
    let number = |s: &String| s.parse::<f64>().expect("a number");
    let (standoff, turntable) = (number(&raw[0]), number(&raw[1]).to_radians());
    let frames = raw.get(2).map_or(12, |f| number(f) as u64);
    let path = raw.get(3).map_or_else(common::shipped, std::path::PathBuf::from);
    let mut probe = common::Probe::new(Config::load(&path).unwrap());
    let repeat = probe.config.estimator.repeat_noise.clone();
    let model = |depth: f64| repeat.bias_px_per_m * depth;
    let rail = probe.rig.rail_for_standoff(standoff);
    let common::AtRest { corners: seen, pose, .. } = probe.at_rest(rail, turntable, frames);
    let (map, camera, rig) = (&probe.map, &probe.camera, &probe.rig);
    println!(
        "{frames} frames at {standoff} m, turntable {:.3} deg; camera at {:?} mm (body frame)",
        turntable.to_degrees(),
        (pose.p * 1e3).map(|x| (x * 10.0).round() / 10.0).as_slice()
    );
    println!("| marker | corners x frames | centre (px) | incidence (deg) | shift (px) | shape RMS (px) | model bias per corner (px) |");
    println!("|---|---|---|---|---|---|---|");
    let mean_of = |v: &[Vector2<f64>]| v.iter().sum::<Vector2<f64>>() / v.len() as f64;
    let mut by_marker: BTreeMap<u32, Vec<u32>> = BTreeMap::new();
    for id in seen.keys() {
        by_marker.entry(id / 4).or_default().push(*id);
    }
    for (marker, ids) in &by_marker {
        let (mut shift, mut centre, mut scale_sum, mut depth_sum) =
            (Vector2::zeros(), Vector2::zeros(), 0.0, 0.0);
        let mut residuals = Vec::new();
        for id in ids {
            let l = map.get(*id).unwrap();
            let o = camera.observe(&pose, &l.position).unwrap();
            let scale = oblique_scale(&l.position, &l.normal, &pose.p);
            let r = mean_of(&seen[id]) - o.pixel;
            residuals.push(r);
            shift += r;
            centre += o.pixel;
            scale_sum += scale;
            depth_sum += o.depth;
        }
        let n = ids.len() as f64;
        shift /= n;
        let shape =
            (residuals.iter().map(|r| (r - shift).norm_squared()).sum::<f64>() / (2.0 * n)).sqrt();
        let incidence = (1.0 / (scale_sum / n)).clamp(-1.0, 1.0).acos().to_degrees();
        println!(
            "| {marker} | {} x {} | ({:.0}, {:.0}) | {incidence:.0} | ({:+.3}, {:+.3}) | {shape:.3} | {:.3} |",
            ids.len(),
            seen[&ids[0]].len(),
            centre.x / n,
            centre.y / n,
            shift.x,
            shift.y,
            model(depth_sum / n)
        );
    }
    // The pose the mean corners give, with every marker and without each in turn.
    let pnp = |keep: &dyn Fn(u32) -> bool| -> Option<(Vector3<f64>, f64)> {
        let points: Vec<_> = seen
            .iter()
            .filter(|(id, _)| keep(*id / 4))
            .map(|(id, v)| (map.get(*id).unwrap().position, mean_of(v)))
            .collect();
        let s = testbed_vision::pnp::solve(camera, &points).ok()?;
        Some(((s.pose.p - pose.p) * 1e6, s.pose.q.angle_to(&pose.q).to_degrees()))
    };
    let show = |r: Option<(Vector3<f64>, f64)>| match r {
        Some((d, a)) => format!("({:+.1}, {:+.1}, {:+.1}) um, {a:.4} deg", d.x, d.y, d.z),
        None => "no PnP".into(),
    };
    let believed = rig.camera_pose(rail, turntable);
    let off = (believed.p - pose.p) * 1e6;
    println!(
        "the rig as believed puts the camera ({:+.1}, {:+.1}, {:+.1}) um, {:.4} deg from its true pose",
        off.x,
        off.y,
        off.z,
        believed.q.angle_to(&pose.q).to_degrees()
    );
    println!("PnP on the mean corners, error (body frame): {}", show(pnp(&|_| true)));
    for marker in by_marker.keys() {
        println!("  without marker {marker}: {}", show(pnp(&|m| m != *marker)));
    }
}
