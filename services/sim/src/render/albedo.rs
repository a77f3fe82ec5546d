//! The body's procedural surface albedo: craters, boulders and fine grain, denser on one
//! side and absent from a bald patch, baked once into a longitude-latitude map.
//!
//! Features live on the unit sphere of the ellipsoid's parametric direction `s = x / semi_axes`
//! (so they stretch with the body, as a print's texture would). The map is deterministic for
//! a seed: the renderer, the natural-feature map builder and CAD all see the same surface.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use testbed_core::config::{BodyConfig, RenderConfig};

use super::noise::splitmix64;

/// Base albedo of the matte print.
const BASE: f64 = 0.5;
/// Crater and boulder angular radii (rad on the unit sphere): 1 to 10 mm and 0.4 to 1.3 mm on
/// the default body.
const CRATER_RADIUS: (f64, f64) = (0.015, 0.15);
const BOULDER_RADIUS: (f64, f64) = (0.006, 0.02);
/// Lookup grid cell (unit-sphere coordinates); larger than any feature's reach.
const CELL: f64 = 0.2;
const GRID: usize = 11; // covers [-1.1, 1.1]

#[derive(Clone, Copy)]
struct Feature {
    center: Vector3<f64>,
    radius: f64,
    crater: bool,
}

pub struct AlbedoMap {
    inv_semi_axes: Vector3<f64>,
    width: usize,
    height: usize,
    texels: Vec<f32>,
}

fn cell_of(x: f64) -> usize {
    (((x + 1.1) / CELL) as isize).clamp(0, GRID as isize - 1) as usize
}

impl AlbedoMap {
    pub fn new(body: &BodyConfig, render: &RenderConfig) -> Self {
        let semi_axes = Vector3::from(body.semi_axes_m);
        let patch = Vector3::from(body.placement.bald_patch.direction).normalize();
        let patch_cos = body.placement.bald_patch.half_angle_deg.to_radians().cos();
        let dense = Vector3::from(body.placement.dense_direction).normalize();
        let mut rng = ChaCha8Rng::seed_from_u64(render.surface_seed);

        // Features: uniform directions thinned by the density weight, none in the bald patch.
        // Radii follow a 1/r^2-like law (many small, few large): r = r0 (r1/r0)^(u^2).
        let mut features = Vec::new();
        for (count, (r0, r1), crater) in [
            (render.crater_count, CRATER_RADIUS, true),
            (render.boulder_count, BOULDER_RADIUS, false),
        ] {
            let mut placed = 0;
            while placed < count {
                let z: f64 = rng.random_range(-1.0..1.0);
                let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let c = Vector3::new(
                    (1.0 - z * z).sqrt() * phi.cos(),
                    (1.0 - z * z).sqrt() * phi.sin(),
                    z,
                );
                let weight = 0.25 + 0.75 * (1.0 + c.dot(&dense)) / 2.0;
                let u: f64 = rng.random();
                let radius = r0 * (r1 / r0).powf(u * u);
                if rng.random::<f64>() > weight
                    || c.dot(&patch) > (patch_cos.acos() - 1.2 * radius).max(0.0).cos()
                {
                    continue;
                }
                features.push(Feature { center: c, radius, crater });
                placed += 1;
            }
        }
        let mut grid: Vec<Vec<Feature>> = vec![Vec::new(); GRID * GRID * GRID];
        for f in &features {
            let reach = 1.2 * f.radius;
            let lo = |k: usize| cell_of(f.center[k] - reach);
            let hi = |k: usize| cell_of(f.center[k] + reach);
            for i in lo(0)..=hi(0) {
                for j in lo(1)..=hi(1) {
                    for k in lo(2)..=hi(2) {
                        grid[(i * GRID + j) * GRID + k].push(*f);
                    }
                }
            }
        }

        let (width, height) = (render.texture_px as usize, render.texture_px as usize / 2);
        let seed = render.surface_seed;
        let mut texels = vec![0.0f32; width * height];
        texels.par_chunks_mut(width).enumerate().for_each(|(row, out)| {
            let lat = std::f64::consts::FRAC_PI_2
                - (row as f64 + 0.5) / height as f64 * std::f64::consts::PI;
            for (col, t) in out.iter_mut().enumerate() {
                let lon = (col as f64 + 0.5) / width as f64 * std::f64::consts::TAU
                    - std::f64::consts::PI;
                let s = Vector3::new(lat.cos() * lon.cos(), lat.cos() * lon.sin(), lat.sin());
                let bald = s.dot(&patch) > patch_cos;
                let grain = 0.06 * value_noise(&(s * 60.0), seed)
                    + 0.03 * value_noise(&(s * 160.0), seed ^ 1);
                let mut a = BASE + if bald { 0.15 * grain } else { grain };
                for f in &grid[(cell_of(s.x) * GRID + cell_of(s.y)) * GRID + cell_of(s.z)] {
                    let rho = (s - f.center).norm() / f.radius;
                    a += if f.crater { crater_profile(rho) } else { boulder_profile(rho) };
                }
                *t = a.clamp(0.02, 1.0) as f32;
            }
        });
        AlbedoMap { inv_semi_axes: semi_axes.map(|a| 1.0 / a), width, height, texels }
    }

    /// Albedo at a body-frame surface point, bilinear in longitude and latitude.
    pub fn sample(&self, x: &Vector3<f64>) -> f32 {
        let s = x.component_mul(&self.inv_semi_axes);
        // Per-pixel trigonometry dominated the frame; a 1e-5 rad approximation is far below
        // a texel (3e-3 rad at 2048).
        let lon = fast_atan2(s.y, s.x);
        let lat = fast_atan2(s.z, (s.x * s.x + s.y * s.y).sqrt());
        let u = (lon + std::f64::consts::PI) / std::f64::consts::TAU * self.width as f64 - 0.5;
        let v =
            (std::f64::consts::FRAC_PI_2 - lat) / std::f64::consts::PI * self.height as f64 - 0.5;
        let (u0, v0) = (u.floor(), v.floor());
        let (fu, fv) = ((u - u0) as f32, (v - v0) as f32);
        // Longitude wraps; latitude clamps at the poles.
        let col = |c: f64| (c as isize).rem_euclid(self.width as isize) as usize;
        let row = |r: f64| (r as isize).clamp(0, self.height as isize - 1) as usize;
        let t = |r: usize, c: usize| self.texels[r * self.width + c];
        let (r0, r1, c0, c1) = (row(v0), row(v0 + 1.0), col(u0), col(u0 + 1.0));
        let top = t(r0, c0) + (t(r0, c1) - t(r0, c0)) * fu;
        let bottom = t(r1, c0) + (t(r1, c1) - t(r1, c0)) * fu;
        top + (bottom - top) * fv
    }
}

/// atan2 to about 1e-5 rad: octant reduction and a degree-9 odd minimax polynomial for
/// atan on [0, 1].
fn fast_atan2(y: f64, x: f64) -> f64 {
    let (ax, ay) = (x.abs(), y.abs());
    let (num, den, swap) = if ay > ax { (ax, ay, true) } else { (ay, ax, false) };
    if den == 0.0 {
        return 0.0;
    }
    let t = num / den;
    let t2 = t * t;
    let mut r = t
        * (0.999_866_0
            + t2 * (-0.330_299_5 + t2 * (0.180_141_0 + t2 * (-0.085_133_0 + t2 * 0.020_835_1))));
    if swap {
        r = std::f64::consts::FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = std::f64::consts::PI - r;
    }
    if y < 0.0 {
        -r
    } else {
        r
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

#[cfg(test)]
mod tests {
    #[test]
    fn fast_atan2_is_accurate_everywhere() {
        let mut worst = 0.0f64;
        for i in 0..3600 {
            let a = (i as f64 / 10.0 - 180.0).to_radians();
            for r in [1e-3, 1.0, 250.0] {
                let (y, x) = (r * a.sin(), r * a.cos());
                worst = worst.max((super::fast_atan2(y, x) - y.atan2(x)).abs());
            }
        }
        assert!(worst < 2e-5, "{worst}");
    }
}
