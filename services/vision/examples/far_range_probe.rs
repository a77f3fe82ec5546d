//! Where the far-range bias of a misaligned camera lives (BENCHMARKS.md, "Detection"): render
//! the shipped body at 0.6 m with the camera's mount rotation set (and believed exactly: no
//! truth error), detect, and report OpenCV's PnP error per seed with and without
//! some markers, and each marker's mean corner residual against the projection from the true
//! pose.
//!
//! `cargo run --release -p testbed-vision --example far_range_probe -- RX RY RZ [MARKER...]`
//! (mount rotation vector in degrees, camera frame; markers to leave out of the second PnP).

// A probe states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use nalgebra::Vector2;
use testbed_config::AsBuilt;
use testbed_config::Config;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::landmarks::LandmarkMap;
use testbed_scene::rig::Rig;
use testbed_sim::scene;
use testbed_vision::aruco::ArucoDetector;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::markers::marker_bitmaps;

const STANDOFF_M: f64 = 0.6;

fn main() {
    let args: Vec<f64> = std::env::args().skip(1).map(|a| a.parse().expect("numbers")).collect();
    assert!(args.len() >= 3, "usage: far_range_probe RX RY RZ [MARKER...]");
    let rotation = [args[0], args[1], args[2]];
    let left_out: Vec<u32> = args[3..].iter().map(|m| *m as u32).collect();

    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml");
    let mut config = Config::load(&path).unwrap();
    let g = &mut config.stage.geometry;
    g.mount_rotation_deg = rotation;
    config.simulator.as_built = Some(AsBuilt {
        rail_axis: g.rail_axis,
        rail_zero_m: g.rail_zero_m,
        mount_offset_m: g.mount_offset_m,
        mount_rotation_deg: rotation,
        turntable_axis: g.turntable_axis,
        turntable_pivot_m: g.turntable_pivot_m,
        turntable_error_deg: g.turntable_error_deg,
        drive: Default::default(),
    });
    let body = Body::from_config(&config.body).unwrap();
    let markers = marker_bitmaps(config.body.marker_dictionary, body.pads.len()).unwrap();
    let mut renderer = scene::renderer(&config, &body, markers).unwrap();
    let mut detector = ArucoDetector::new(config.body.marker_dictionary, &config.detector).unwrap();
    let map = LandmarkMap::from_body(&body);
    let camera = Camera::from_config(&config.camera);
    let rail = Rig::from_config(&config.stage.geometry).rail_for_standoff(STANDOFF_M);

    // Per marker: sum of its corners' residuals, count, and where it is in the image.
    let mut per_marker: std::collections::BTreeMap<u32, (Vector2<f64>, u32, Vector2<f64>)> =
        Default::default();
    let (mut kept_sq, mut kept_n) = (0.0, 0);
    for seed in 1..=3 {
        let sc = scene::scene(&config, rail, 0.0, &config.run.first_light(), seed, 0);
        let mut px = vec![0u8; renderer.width() * renderer.height()];
        renderer.render(&sc, &mut px).unwrap();
        let mut found = Vec::new();
        detector
            .detect(&borrow_mono8(&px, renderer.width(), renderer.height()).unwrap(), &mut found)
            .unwrap();
        println!(
            "seed {seed}: {} markers, {} left out unrefined",
            found.len(),
            detector.unrefined()
        );
        let corners: Vec<_> = found
            .iter()
            .flat_map(|d| (0..4).map(move |k| (d.id, map_id(d.id, k), d.corners[k])))
            .collect();
        for (marker, id, seen) in &corners {
            let projected = camera.observe(&sc.pose, &map.get(*id).unwrap().position).unwrap();
            if !left_out.contains(marker) {
                kept_sq += (seen - projected.pixel).norm_squared();
                kept_n += 1;
            }
            let e = per_marker.entry(*marker).or_insert((Vector2::zeros(), 0, projected.pixel));
            e.0 += seen - projected.pixel;
            e.1 += 1;
        }
        let pnp = |keep: &dyn Fn(u32) -> bool| {
            let points: Vec<_> = corners
                .iter()
                .filter(|(m, _, _)| keep(*m))
                .map(|(_, id, seen)| (map.get(*id).unwrap().position, *seen))
                .collect();
            let s = testbed_vision::pnp::solve(&camera, &points).unwrap();
            let d = (s.pose.p - sc.pose.p) * 1e3;
            format!(
                "{} corners: ({:+.2}, {:+.2}, {:+.2}) mm, {:.3} deg",
                points.len(),
                d.x,
                d.y,
                d.z,
                s.pose.q.angle_to(&sc.pose.q).to_degrees()
            )
        };
        println!("seed {seed}: PnP error, body frame: all {}", pnp(&|_| true));
        if !left_out.is_empty() {
            println!("        without {left_out:?}: {}", pnp(&|m| !left_out.contains(&m)));
        }
    }
    println!(
        "RMS corner residual without {left_out:?}: {:.3} px over {kept_n} corners",
        (kept_sq / kept_n as f64).sqrt()
    );
    println!("mean corner residual per marker (detected - projected from the true pose):");
    for (marker, (sum, n, at)) in per_marker {
        let m = sum / n as f64;
        println!(
            "  marker {marker:2} at ({:6.1}, {:6.1}) px: ({:+.3}, {:+.3}) px",
            at.x, at.y, m.x, m.y
        );
    }
}

/// A fiducial corner's landmark id: marker id times four plus the corner.
fn map_id(marker: u32, corner: usize) -> u32 {
    marker * 4 + corner as u32
}
