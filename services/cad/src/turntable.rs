//! The turntable: a printed worm drive (a single-start worm on the NEMA 17's shaft, a helical
//! wheel of `60` teeth: `stage.turntable.unit_per_rev` decides the count), the table with its
//! homing flag, the base (two 608 bearings for the 8 mm shaft, the motor's plate, the switch's
//! post) and the saddle the body sits on, which keeps the table and the base below the view.
//!
//! Why a worm: a microstep of the motor turns the table by 1/60 of what it would directly, so
//! the motor's microstep errors (a few hundredths of a full step, repeating every full step)
//! shrink by as much, and a worm does not back-drive: the table holds its angle unpowered. Its
//! backlash is taken up by approaching every angle from one side, as the rail's is. What the
//! worm does not reduce, its wheel turning off its bearing's centre, is a once-per-turn error
//! that `calibrate rig` fits (`stage.geometry.turntable_error_deg`). Zero comes from the
//! switch and the driver's phase (stepper-phase homing), which a worm keeps exact: a
//! microstep is 0.0019 deg at the table.
//!
//! Each part in its own print frame (mm, z up, flat on the bed).

use std::f64::consts::TAU;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use testbed_config::Config;

use crate::gear::{lead_angle, wheel_outline, worm_pitch, worm_section};
use crate::solid::{circle, rect, Mesh, Part, Solid};

pub const MODULE_MM: f64 = 1.0;
pub const WORM_PITCH_DIAMETER_MM: f64 = 12.0;
const WORM_LENGTH_MM: f64 = 30.0;
const WHEEL_FACE_MM: f64 = 8.0;
const SHAFT_MM: f64 = 8.0;
const TABLE_RADIUS_MM: f64 = 45.0;
const TABLE_MM: f64 = 5.0;
const HUB_SCREW_RADIUS_MM: f64 = 12.0;
/// The base: plate, the bearing housing (two 608: 22 x 7 mm), the motor plate.
const BASE_MM: [f64; 3] = [150.0, 120.0, 6.0];
const HOUSING_MM: [f64; 2] = [32.0, 18.0];
const BEARING_MM: f64 = 22.0;
const NEMA17_HOLES_MM: f64 = 31.0;
/// The saddle: a blind bore for the shaft's top, under the body's south pole.
const SADDLE_RADIUS_MM: f64 = 16.0;
const SADDLE_BORE_DEPTH_MM: f64 = 20.0;
const SADDLE_SOLID_MM: f64 = 10.0;

/// The wheel's teeth for the configured reduction (one start: one tooth per motor turn).
pub fn teeth(config: &Config) -> usize {
    (TAU / config.stage.turntable.unit_per_rev).round() as usize
}

/// Distance between the table's axis and the worm's (mm).
pub fn centre_distance(config: &Config) -> f64 {
    (WORM_PITCH_DIAMETER_MM + MODULE_MM * teeth(config) as f64) / 2.0
}

fn hub_holes() -> Vec<Vec<[f64; 2]>> {
    let mut holes = vec![circle([0.0, 0.0], SHAFT_MM / 2.0 + 0.1, 48)];
    holes.extend((0..3).map(|k| {
        let a = TAU * k as f64 / 3.0;
        circle([HUB_SCREW_RADIUS_MM * a.cos(), HUB_SCREW_RADIUS_MM * a.sin()], 1.7, 24)
    }));
    holes
}

pub fn wheel(config: &Config) -> Part {
    let z = teeth(config);
    let r_pitch = MODULE_MM * z as f64 / 2.0;
    // A helix at the worm's lead angle, over the face width.
    let lead = lead_angle(MODULE_MM, WORM_PITCH_DIAMETER_MM);
    let twist_deg = (WHEEL_FACE_MM * lead.tan() / r_pitch).to_degrees();
    Part {
        name: "wheel",
        about: format!("The worm wheel: {z} teeth of module {MODULE_MM}, helix {:.2} deg (the worm's lead angle), {WHEEL_FACE_MM} mm face, 8 mm bore and three M3 to the table.", lead.to_degrees()),
        solids: vec![Solid::Prism {
            outline: wheel_outline(z, MODULE_MM),
            holes: hub_holes(),
            height: WHEEL_FACE_MM,
            twist_deg,
            place: Isometry3::identity(),
        }],
    }
}

pub fn worm_part(_config: &Config) -> Part {
    let pitch = worm_pitch(MODULE_MM);
    Part {
        name: "worm",
        about: format!("The worm: one start, module {MODULE_MM}, {WORM_PITCH_DIAMETER_MM} mm pitch diameter, {WORM_LENGTH_MM} mm long, a 4.9 mm bore pressed 15 mm onto the NEMA 17's shaft (retaining compound, or an M3 set screw drilled onto the flat); print standing."),
        solids: vec![Solid::Prism {
            outline: worm_section(MODULE_MM, WORM_PITCH_DIAMETER_MM),
            holes: vec![circle([0.0, 0.0], 2.45, 48)],
            height: WORM_LENGTH_MM,
            // One start: the section turns once per pitch (counter-clockwise: right-handed).
            twist_deg: -360.0 * WORM_LENGTH_MM / pitch,
            place: Isometry3::identity(),
        }],
    }
}

pub fn table(config: &Config) -> Part {
    let disc = Solid::prism(
        circle([0.0, 0.0], TABLE_RADIUS_MM, 180),
        hub_holes(),
        TABLE_MM,
        Isometry3::identity(),
    );
    // The homing flag: a tab at the table's zero that the switch on the base trips.
    let flag = Solid::cuboid(Vector3::new(TABLE_RADIUS_MM + 3.0, 0.0, 0.0), 10.0, 4.0, TABLE_MM);
    Part {
        name: "table",
        about: format!("The table: {TABLE_RADIUS_MM} mm radius, the homing flag at its zero, three M3 to the wheel; homing.backoff is {:.2} deg.", config.stage.turntable.homing.backoff.to_degrees()),
        solids: vec![disc, flag],
    }
}

pub fn base(config: &Config) -> Part {
    let a = centre_distance(config);
    let [bw, bd, bt] = BASE_MM;
    let plate = Solid::prism(
        rect([a / 2.0, 0.0], bw, bd),
        vec![circle([0.0, 0.0], SHAFT_MM / 2.0 + 1.0, 48)],
        bt,
        Isometry3::identity(),
    );
    let housing = Solid::prism(
        circle([0.0, 0.0], HOUSING_MM[0] / 2.0, 96),
        vec![circle([0.0, 0.0], BEARING_MM / 2.0, 96)],
        HOUSING_MM[1],
        Isometry3::translation(0.0, 0.0, bt),
    );
    // The worm's axis along y at the wheel's mid-plane: the wheel sits on a 3 mm spacer above
    // the housing.
    let axis_z = bt + HOUSING_MM[1] + 3.0 + WHEEL_FACE_MM / 2.0;
    let motor_face_y = teeth(config) as f64 * MODULE_MM / 2.0 + 3.0;
    let h = NEMA17_HOLES_MM / 2.0;
    let mut holes = vec![circle([a, axis_z], 11.5, 64)];
    holes.extend(
        [[-h, -h], [h, -h], [h, h], [-h, h]]
            .iter()
            .map(|d| circle([a + d[0], axis_z + d[1]], 1.7, 24)),
    );
    // Outline in the x-z plane, extruded along +y from the motor's face.
    let xz = UnitQuaternion::from_basis_unchecked(&[Vector3::x(), Vector3::z(), -Vector3::y()]);
    let motor_plate = Solid::prism(
        rect([a, (axis_z + 22.5 + bt) / 2.0], 45.0, axis_z + 22.5 - bt),
        holes,
        5.0,
        Isometry3::from_parts(Translation3::new(0.0, motor_face_y + 5.0, 0.0), xz),
    );
    // The switch's post at the table's rim, opposite the motor.
    let post =
        Solid::cuboid(Vector3::new(TABLE_RADIUS_MM - 2.0, -14.0, bt), 8.0, 8.0, axis_z + 10.0 - bt);
    Part {
        name: "base",
        about: format!("The base: two 608 bearings for the 8 mm shaft, the NEMA 17 plate with the worm's axis {a:.1} mm from the table's and {axis_z:.1} mm up, the switch's post."),
        solids: vec![plate, housing, motor_plate, post],
    }
}

/// The saddle: its top follows the body's south cap (the bare ellipsoid's), its bottom takes
/// the shaft in a blind bore.
pub fn saddle(config: &Config) -> Part {
    let [a, b, c] = config.body.semi_axes_m.map(|x| x * 1e3);
    let height = SADDLE_BORE_DEPTH_MM + SADDLE_SOLID_MM;
    let cap =
        |x: f64, y: f64| height + c - c * (1.0 - (x / a).powi(2) - (y / b).powi(2)).max(0.0).sqrt();
    const AROUND: usize = 72;
    const RINGS: usize = 12;
    let bore = SHAFT_MM / 2.0;
    let dir = |j: usize| {
        let p = TAU * j as f64 / AROUND as f64;
        (p.cos(), p.sin())
    };
    let mut m = Mesh::default();
    let top_centre = m.vertex(Point3::new(0.0, 0.0, cap(0.0, 0.0)));
    // Top rings 1..=RINGS, then the outer bottom ring, the bore's bottom ring and its ceiling.
    for i in 1..=RINGS {
        let r = SADDLE_RADIUS_MM * i as f64 / RINGS as f64;
        for j in 0..AROUND {
            let (x, y) = (r * dir(j).0, r * dir(j).1);
            m.vertex(Point3::new(x, y, cap(x, y)));
        }
    }
    let ring = |i: usize, j: usize| (1 + (i - 1) * AROUND + j % AROUND) as u32;
    let start = m.vertices.len() as u32;
    for (r, z) in [(SADDLE_RADIUS_MM, 0.0), (bore, 0.0), (bore, SADDLE_BORE_DEPTH_MM)] {
        for j in 0..AROUND {
            m.vertex(Point3::new(r * dir(j).0, r * dir(j).1, z));
        }
    }
    let low = |k: u32, j: usize| start + k * AROUND as u32 + (j % AROUND) as u32;
    let ceiling = m.vertex(Point3::new(0.0, 0.0, SADDLE_BORE_DEPTH_MM));
    for j in 0..AROUND {
        m.triangles.push([top_centre, ring(1, j), ring(1, j + 1)]);
        for i in 1..RINGS {
            let (p, q, r, s) = (ring(i, j), ring(i + 1, j), ring(i + 1, j + 1), ring(i, j + 1));
            m.triangles.push([p, q, r]);
            m.triangles.push([p, r, s]);
        }
        // The side, outward; the bottom annulus, down; the bore's wall, inward; its ceiling.
        let (t0, t1, b0, b1) = (ring(RINGS, j), ring(RINGS, j + 1), low(0, j), low(0, j + 1));
        m.triangles.push([b0, b1, t1]);
        m.triangles.push([b0, t1, t0]);
        let (i0, i1) = (low(1, j), low(1, j + 1));
        m.triangles.push([b0, i0, b1]);
        m.triangles.push([i0, i1, b1]);
        let (c0, c1) = (low(2, j), low(2, j + 1));
        m.triangles.push([i0, c0, c1]);
        m.triangles.push([i0, c1, i1]);
        m.triangles.push([ceiling, c1, c0]);
    }
    Part {
        name: "saddle",
        about: format!("The saddle: glued under the body's south pole (its top is the ellipsoid {a} x {b} x {c} mm there), on the shaft's top in a {SADDLE_BORE_DEPTH_MM} mm bore; print it matte black."),
        solids: vec![Solid::Shell(m)],
    }
}

/// Every part of the turntable.
pub fn parts(config: &Config) -> Vec<Part> {
    vec![wheel(config), worm_part(config), table(config), base(config), saddle(config)]
}
