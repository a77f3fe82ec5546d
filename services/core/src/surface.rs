//! The body's surface features, craters and boulders, deterministic from the surface seed,
//! and the longitude-latitude maps their baked properties are looked up in. The renderer's
//! albedo and the relief (`relief.rs`) are both drawn from these features, so the painted
//! crater and the dug one are the same crater.
//!
//! Features live on the unit sphere of the ellipsoid's parametric direction `s = x / semi_axes`
//! (they stretch with the body, as a print's texture would); a radius is an angle on it.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::config::{BodyConfig, RenderConfig};

/// Crater and boulder angular radii (rad on the unit sphere): 1 to 10 mm and 0.4 to 1.3 mm on
/// the default body.
const CRATER_RADIUS: (f64, f64) = (0.015, 0.15);
const BOULDER_RADIUS: (f64, f64) = (0.006, 0.02);
/// How far a feature reaches, in its radii: a crater's ejecta blanket ends there.
pub const REACH: f64 = 1.5;
/// Lookup grid cell (unit-sphere coordinates).
const CELL: f64 = 0.2;
const GRID: usize = 11; // covers [-1.1, 1.1]

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feature {
    /// Unit direction of the centre.
    pub center: Vector3<f64>,
    /// Angular radius (rad): a crater's rim, a boulder's base.
    pub radius: f64,
    pub crater: bool,
}

/// The features and a coarse grid over the unit sphere's bounding cube: each cell lists the
/// features whose reach overlaps it.
pub struct Features {
    grid: Vec<Vec<Feature>>,
}

fn cell_of(x: f64) -> usize {
    (((x + 1.1) / CELL) as isize).clamp(0, GRID as isize - 1) as usize
}

impl Features {
    /// Uniform directions thinned by the density weight, none reaching into the bald patch.
    /// Radii follow a 1/r^2-like law (many small, few large): r = r0 (r1/r0)^(u^2).
    pub fn new(body: &BodyConfig, render: &RenderConfig) -> Self {
        let patch = Vector3::from(body.placement.bald_patch.direction).normalize();
        let patch_cos = body.placement.bald_patch.half_angle_deg.to_radians().cos();
        let dense = Vector3::from(body.placement.dense_direction).normalize();
        let mut rng = ChaCha8Rng::seed_from_u64(render.surface_seed);
        let mut list = Vec::new();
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
                    || c.dot(&patch) > (patch_cos.acos() - REACH * radius).max(0.0).cos()
                {
                    continue;
                }
                list.push(Feature { center: c, radius, crater });
                placed += 1;
            }
        }
        Features::from_list(list)
    }

    /// Features from a list (centres unit vectors), indexed for lookup.
    pub fn from_list(list: Vec<Feature>) -> Self {
        let mut grid: Vec<Vec<Feature>> = vec![Vec::new(); GRID * GRID * GRID];
        for f in list {
            let reach = REACH * f.radius;
            let lo = |k: usize| cell_of(f.center[k] - reach);
            let hi = |k: usize| cell_of(f.center[k] + reach);
            for i in lo(0)..=hi(0) {
                for j in lo(1)..=hi(1) {
                    for k in lo(2)..=hi(2) {
                        grid[(i * GRID + j) * GRID + k].push(f);
                    }
                }
            }
        }
        Features { grid }
    }

    /// The features that may reach the unit direction `s`.
    pub fn near(&self, s: &Vector3<f64>) -> &[Feature] {
        &self.grid[(cell_of(s.x) * GRID + cell_of(s.y)) * GRID + cell_of(s.z)]
    }
}

/// A longitude-latitude map over the unit sphere, `width` x `width / 2` texels, texel centres
/// at half-integer steps; longitude wraps, latitude clamps at the poles.
#[derive(PartialEq)]
pub struct SphereMap<T> {
    pub width: usize,
    pub height: usize,
    pub texels: Vec<T>,
}

/// Where a direction falls in a map: the four texels around it and the blend weights.
#[derive(Debug, Clone, Copy)]
pub struct Lookup {
    // Rows and columns of the four texels, and the blend toward the second of each.
    r0: usize,
    r1: usize,
    c0: usize,
    c1: usize,
    fu: f32,
    fv: f32,
}

impl<T: Copy + Default + Send> SphereMap<T> {
    /// Bake a map: `f` gets each texel's index and unit direction.
    pub fn bake(width: usize, f: impl Fn(usize, Vector3<f64>) -> T + Sync) -> Self {
        let height = (width / 2).max(1);
        let texels = (0..width * height)
            .into_par_iter()
            .map(|i| f(i, Self::direction(width, height, i % width, i / width)))
            .collect();
        SphereMap { width, height, texels }
    }

    /// Unit direction of texel (col, row).
    pub fn direction(width: usize, height: usize, col: usize, row: usize) -> Vector3<f64> {
        let lat =
            std::f64::consts::FRAC_PI_2 - (row as f64 + 0.5) / height as f64 * std::f64::consts::PI;
        let lon = (col as f64 + 0.5) / width as f64 * std::f64::consts::TAU - std::f64::consts::PI;
        Vector3::new(lat.cos() * lon.cos(), lat.cos() * lon.sin(), lat.sin())
    }

    /// The lookup of a direction (any length).
    #[inline]
    pub fn locate(&self, s: &Vector3<f64>) -> Lookup {
        // Per-pixel trigonometry dominated the frame; a 1e-5 rad approximation is far below
        // a texel (3e-3 rad at 2048).
        use std::f64::consts::{FRAC_1_PI, FRAC_PI_2, PI};
        let lon = fast_atan2(s.y, s.x);
        let lat = fast_atan2(s.z, (s.x * s.x + s.y * s.y).sqrt());
        let (w, h) = (self.width as f64, self.height as f64);
        // Multiplications, not divisions, and no integer division for the wrap: this runs at
        // every step of every ray's march (a quarter of a close frame's time).
        let u = (lon + PI) * (0.5 * FRAC_1_PI * w) - 0.5;
        let v = (FRAC_PI_2 - lat) * (FRAC_1_PI * h) - 0.5;
        // u in [-0.5, width - 0.5], v in [-0.5, height - 0.5]: truncation after a shift is
        // floor, without a libm call, and a column is at most one width out of range.
        let (u0, v0) = ((u + 1.0) as isize - 1, (v + 1.0) as isize - 1);
        let (width, height) = (self.width as isize, self.height as isize);
        let col = |c: isize| {
            (if c < 0 {
                c + width
            } else if c >= width {
                c - width
            } else {
                c
            }) as usize
        };
        let row = |r: isize| r.clamp(0, height - 1) as usize;
        Lookup {
            r0: row(v0),
            r1: row(v0 + 1),
            c0: col(u0),
            c1: col(u0 + 1),
            fu: (u - u0 as f64) as f32,
            fv: (v - v0 as f64) as f32,
        }
    }
}

impl SphereMap<f32> {
    /// Bilinear value at a lookup.
    #[inline]
    pub fn at(&self, l: &Lookup) -> f32 {
        let t = |r: usize, c: usize| self.texels[r * self.width + c];
        let top = t(l.r0, l.c0) + (t(l.r0, l.c1) - t(l.r0, l.c0)) * l.fu;
        let bottom = t(l.r1, l.c0) + (t(l.r1, l.c1) - t(l.r1, l.c0)) * l.fu;
        top + (bottom - top) * l.fv
    }

    pub fn sample(&self, s: &Vector3<f64>) -> f32 {
        self.at(&self.locate(s))
    }
}

impl SphereMap<[f32; 4]> {
    /// Bilinear value of one channel at a lookup.
    #[inline]
    pub fn channel(&self, l: &Lookup, k: usize) -> f32 {
        let t = |r: usize, c: usize| self.texels[r * self.width + c][k];
        let top = t(l.r0, l.c0) + (t(l.r0, l.c1) - t(l.r0, l.c0)) * l.fu;
        let bottom = t(l.r1, l.c0) + (t(l.r1, l.c1) - t(l.r1, l.c0)) * l.fu;
        top + (bottom - top) * l.fv
    }

    /// Bilinear value of all four channels at a lookup.
    #[inline]
    pub fn at(&self, l: &Lookup) -> [f32; 4] {
        let t = |r: usize, c: usize| self.texels[r * self.width + c];
        let (a, b, c, d) = (t(l.r0, l.c0), t(l.r0, l.c1), t(l.r1, l.c0), t(l.r1, l.c1));
        std::array::from_fn(|k| {
            let top = a[k] + (b[k] - a[k]) * l.fu;
            let bottom = c[k] + (d[k] - c[k]) * l.fu;
            top + (bottom - top) * l.fv
        })
    }
}

/// atan2 to about 1e-5 rad: octant reduction and a degree-9 odd minimax polynomial for
/// atan on [0, 1].
pub fn fast_atan2(y: f64, x: f64) -> f64 {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_atan2_is_accurate_everywhere() {
        let mut worst = 0.0f64;
        for i in 0..3600 {
            let a = (i as f64 / 10.0 - 180.0).to_radians();
            for r in [1e-3, 1.0, 250.0] {
                let (y, x) = (r * a.sin(), r * a.cos());
                worst = worst.max((fast_atan2(y, x) - y.atan2(x)).abs());
            }
        }
        assert!(worst < 2e-5, "{worst}");
    }

    #[test]
    fn a_baked_map_returns_its_function_between_texels() {
        // A smooth function of the direction: bilinear lookups stay within a texel's change.
        let m = SphereMap::bake(512, |_, s| (s.x + 2.0 * s.z) as f32);
        for s in [Vector3::new(0.3, -0.5, 0.2), Vector3::new(-0.9, 0.1, -0.4)] {
            let s: Vector3<f64> = s.normalize();
            let want = s.x + 2.0 * s.z;
            assert!((m.sample(&(s * 3.0)) as f64 - want).abs() < 0.02, "{s}");
        }
    }
}
