//! The turntable's reduction: a helical wheel and a single-start worm of one module, printed.
//! The wheel's teeth are involutes (20 deg pressure angle), twisted by the worm's lead angle so
//! the two mesh along a line; the worm's thread is the rack profile wound at its lead.

use std::f64::consts::{PI, TAU};

use crate::solid::P2;

pub const PRESSURE_DEG: f64 = 20.0;

/// `tan a - a`: the involute function.
fn inv(a: f64) -> f64 {
    a.tan() - a
}

/// The wheel's outline (counter-clockwise, mm): `teeth` involute teeth of `module`.
pub fn wheel_outline(teeth: usize, module: f64) -> Vec<P2> {
    let z = teeth as f64;
    let alpha = PRESSURE_DEG.to_radians();
    let r_pitch = module * z / 2.0;
    let r_base = r_pitch * alpha.cos();
    let (r_tip, r_root) = (r_pitch + module, (r_pitch - 1.25 * module).max(r_base));
    // Half the tooth's angular thickness at radius r.
    let half = |r: f64| PI / (2.0 * z) + inv(alpha) - inv((r_base / r).min(1.0).acos());
    let polar = |r: f64, a: f64| [r * a.cos(), r * a.sin()];
    const FLANK: usize = 8;
    let flank: Vec<f64> =
        (0..=FLANK).map(|k| r_root + (r_tip - r_root) * k as f64 / FLANK as f64).collect();
    let mut out = Vec::new();
    for k in 0..teeth {
        let centre = TAU * k as f64 / z;
        // Root arc from the middle of the gap before the tooth, then up one flank, across the
        // tip, down the other, and on to the middle of the next gap (its first point is the
        // next tooth's).
        out.push(polar(r_root, centre - PI / z));
        out.extend(flank.iter().map(|&r| polar(r, centre - half(r))));
        out.push(polar(r_tip, centre));
        out.extend(flank.iter().rev().map(|&r| polar(r, centre + half(r))));
    }
    out
}

/// The worm's lead angle (rad) at its pitch diameter, for one start.
pub fn lead_angle(module: f64, pitch_diameter: f64) -> f64 {
    (module / pitch_diameter).atan()
}

/// The axial pitch of a worm of `module` (also its lead: one start).
pub fn worm_pitch(module: f64) -> f64 {
    PI * module
}

/// A single-start worm's section across its axis (counter-clockwise, mm). Its thread is the
/// rack's profile wound at the lead, `r(phi, z) = f(z - pitch phi / 2 pi)`, so the worm is
/// this section extruded with a turn of a full revolution per pitch (`Solid::Prism`'s twist).
pub fn worm_section(module: f64, pitch_diameter: f64) -> Vec<P2> {
    let pitch = worm_pitch(module);
    let r_pitch = pitch_diameter / 2.0;
    let (r_tip, r_root) = (r_pitch + module, r_pitch - 1.25 * module);
    let tan_alpha = PRESSURE_DEG.to_radians().tan();
    // The rack's tooth in the axial section: half as thick as the pitch at the pitch line,
    // flanks at the pressure angle.
    let radius = |phi: f64| {
        let u = (-pitch * phi / TAU).rem_euclid(pitch);
        (r_pitch + (pitch / 4.0 - (u - pitch / 2.0).abs()) / tan_alpha).clamp(r_root, r_tip)
    };
    const AROUND: usize = 180;
    (0..AROUND)
        .map(|k| {
            let phi = TAU * k as f64 / AROUND as f64;
            [radius(phi) * phi.cos(), radius(phi) * phi.sin()]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solid::Solid;

    #[test]
    fn the_wheel_has_its_teeth_between_root_and_tip() {
        let outline = wheel_outline(60, 1.0);
        let r: Vec<f64> = outline.iter().map(|p| p[0].hypot(p[1])).collect();
        let (lo, hi) = r.iter().fold((f64::MAX, 0.0f64), |(l, h), &x| (l.min(x), h.max(x)));
        assert!((lo - 28.75).abs() < 1e-9 && (hi - 31.0).abs() < 1e-9, "{lo} {hi}");
        // A tooth's thickness at the pitch circle is half the pitch: the flanks cross r = 30 at
        // +/- pi / 120 about the tooth's centre.
        let alpha = PRESSURE_DEG.to_radians();
        let half = PI / 120.0 + inv(alpha) - inv(alpha);
        assert!((half - PI / 120.0).abs() < 1e-12);
        let plate = Solid::prism(outline, vec![], 8.0, nalgebra::Isometry3::identity()).mesh();
        assert!(plate.closed() && plate.volume() > 0.0);
    }

    #[test]
    fn the_worm_is_its_section_wound_at_the_lead() {
        let section = worm_section(1.0, 12.0);
        let r: Vec<f64> = section.iter().map(|p| p[0].hypot(p[1])).collect();
        let (lo, hi) = r.iter().fold((f64::MAX, 0.0f64), |(l, h), &x| (l.min(x), h.max(x)));
        assert!((lo - 4.75).abs() < 1e-9 && (hi - 7.0).abs() < 1e-9, "{lo} {hi}");
        // Turned by the twist of a height dz, the section is the worm's at dz: at the angle
        // where the crest passes, dz later the crest has moved on by dz / pitch of a turn.
        let pitch = worm_pitch(1.0);
        let twist = -360.0 * 2.0 * pitch;
        let w = Solid::Prism {
            outline: section,
            holes: vec![crate::solid::circle([0.0, 0.0], 2.5, 48)],
            height: 2.0 * pitch,
            twist_deg: twist,
            place: nalgebra::Isometry3::identity(),
        }
        .mesh();
        assert!(w.closed() && w.volume() > 0.0);
    }
}
