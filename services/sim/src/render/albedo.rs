//! The body's procedural surface albedo: craters, boulders (the features of
//! `testbed_scene::surface`) and fine grain, denser on one side and absent from a bald patch,
//! baked once into a cube map (`SphereMap`). Deterministic for a seed: the renderer, the
//! natural-feature map builder and CAD all see the same surface.

use nalgebra::Vector3;

use testbed_config::{BodyConfig, RenderConfig};
use testbed_scene::surface::{Features, Lookup, SphereMap};

use super::noise::splitmix64;

/// Base albedo of the matte print.
const BASE: f64 = 0.5;

pub struct AlbedoMap {
    inv_semi_axes: Vector3<f64>,
    map: SphereMap<f32>,
}

impl AlbedoMap {
    pub fn new(body: &BodyConfig, render: &RenderConfig, features: &Features) -> Self {
        let semi_axes = Vector3::from(body.semi_axes_m);
        let patch = Vector3::from(body.placement.bald_patch.direction).normalize();
        let patch_cos = body.placement.bald_patch.half_angle_deg.to_radians().cos();
        let seed = render.surface_seed;
        let map = SphereMap::bake(render.texture_px as usize, |_, s| {
            let bald = s.dot(&patch) > patch_cos;
            let grain =
                0.06 * value_noise(&(s * 60.0), seed) + 0.03 * value_noise(&(s * 160.0), seed ^ 1);
            let mut a = BASE + if bald { 0.15 * grain } else { grain };
            for f in features.near(&s) {
                let rho = (s - f.center).norm() / f.radius;
                a += if f.crater { crater_profile(rho) } else { boulder_profile(rho) };
            }
            a.clamp(0.02, 1.0) as f32
        });
        AlbedoMap { inv_semi_axes: semi_axes.map(|a| 1.0 / a), map }
    }

    /// Albedo at a body-frame surface point, bilinear between texels.
    pub fn sample(&self, x: &Vector3<f64>) -> f32 {
        self.map.sample(&x.component_mul(&self.inv_semi_axes))
    }

    /// Albedo at a lookup of a map of the same width (the relief's).
    pub fn at(&self, l: &Lookup) -> f32 {
        self.map.at(l)
    }

    pub fn width(&self) -> usize {
        self.map.width()
    }
}

/// Dark floor, bright raised rim.
fn crater_profile(rho: f64) -> f64 {
    if rho < 0.8 {
        -0.12 * (1.0 - 0.5 * rho * rho)
    } else if rho < 1.2 {
        0.14 * (1.0 - (rho - 1.0).abs() / 0.2)
    } else {
        0.0
    }
}

fn boulder_profile(rho: f64) -> f64 {
    if rho < 1.0 {
        0.22 * (1.0 - rho * rho)
    } else {
        0.0
    }
}

/// Trilinear value noise in [-1, 1] on the integer lattice, smoothstep-blended.
fn value_noise(p: &Vector3<f64>, seed: u64) -> f64 {
    let (x0, y0, z0) = (p.x.floor(), p.y.floor(), p.z.floor());
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (fx, fy, fz) = (s(p.x - x0), s(p.y - y0), s(p.z - z0));
    let lattice = |i: i64, j: i64, k: i64| {
        let h = splitmix64(
            seed ^ (i as u64).wrapping_mul(0x9E37_79B9)
                ^ (j as u64).wrapping_mul(0x85EB_CA6B).rotate_left(21)
                ^ (k as u64).wrapping_mul(0xC2B2_AE35).rotate_left(42),
        );
        (h >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let (i, j, k) = (x0 as i64, y0 as i64, z0 as i64);
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let x00 = lerp(lattice(i, j, k), lattice(i + 1, j, k), fx);
    let x10 = lerp(lattice(i, j + 1, k), lattice(i + 1, j + 1, k), fx);
    let x01 = lerp(lattice(i, j, k + 1), lattice(i + 1, j, k + 1), fx);
    let x11 = lerp(lattice(i, j + 1, k + 1), lattice(i + 1, j + 1, k + 1), fx);
    lerp(lerp(x00, x10, fy), lerp(x01, x11, fy), fz)
}
