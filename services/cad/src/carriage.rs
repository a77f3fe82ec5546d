//! The carriage: the plate an MGN12H rail block and the rail's T8 leadscrew nut carry, a
//! tower that lifts the camera above the rail by as much as keeps the rail out of view at the
//! farthest station (the camera looks along the rail, and its vertical half field of view
//! sees the rail's near end from there), and the Camera Module 3's plate on top, whose front
//! face is the datum for measuring `rail_zero_m` by hand.
//!
//! Part frame (mm): x toward the body (the camera's view), z up, the plate's bottom at z = 0.
//! The optical centre sits at `optical_centre`: centred over the rail block, offset by the
//! believed `mount_offset_m` (rig y is the part's -y: the rig's x points at the camera).

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use testbed_config::Config;

use crate::solid::{circle, rect, Part, Solid};

/// MGN12H block: four M3 holes on a 20 x 20 mm square; its top 5 mm above the rail's.
const BLOCK_HOLES_MM: f64 = 20.0;
const BLOCK_ABOVE_RAIL_MM: f64 = 5.0;
/// T8 flange nut beside the rail: its body through a 10.6 mm hole, four M3 on a 16 mm circle.
const NUT_OFFSET_MM: f64 = 32.0;
const PLATE_MM: [f64; 3] = [60.0, 80.0, 6.0];
/// The tower's cross-section and wall.
const TOWER_MM: [f64; 2] = [30.0, 40.0];
const TOWER_WALL_MM: f64 = 4.0;
/// Camera Module 3: board 25 x 24 mm, M2 holes 21 mm apart across and 12.5 mm apart up, the
/// lens centred across and 9.5 mm below the top holes, the optical centre about 5 mm in front
/// of the board's face (check these against the module's mechanical drawing).
const CAMERA_HOLES_MM: [f64; 2] = [21.0, 12.5];
const LENS_BELOW_TOP_HOLES_MM: f64 = 9.5;
pub const OPTICAL_CENTRE_AHEAD_OF_DATUM_MM: f64 = 5.0;
const CAMERA_PLATE_MM: [f64; 3] = [5.0, 34.0, 40.0];
/// The rail ends this far beyond the nearest station's optical centre (the carriage's reach);
/// the view clears the rail there by this margin.
const RAIL_BEYOND_NEAREST_MM: f64 = 30.0;
const VIEW_MARGIN_MM: f64 = 10.0;

/// How far the optical centre must stand above the rail block's top (mm): the rail's near end
/// seen from the farthest station lies below the image's bottom edge.
pub fn optical_height_mm(config: &Config) -> f64 {
    let c = &config.camera;
    let tan_half = (c.height_px as f64 / 2.0) / c.fy_px;
    let stations = &config.run.stations_m;
    let far = stations.iter().cloned().fold(0.0, f64::max) * 1e3;
    let near = stations.iter().cloned().fold(f64::MAX, f64::min) * 1e3;
    tan_half * (far - (near - RAIL_BEYOND_NEAREST_MM)) + VIEW_MARGIN_MM + BLOCK_ABOVE_RAIL_MM
}

/// Where the optical centre sits in the part's frame (mm).
pub fn optical_centre(config: &Config) -> Vector3<f64> {
    let m = config.stage.geometry.mount_offset_m.map(|x| x * 1e3);
    let front = TOWER_MM[0] / 2.0 + CAMERA_PLATE_MM[0];
    Vector3::new(
        front + OPTICAL_CENTRE_AHEAD_OF_DATUM_MM,
        -m[1],
        PLATE_MM[2] + optical_height_mm(config) + m[2],
    )
}

pub fn carriage(config: &Config) -> Part {
    let (pw, pd, pt) = (PLATE_MM[0], PLATE_MM[1], PLATE_MM[2]);
    let plate_centre = [0.0, NUT_OFFSET_MM / 2.0];
    let b = BLOCK_HOLES_MM / 2.0;
    let mut holes: Vec<Vec<[f64; 2]>> =
        [[-b, -b], [b, -b], [b, b], [-b, b]].iter().map(|c| circle(*c, 1.7, 24)).collect();
    holes.push(circle([0.0, NUT_OFFSET_MM], 5.3, 48));
    holes.extend((0..4).map(|k| {
        let a = std::f64::consts::FRAC_PI_4 + std::f64::consts::FRAC_PI_2 * k as f64;
        circle([8.0 * a.cos(), NUT_OFFSET_MM + 8.0 * a.sin()], 1.7, 24)
    }));
    let plate = Solid::prism(rect(plate_centre, pw, pd), holes, pt, Isometry3::identity());
    let centre = optical_centre(config);
    let lens_z = centre.z;
    let cam = CAMERA_PLATE_MM;
    let cam_bottom = lens_z - cam[2] / 2.0;
    let tower = Solid::prism(
        rect([0.0, 0.0], TOWER_MM[0], TOWER_MM[1]),
        vec![rect(
            [0.0, 0.0],
            TOWER_MM[0] - 2.0 * TOWER_WALL_MM,
            TOWER_MM[1] - 2.0 * TOWER_WALL_MM,
        )],
        cam_bottom + cam[2] - pt,
        Isometry3::translation(0.0, 0.0, pt),
    );
    // The camera plate: its outline in the y-z plane, extruded along x from the tower's front.
    let (hx, hy) = (CAMERA_HOLES_MM[0] / 2.0, CAMERA_HOLES_MM[1]);
    let top_holes = LENS_BELOW_TOP_HOLES_MM;
    let pilots: Vec<Vec<[f64; 2]>> = [
        [centre.y - hx, lens_z + top_holes],
        [centre.y + hx, lens_z + top_holes],
        [centre.y - hx, lens_z + top_holes - hy],
        [centre.y + hx, lens_z + top_holes - hy],
    ]
    .iter()
    .map(|c| circle(*c, 0.9, 16))
    .collect();
    // The prism's x-y plane is the world's y-z: rotate x -> y, y -> z, z -> x.
    let yz = UnitQuaternion::from_basis_unchecked(&[Vector3::y(), Vector3::z(), Vector3::x()]);
    let camera_plate = Solid::prism(
        rect([centre.y, lens_z], cam[1], cam[2]),
        pilots,
        cam[0],
        Isometry3::from_parts(Translation3::new(TOWER_MM[0] / 2.0, 0.0, 0.0), yz),
    );
    Part {
        name: "carriage",
        about: format!(
            "The carriage: MGN12H block and T8 nut plate, a tower lifting the optical centre {:.1} mm above the block's top (the rail out of view from {} m), the Camera Module 3 plate; optical centre at [{:.1}, {:.1}, {:.1}] mm, {OPTICAL_CENTRE_AHEAD_OF_DATUM_MM} mm ahead of the plate's front face (the datum).",
            optical_height_mm(config),
            config.run.stations_m.iter().cloned().fold(0.0, f64::max),
            centre.x,
            centre.y,
            centre.z
        ),
        solids: vec![plate, tower, camera_plate],
    }
}
