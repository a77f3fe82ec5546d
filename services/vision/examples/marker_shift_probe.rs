//! What each marker's four corners hold in common at rest, per view: the part
//! of the repeated corner error that moves a pose. Per marker seen whole in every frame: the
//! mean over its corners of each corner's held error (|mean over the frames| against the map
//! projected from the true pose), the marker's shift (the four corners' mean error, and its
//! components), its incidence to the camera and to the light, and the least and mean lit
//! fraction over its pad (the relief's shadow map). Then the shift common to all markers.
//! This is how the renderer's regular supersampling grid was found to move a face-on marker
//! by a tenth of a pixel (BENCHMARKS.md, "Consistency").
//!
//! `cargo run --release -p testbed-vision --example marker_shift_probe -- [--config FILE] STANDOFF_M TURNTABLE_DEG...`

// A probe states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use nalgebra::Vector2;
use testbed_scene::relief::Relief;
use testbed_sim::scene;

const FRAMES: u64 = 4;

fn main() {
    let (config, args) = common::config_and_numbers();
    let standoff = *args.first().expect("STANDOFF_M TURNTABLE_DEG...");
    let mut probe = common::Probe::new(config.clone());
    let render = &config.simulator.render;
    let relief = Relief::from_config(&config.body, render, &probe.body.pads);
    let rail = probe.rig.rail_for_standoff(standoff);
    let light = config.run.first_light();
    println!("{standoff} m, {FRAMES} frames at rest per view, light {light:?}");
    println!("| turntable (deg) | marker | held error per corner (px) | shift (px): norm (u, v) | incidence to camera / light (deg) | lit over the pad: least / mean |");
    println!("|---|---|---|---|---|---|");
    for &tt in &args[1..] {
        let at = probe.at_rest(rail, tt.to_radians(), FRAMES);
        let light_at = scene::scene(&config, rail, tt.to_radians(), &light, 1, 0).light_body;
        let shadow = relief.as_ref().map(|r| r.shadow_map(&light_at, render.relief.light_radius_m));
        let (mut common, mut markers) = (Vector2::zeros(), 0);
        for (m, pad) in probe.body.pads.iter().enumerate() {
            let ids: Vec<u32> = (0..4).map(|k| m as u32 * 4 + k).collect();
            if !ids.iter().all(|id| at.corners.get(id).is_some_and(|v| v.len() == FRAMES as usize))
            {
                continue;
            }
            let held: Vec<Vector2<f64>> = ids
                .iter()
                .map(|id| {
                    let seen = &at.corners[id];
                    let l = probe.map.get(*id).unwrap();
                    let projected = probe.camera.observe(&at.pose, &l.position).unwrap().pixel;
                    seen.iter().sum::<Vector2<f64>>() / seen.len() as f64 - projected
                })
                .collect();
            let shift = held.iter().sum::<Vector2<f64>>() / 4.0;
            let per_corner = held.iter().map(|e| e.norm()).sum::<f64>() / 4.0;
            // The lit fraction on an 11 x 11 grid over the pad.
            let (mut least, mut sum, mut n) = (1.0f32, 0.0f32, 0);
            if let (Some(r), Some(s)) = (&relief, &shadow) {
                let h = pad.pad_side / 2.0;
                for a in 0..=10 {
                    for b in 0..=10 {
                        let (fa, fb) = (a as f64 / 5.0 - 1.0, b as f64 / 5.0 - 1.0);
                        let x = pad.center + fa * h * pad.u + fb * h * pad.v;
                        let f = s.at(&r.locate(&x));
                        (least, sum, n) = (least.min(f), sum + f, n + 1);
                    }
                }
            }
            let angle = |to: nalgebra::Vector3<f64>| {
                pad.normal.dot(&(to - pad.center).normalize()).acos().to_degrees()
            };
            println!(
                "| {tt} | {m} | {per_corner:.3} | {:.3} ({:+.3}, {:+.3}) | {:.1} / {:.1} | {least:.2} / {:.2} |",
                shift.norm(),
                shift.x,
                shift.y,
                angle(at.pose.p),
                angle(light_at),
                sum / n.max(1) as f32
            );
            common += shift;
            markers += 1;
        }
        let c = common / markers.max(1) as f64;
        println!(
            "| {tt} | all {markers}: common shift | | {:.3} ({:+.3}, {:+.3}) | | |",
            c.norm(),
            c.x,
            c.y
        );
    }
}
