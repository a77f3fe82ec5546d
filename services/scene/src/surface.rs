//! The body's surface features, craters and boulders, deterministic from the surface seed,
//! and the cube maps their baked properties are looked up in. The renderer's
//! albedo and the relief (`relief.rs`) are both drawn from these features, so the painted
//! crater and the dug one are the same crater.
//!
//! Features live on the unit sphere of the ellipsoid's parametric direction `s = x / semi_axes`
//! (they stretch with the body, as a print's texture would); a radius is an angle on it.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use testbed_config::{BodyConfig, RenderConfig};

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

/// A cube map over the unit sphere: six faces of `face` x `face` texels, a direction falling
/// on the face of its largest component at the gnomonic coordinates of the other two. Each
/// face carries a skirt of one texel beyond its edges, baked from the directions there (on
/// the neighbouring faces), so a bilinear lookup never leaves its face. Against a
/// longitude-latitude map: no trigonometry per lookup (one division) and no pole.
#[derive(PartialEq)]
pub struct SphereMap<T> {
    /// Texels around the equator that the map resolves at least (`texture_px`): a face is
    /// `width / pi` texels wide, so its coarsest texel (at the face's centre, `2 / face` rad)
    /// is no larger than a longitude-latitude map's of this width at its equator.
    width: usize,
    face: usize,
    texels: Vec<T>,
}

/// Where a direction falls in a map of a given width: the texel below and left of it (the
/// others are the next one in its row and the two in the next row) and the blend weights.
/// A lookup serves every map of that width.
#[derive(Debug, Clone, Copy)]
pub struct Lookup {
    i: usize,
    fu: f32,
    fv: f32,
}

/// Per axis of a face (x, y, z; the face is that axis's sign), the two axes of its gnomonic
/// coordinates: the same pair for both signs, as any fixed pair works (`direction` is the
/// inverse of `locate`).
const FACE_AXES: [(usize, usize); 3] = [(1, 2), (2, 0), (0, 1)];

impl<T> SphereMap<T> {
    fn face_side(width: usize) -> usize {
        ((width as f64 / std::f64::consts::PI).ceil() as usize).max(1)
    }

    /// Texels per row, the skirt included.
    fn stride(&self) -> usize {
        self.face + 2
    }

    /// The width it was baked for: maps of one width share their lookups.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Unit direction of texel `i` (skirt texels lie beyond their face's edge).
    pub fn direction(&self, i: usize) -> Vector3<f64> {
        let stride = self.stride();
        let (f, rest) = (i / (stride * stride), i % (stride * stride));
        let coord = |k: usize| ((k as f64 - 0.5) / self.face as f64) * 2.0 - 1.0;
        let (axis, sign) = (f / 2, if f % 2 == 0 { 1.0 } else { -1.0 });
        let (ua, va) = FACE_AXES[axis];
        let mut d = Vector3::zeros();
        d[axis] = sign;
        d[ua] = coord(rest % stride);
        d[va] = coord(rest / stride);
        d.normalize()
    }

    /// The same map with every texel passed through `f`.
    pub fn map<U>(&self, f: impl Fn(&T) -> U) -> SphereMap<U> {
        SphereMap {
            width: self.width,
            face: self.face,
            texels: self.texels.iter().map(f).collect(),
        }
    }

    pub fn texels(&self) -> &[T] {
        &self.texels
    }

    /// The lookup of a direction (any length, not zero).
    #[inline]
    pub fn locate(&self, s: &Vector3<f64>) -> Lookup {
        let (ax, ay, az) = (s.x.abs(), s.y.abs(), s.z.abs());
        let (f, m, a, b) = if ax >= ay && ax >= az {
            (usize::from(s.x < 0.0), ax, s.y, s.z)
        } else if ay >= az {
            (2 + usize::from(s.y < 0.0), ay, s.z, s.x)
        } else {
            (4 + usize::from(s.z < 0.0), az, s.x, s.y)
        };
        // Texel centres at (k - 0.5) / face * 2 - 1 for k in 0..face + 2 (k = 0 and face + 1
        // are the skirt): a face coordinate in [-1, 1] falls in [0.5, face + 0.5], so the
        // texel below it and the next are on the face or its skirt.
        let half = 0.5 * self.face as f64 / m;
        let u = a * half + 0.5 * self.face as f64 + 0.5;
        let v = b * half + 0.5 * self.face as f64 + 0.5;
        let top = self.face;
        // u, v >= 0.5 - rounding: truncation is floor, and the clamp keeps the texel's
        // neighbour on the skirt for a coordinate on the face's edge.
        let (c, r) = ((u as usize).min(top), (v as usize).min(top));
        let stride = self.stride();
        Lookup {
            i: (f * stride + r) * stride + c,
            fu: (u - c as f64) as f32,
            fv: (v - r as f64) as f32,
        }
    }
}

impl<T: Copy + Send> SphereMap<T> {
    /// Bake a map: `f` gets each texel's index and unit direction.
    pub fn bake(width: usize, f: impl Fn(usize, Vector3<f64>) -> T + Sync) -> Self
    where
        T: Sync,
    {
        let face = Self::face_side(width);
        let shape: SphereMap<()> = SphereMap { width, face, texels: Vec::new() };
        let n = 6 * (face + 2) * (face + 2);
        let texels = (0..n).into_par_iter().map(|i| f(i, shape.direction(i))).collect();
        SphereMap { width, face, texels }
    }
}

impl SphereMap<f32> {
    /// Bilinear value at a lookup.
    #[inline]
    pub fn at(&self, l: &Lookup) -> f32 {
        let (t, stride) = (&self.texels, self.stride());
        let (a, b, c, d) = (t[l.i], t[l.i + 1], t[l.i + stride], t[l.i + stride + 1]);
        let top = a + (b - a) * l.fu;
        let bottom = c + (d - c) * l.fu;
        top + (bottom - top) * l.fv
    }

    pub fn sample(&self, s: &Vector3<f64>) -> f32 {
        self.at(&self.locate(s))
    }
}

impl<const N: usize> SphereMap<[f32; N]> {
    /// Bilinear value of every channel at a lookup.
    #[inline]
    pub fn at(&self, l: &Lookup) -> [f32; N] {
        let (t, stride) = (&self.texels, self.stride());
        let (a, b, c, d) = (t[l.i], t[l.i + 1], t[l.i + stride], t[l.i + stride + 1]);
        std::array::from_fn(|k| {
            let top = a[k] + (b[k] - a[k]) * l.fu;
            let bottom = c[k] + (d[k] - c[k]) * l.fu;
            top + (bottom - top) * l.fv
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn a_lookup_is_continuous_across_the_faces_edges_and_corners() {
        // Bilinear error of a smooth function is second order in the texel (about 6e-3 rad
        // here): on either side of a seam, on the seam, at a cube corner, on the axes.
        let f = |s: &Vector3<f64>| (s.x + 2.0 * s.y * s.z + s.z * s.z) as f32;
        let m = SphereMap::bake(512, |_, s| f(&s));
        let e = 1e-9;
        let mut dirs = vec![Vector3::new(1.0, 1.0, 1.0), Vector3::new(-1.0, 1.0, -1.0)];
        for k in 0..3 {
            for sign in [1.0, -1.0] {
                let mut axis = Vector3::zeros();
                axis[k] = sign;
                dirs.push(axis);
                for t in [-0.7, 0.0, 0.4] {
                    // On the seam between this face and the next axis's, and just either side.
                    for off in [-e, 0.0, e] {
                        let mut d = axis;
                        d[(k + 1) % 3] = 1.0 + off;
                        d[(k + 2) % 3] = t;
                        dirs.push(d);
                    }
                }
            }
        }
        for d in dirs {
            let s = d.normalize();
            let got = m.sample(&(s * 0.7));
            assert!((got - f(&s)).abs() < 2e-4, "{s}: {got} vs {}", f(&s));
        }
    }

    #[test]
    fn a_texel_s_own_direction_finds_it() {
        let m = SphereMap::bake(100, |i, _| i as f32);
        let stride = m.stride();
        for i in (0..m.texels().len()).step_by(7) {
            // Skirt texels belong to a neighbouring face's direction: only the face's own.
            let (c, r) = (i % stride, (i / stride) % stride);
            if c == 0 || r == 0 || c == stride - 1 || r == stride - 1 {
                continue;
            }
            // Found as itself, or as the texel before it with a full blend toward it.
            let l = m.locate(&m.direction(i));
            assert!((m.at(&l) - i as f32).abs() < 0.01, "{i}: {l:?}");
        }
    }
}
