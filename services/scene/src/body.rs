//! The tri-axial ellipsoid and its flat marker pads.
//!
//! Each ArUco marker sits on a small flat square pad tangent to the ellipsoid at its placement
//! point, so its four corners have exact body-frame positions (a marker printed on the curved
//! surface itself would not be square, and its corners would have no exact position). The
//! ellipsoid is convex, so a tangent pad lies outside it everywhere but at its centre.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use std::sync::Arc;

use crate::ellipsoid::Ellipsoid;
use crate::pads::Pad;
use crate::relief::Relief;
use testbed_config::{BodyConfig, RenderConfig};

/// Sample budget per marker for the placement; a layout that cannot be found within it is an
/// error (the separation or the patch leaves no room), never a silently shorter map.
const PLACEMENT_TRIES_PER_MARKER: usize = 20_000;

#[derive(Debug, thiserror::Error)]
pub enum BodyError {
    #[error("body.placement: only {placed} of {wanted} markers fit with min_separation_m = {separation} m outside the bald patch; reduce count or separation")]
    Placement { placed: usize, wanted: usize, separation: f64 },
}

/// A marker's bit pattern, border included: `side` x `side` cells, row-major from the top row
/// of the marker image, `true` for white. Built from the OpenCV dictionary by the vision
/// crate, so the renderer and CAD stay free of OpenCV.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerBitmap {
    pub side: usize,
    pub cells: Vec<bool>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Body {
    pub ellipsoid: Ellipsoid,
    pub pads: Vec<Pad>,
    /// The craters and boulders as topography, when attached (`with_relief`): then rays meet
    /// the relief, not the bare ellipsoid. Baking it takes a second, so only the users that
    /// cast rays onto the surface attach it.
    pub relief: Option<Arc<Relief>>,
}

impl Body {
    /// The body from config: ellipsoid and a deterministic pad layout (same config, same
    /// layout, so the map, the renderer and the CAD agree).
    ///
    /// Layout: directions drawn uniformly on the sphere and mapped to the surface, accepted
    /// with a weight that falls from 1 toward `dense_direction` to `1 - density_bias` opposite,
    /// rejected inside the bald patch or nearer than `min_separation_m` to a placed pad.
    pub fn from_config(b: &BodyConfig) -> Result<Body, BodyError> {
        let ellipsoid = Ellipsoid::new(Vector3::from(b.semi_axes_m));
        let p = &b.placement;
        let patch_dir = Vector3::from(p.bald_patch.direction).normalize();
        let dense = Vector3::from(p.dense_direction).normalize();
        let patch_cos = p.bald_patch.half_angle_deg.to_radians().cos();
        let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
        let wanted = p.count as usize;
        let mut centers: Vec<Vector3<f64>> = Vec::with_capacity(wanted);
        for _ in 0..wanted * PLACEMENT_TRIES_PER_MARKER {
            if centers.len() == wanted {
                break;
            }
            let d = random_unit(&mut rng);
            let weight = 1.0 - p.density_bias * (1.0 - d.dot(&dense)) / 2.0;
            if rng.random::<f64>() > weight {
                continue;
            }
            let x = ellipsoid.point_toward(&d);
            if x.normalize().dot(&patch_dir) > patch_cos {
                continue;
            }
            if centers.iter().any(|c| (c - x).norm() < p.min_separation_m) {
                continue;
            }
            centers.push(x);
        }
        if centers.len() < wanted {
            return Err(BodyError::Placement {
                placed: centers.len(),
                wanted,
                separation: p.min_separation_m,
            });
        }
        let side = b.pad_side();
        let pads = centers
            .into_iter()
            .enumerate()
            .map(|(i, c)| {
                let n = ellipsoid.normal(&c);
                // Marker "up" (-v) follows body +z so markers read upright from the side; near
                // the poles, where that is ill-defined, it follows body +x instead.
                let up_ref = if n.z.abs() > 0.9 { Vector3::x() } else { Vector3::z() };
                let up = (up_ref - up_ref.dot(&n) * n).normalize();
                let v = -up;
                let u = n.cross(&v);
                Pad {
                    marker_id: i as u32,
                    center: c,
                    normal: n,
                    u,
                    v,
                    marker_side: b.marker_size_m,
                    pad_side: side,
                }
            })
            .collect();
        Ok(Body { ellipsoid, pads, relief: None })
    }

    /// The body with the relief of `simulator.render.relief` attached (none when it is off).
    pub fn with_relief(mut self, body: &BodyConfig, render: &RenderConfig) -> Body {
        self.relief = Relief::from_config(body, render, &self.pads).map(Arc::new);
        self
    }

    /// The first surface hit along a ray: the surface (relief or ellipsoid) or a pad,
    /// whichever is nearer.
    pub fn intersect(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<(f64, Hit)> {
        let surface = match &self.relief {
            Some(r) => r.intersect(origin, dir, None),
            None => self.ellipsoid.intersect(origin, dir),
        };
        let mut best = surface.map(|t| (t, Hit::Surface));
        for (i, pad) in self.pads.iter().enumerate() {
            if let Some(t) = pad.intersect(origin, dir) {
                // A pad touches the surface at its centre: there the two hits coincide, and
                // the pad must win the tie, or its centre would flicker.
                if best
                    .is_none_or(|(tb, hit)| t < tb || (hit == Hit::Surface && t < tb + PAD_TIE_M))
                {
                    best = Some((t, Hit::Pad(i)));
                }
            }
        }
        best
    }

    /// The surface point (relief or ellipsoid) in direction `d` from the centre.
    pub fn point_toward(&self, d: &Vector3<f64>) -> Vector3<f64> {
        match &self.relief {
            Some(r) => r.point_toward(d),
            None => self.ellipsoid.point_toward(d),
        }
    }

    /// Fraction of the LED panel (a disc of `radius_m` at `light`) that reaches the surface
    /// point `x`: the relief's marched shadow (relief on relief, the pads' bosses, the limb),
    /// or on the bare ellipsoid the terminator alone.
    pub fn lit_fraction(&self, x: &Vector3<f64>, light: &Vector3<f64>, radius_m: f64) -> f64 {
        match &self.relief {
            Some(r) => r.lit_fraction(x, light, radius_m),
            None => (self.ellipsoid.normal(x).dot(&(light - x)) > 0.0) as u8 as f64,
        }
    }

    /// Outward unit normal at a surface point (not on a pad).
    pub fn normal(&self, x: &Vector3<f64>) -> Vector3<f64> {
        match &self.relief {
            Some(r) => r.normal(x, &r.locate(x)),
            None => self.ellipsoid.normal(x),
        }
    }
}

/// A pad beats the surface it touches at its centre when their hits are this close along a
/// ray (m): more than the relief march's error, less than the sag of the surface under any
/// part of a pad a ray could reach first (the relief is level near a pad).
pub const PAD_TIE_M: f64 = 1e-5;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hit {
    Surface,
    /// Index into `Body::pads`.
    Pad(usize),
}

fn random_unit(rng: &mut impl Rng) -> Vector3<f64> {
    // Uniform on the sphere: z uniform in [-1, 1], azimuth uniform (Archimedes).
    let z: f64 = rng.random_range(-1.0..1.0);
    let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let r = (1.0 - z * z).sqrt();
    Vector3::new(r * phi.cos(), r * phi.sin(), z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use testbed_config::{BaldPatchConfig, PlacementConfig};

    fn config() -> BodyConfig {
        BodyConfig {
            semi_axes_m: [0.08, 0.065, 0.05],
            marker_dictionary: testbed_config::MarkerDictionary::Dict4x4_50,
            marker_size_m: 0.011,
            quiet_zone_cells: 1,
            placement: PlacementConfig {
                count: 35,
                seed: 2,
                min_separation_m: 0.021,
                density_bias: 0.9,
                dense_direction: [1.0, 0.0, 0.0],
                bald_patch: BaldPatchConfig { direction: [-0.6, 0.8, 0.0], half_angle_deg: 30.0 },
            },
        }
    }

    #[test]
    fn pads_are_tangent_squares_with_opencv_corner_order() {
        let body = Body::from_config(&config()).unwrap();
        assert_eq!(body.pads.len(), 35);
        for pad in &body.pads {
            // Centre on the surface, normal the ellipsoid's, (u, v, normal) orthonormal with
            // u x v = -normal (the marker seen from the front is right-handed image x, y).
            assert!((body.ellipsoid.level(&pad.center) - 1.0).abs() < 1e-9);
            assert!((pad.normal - body.ellipsoid.normal(&pad.center)).norm() < 1e-12);
            assert!(pad.u.dot(&pad.normal).abs() < 1e-12 && pad.v.dot(&pad.normal).abs() < 1e-12);
            assert!((pad.u.cross(&pad.v) + pad.normal).norm() < 1e-12);
            let c = pad.corners();
            let side = pad.marker_side;
            for k in 0..4 {
                assert!(((c[k] - c[(k + 1) % 4]).norm() - side).abs() < 1e-12);
                // Every corner floats on the tangent plane outside the convex ellipsoid.
                assert!(body.ellipsoid.level(&c[k]) > 1.0);
            }
            // Top-left -> top-right runs along +u, top-right -> bottom-right along +v.
            assert!(((c[1] - c[0]).normalize() - pad.u).norm() < 1e-12);
            assert!(((c[2] - c[1]).normalize() - pad.v).norm() < 1e-12);
        }
    }

    #[test]
    fn layout_respects_separation_bald_patch_and_density() {
        let cfg = config();
        let body = Body::from_config(&cfg).unwrap();
        let patch = Vector3::from(cfg.placement.bald_patch.direction).normalize();
        let patch_cos = cfg.placement.bald_patch.half_angle_deg.to_radians().cos();
        for (i, a) in body.pads.iter().enumerate() {
            assert!(a.center.normalize().dot(&patch) <= patch_cos, "pad {i} inside the bald patch");
            for b in &body.pads[i + 1..] {
                assert!((a.center - b.center).norm() >= cfg.placement.min_separation_m);
            }
        }
        let front = body.pads.iter().filter(|p| p.normal.x > 0.0).count();
        assert!(
            front > 2 * (body.pads.len() - front),
            "the dense side must hold most markers: {front} of 35"
        );
        // Deterministic: the same config gives the same body.
        assert_eq!(Body::from_config(&cfg).unwrap(), body);
    }

    #[test]
    fn impossible_layout_is_an_error_not_a_shorter_map() {
        let mut cfg = config();
        cfg.placement.count = 50;
        cfg.placement.min_separation_m = 0.05;
        assert!(matches!(Body::from_config(&cfg), Err(BodyError::Placement { wanted: 50, .. })));
    }

    #[test]
    fn ray_hits_the_nearest_surface() {
        let body = Body::from_config(&config()).unwrap();
        let e = &body.ellipsoid;
        // Along +x from outside: enters at x = a.
        let t = e.intersect(&Vector3::new(1.0, 0.0, 0.0), &-Vector3::x()).unwrap();
        assert!((t - (1.0 - 0.08)).abs() < 1e-12);
        assert!(e.intersect(&Vector3::new(1.0, 0.2, 0.0), &-Vector3::x()).is_none());
        // A ray at a pad's centre along its normal hits the pad, not the ellipsoid behind it.
        for (i, pad) in body.pads.iter().enumerate() {
            let origin = pad.center + 0.3 * pad.normal;
            let (t, hit) = body.intersect(&origin, &-pad.normal).unwrap();
            assert_eq!(hit, Hit::Pad(i));
            assert!((t - 0.3).abs() < 1e-9);
        }
    }

    #[test]
    fn pad_side_follows_the_dictionary() {
        // 4x4 data + 1-cell border = 6 cells of 11/6 mm, plus a 1-cell quiet zone each side.
        assert!((config().pad_side() - 0.011 * 8.0 / 6.0).abs() < 1e-12);
    }
}
