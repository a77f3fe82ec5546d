//! Every printed part, generated from the shipped config: each solid one closed, outward
//! shell; the light arm out of the camera's view at every station under every light setting
//! of the shipped sweep and of the characterization's.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use testbed_cad::{carriage, light_arm, turntable};
use testbed_config::Config;

fn config() -> Config {
    Config::load(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../config.yaml")))
        .unwrap()
}

#[test]
fn every_part_is_closed_shells_from_the_shipped_config() {
    let c = config();
    let mut parts = vec![carriage::carriage(&c)];
    parts.extend(turntable::parts(&c));
    parts.extend(light_arm::parts(&c));
    for part in &parts {
        for (k, m) in part.meshes().iter().enumerate() {
            assert!(m.closed(), "{} solid {k} is not closed", part.name);
            assert!(m.volume() > 0.0, "{} solid {k} is inside out", part.name);
        }
        let scad = part.scad();
        assert!(scad.contains("union()") && scad.contains(&part.about), "{}", part.name);
    }
    assert_eq!(turntable::teeth(&c), 60, "stage.turntable.unit_per_rev is 2 pi / 60");
}

#[test]
fn the_carriage_puts_the_optical_centre_at_the_mount_offset_above_the_rail_s_view() {
    let mut c = config();
    let centre = carriage::optical_centre(&c);
    c.stage.geometry.mount_offset_m = [0.0, 0.002, -0.001];
    let moved = carriage::optical_centre(&c);
    // Rig y is the carriage's -y (the rig's x points at the camera, the carriage's at the body).
    assert!((moved.y - (centre.y - 2.0)).abs() < 1e-9 && (moved.z - (centre.z - 1.0)).abs() < 1e-9);
    // From the farthest station the image's bottom edge passes above the rail's near end.
    let tan_half = (c.camera.height_px as f64 / 2.0) / c.camera.fy_px;
    assert!(carriage::optical_height_mm(&c) > tan_half * (600.0 - 170.0));
}

#[test]
fn the_light_arm_stays_out_of_view_on_the_shipped_and_the_characterization_sweeps() {
    let mut c = config();
    let hub = light_arm::hub_height(&c).expect("a hub height that clears the shipped sweep");
    assert!(light_arm::sightings(&c, hub).is_empty());
    // `make characterize`'s light settings, with the same arm.
    c.run.light_arm_deg = vec![20.0, 50.0, 80.0];
    c.run.light_elevation_deg = vec![12.0, 30.0];
    let seen = light_arm::sightings(&c, hub);
    assert!(seen.is_empty(), "{seen:?}");
}
