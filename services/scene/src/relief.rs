//! The body's relief: craters (a bowl inside a raised rim, its ejecta falling away outside)
//! and boulders (domes), a height field over the ellipsoid drawn from the same features as
//! the albedo (`surface.rs`), so the renderer and the natural map builder see one surface
//! (CAD does not carry the relief yet).
//!
//! The surface is star-shaped in the ellipsoid's scaled space `y = x / semi_axes`: in unit
//! direction `s` it lies at `y = (1 + eta(s)) s`. Heights are in the units of the features'
//! angular radii, so a crater of radius `r` has diameter `2 r` and depth `d/D * 2 r`: about
//! `d/D` times its diameter in millimetres too, to within the body's eccentricity. Under the
//! marker pads the relief fades to the bare ellipsoid (a pad is a flat boss; its top face is
//! what the camera sees there).
//!
//! `eta` and its gradient are baked once into a cube map (`surface::SphereMap`); a camera ray is
//! marched through the shell the relief occupies (sphere tracing bounded by the relief's
//! slope, then false position), or predicted from a neighbouring ray's hit. Shadows from the LED panel are baked per light position
//! (`shadow_map`), since the light stays put in the body frame for a whole station.

use nalgebra::Vector3;

use crate::pads::Pad;
use crate::surface::{Feature, Features, Lookup, SphereMap, REACH};
use testbed_config::{BodyConfig, RenderConfig};

/// Pads stand on a level terrace: the relief is flat to this far outside a pad's edge and
/// fades in over the next `PAD_RAMP_M` (a steeper fade would be the steepest slope on the
/// body, and the ray march's step is set by the steepest slope).
const PAD_MARGIN_M: f64 = 0.0005;
const PAD_RAMP_M: f64 = 0.003;
/// Ray marching: relaxation of the slope-bounded step, the most a secant step may exceed
/// it by (a crossing is caught by the sign and refined), the convergence test (y units:
/// about 0.2 um), the iteration cap (a ray grazing the limb takes the most).
const OVERRELAX: f64 = 1.6;
const SECANT_CAP: f64 = 8.0;
const CONVERGED: f64 = 3e-6;
const MAX_STEPS: usize = 256;
/// A ray beside one that hit at `t` starts its march this much before it (m), or from the
/// shell if it is already inside the body there: only a surface the ray passed right
/// through before that point (a thin crest seen edge-on) could be missed.
const HINT_MARGIN_M: f64 = 0.0002;
/// A neighbour's tangent plane predicts a ray's hit; the prediction is taken (after one Newton
/// step) when it lies this close to the surface (y units: about 6 um), else the ray is
/// marched. Farther off means an edge between the two rays: a rim, a boulder, the limb.
const PLANE_ACCEPT: f64 = 1e-4;
/// Shadow rays: samples along the way to the light (m), dense where small features cast
/// short shadows, sparse out to the largest crater's rim.
const SHADOW_STEPS: [f64; 24] = [
    0.0003, 0.0006, 0.0009, 0.0012, 0.0015, 0.0018, 0.0021, 0.0024, 0.0027, 0.0030, 0.0034, 0.0038,
    0.0043, 0.0049, 0.0056, 0.0064, 0.0074, 0.0086, 0.0100, 0.0118, 0.0140, 0.0167, 0.0200, 0.0240,
];
/// Beyond this cosine between the bare normal and the light (past the terminator), the
/// body itself hides the light: no marching needed.
const SELF_SHADOW_COS: f64 = -0.35;

/// The relief's shape, from config (`simulator.render.relief`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shape {
    pub crater_depth_to_diameter: f64,
    /// Rim height above the surroundings, as a fraction of the crater's depth.
    pub rim_to_depth: f64,
    pub boulder_height_to_diameter: f64,
}

/// Where a ray met the surface, and that point's lookup in the relief's maps (and in the
/// albedo and shadow maps of the same width), so shading it needs no second lookup.
#[derive(Debug, Clone, Copy)]
pub struct SurfaceHit {
    pub t: f64,
    pub lookup: Lookup,
    /// The gradient of F there (y space): the normal before it is scaled back to the body.
    grad: Vector3<f64>,
    /// The hit relative to the ray's origin (y space): a neighbouring ray's prediction.
    offset: Vector3<f64>,
}

#[derive(PartialEq)]
pub struct Relief {
    semi_axes: Vector3<f64>,
    inv: Vector3<f64>,
    /// eta, what a ray's march looks up at every step: in a map of its own, so a cache line
    /// holds sixteen texels (the march waits on memory, not on arithmetic).
    height: SphereMap<f32>,
    /// eta's gradient on the unit sphere (tangent, in y space): a hit's normal.
    gradient: SphereMap<[f32; 3]>,
    /// eta with the pads' top faces raised in: what casts shadows.
    occluder: SphereMap<f32>,
    /// The shell the surface lies in (eta bounds) and the occluder's top.
    lo: f64,
    hi: f64,
    occluder_hi: f64,
    /// Bound on |grad eta|: the sphere tracer's step scale.
    slope: f64,
}

impl std::fmt::Debug for Relief {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Relief")
            .field("width", &self.height.width())
            .field("eta", &(self.lo, self.hi))
            .field("slope", &self.slope)
            .finish_non_exhaustive()
    }
}

impl Feature {
    /// Height (y units) and its derivative with respect to rho = distance / radius.
    fn profile(&self, rho: f64, shape: &Shape) -> (f64, f64) {
        let diameter = 2.0 * self.radius;
        if self.crater {
            let depth = shape.crater_depth_to_diameter * diameter;
            let rim = shape.rim_to_depth * depth;
            if rho < 1.0 {
                (rim - depth * (1.0 - rho * rho), 2.0 * depth * rho)
            } else if rho < REACH {
                let q = (rho - 1.0) / (REACH - 1.0);
                (rim * (1.0 - q) * (1.0 - q), -2.0 * rim * (1.0 - q) / (REACH - 1.0))
            } else {
                (0.0, 0.0)
            }
        } else {
            let h = shape.boulder_height_to_diameter * diameter;
            if rho < 1.0 {
                (h * (1.0 - rho * rho), -2.0 * h * rho)
            } else {
                (0.0, 0.0)
            }
        }
    }
}

impl Relief {
    /// The relief of the configured body, or `None` when `simulator.render.relief` is off.
    pub fn from_config(body: &BodyConfig, render: &RenderConfig, pads: &[Pad]) -> Option<Self> {
        let r = &render.relief;
        r.enabled.then(|| {
            let shape = Shape {
                crater_depth_to_diameter: r.crater_depth_to_diameter,
                rim_to_depth: r.rim_to_depth,
                boulder_height_to_diameter: r.boulder_height_to_diameter,
            };
            let features = Features::new(body, render);
            Relief::bake(
                Vector3::from(body.semi_axes_m),
                &features,
                &shape,
                pads,
                render.texture_px as usize,
            )
        })
    }

    pub fn bake(
        semi_axes: Vector3<f64>,
        features: &Features,
        shape: &Shape,
        pads: &[Pad],
        width: usize,
    ) -> Self {
        let inv = semi_axes.map(|a| 1.0 / a);
        // One pass: eta with its gradient, and the occluder, per texel.
        let texels = SphereMap::bake(width, |_, s| {
            let x = semi_axes.component_mul(&s);
            let near: Vec<&Pad> =
                pads.iter().filter(|p| (x - p.center).norm() < p.pad_side + PAD_RAMP_M).collect();
            let (h, g) = features_height(features, shape, &s);
            let w = pad_fade(&near, &semi_axes, &s);
            let mut grad = g * w;
            if w > 0.0 && w < 1.0 {
                // The fade's own slope, by central differences on the sphere.
                let e1 = s.cross(&if s.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() });
                let e1 = e1.normalize();
                let e2 = s.cross(&e1);
                let delta = 1e-4;
                let dw = |e: &Vector3<f64>| {
                    (pad_fade(&near, &semi_axes, &(s + e * delta).normalize())
                        - pad_fade(&near, &semi_axes, &(s - e * delta).normalize()))
                        / (2.0 * delta)
                };
                grad += (e1 * dw(&e1) + e2 * dw(&e2)) * h;
            }
            // A pad's top face along the radial line x = lambda semi_axes s.
            let top = near
                .iter()
                .filter(|p| {
                    let (a, b) = p.local(&x);
                    a.abs().max(b.abs()) <= p.pad_side / 2.0
                })
                .map(|p| p.normal.dot(&p.center) / p.normal.dot(&x))
                .fold(f64::NEG_INFINITY, f64::max);
            let eta = h * w;
            (eta as f32, [grad.x as f32, grad.y as f32, grad.z as f32], eta.max(top - 1.0) as f32)
        });
        let (height, gradient, occluder) =
            (texels.map(|t| t.0), texels.map(|t| t.1), texels.map(|t| t.2));
        let (mut lo, mut hi) = (0.0f64, 0.0f64);
        for &eta in height.texels() {
            lo = lo.min(eta as f64);
            hi = hi.max(eta as f64);
        }
        let slope = gradient
            .texels()
            .iter()
            .fold(0.0f64, |m, g| m.max(Vector3::new(g[0], g[1], g[2]).norm() as f64));
        let occluder_hi = occluder.texels().iter().fold(hi, |m, &t| m.max(t as f64));
        // Bilinear lookups between texels stay inside the texel bounds; a margin covers the
        // slope between texel centres that the bake did not sample.
        Relief {
            semi_axes,
            inv,
            height,
            gradient,
            occluder,
            lo: lo - 1e-4,
            hi: hi + 1e-4,
            occluder_hi: occluder_hi + 1e-4,
            slope: slope * 1.25 + 0.05,
        }
    }

    /// How far the relief reaches above the bare ellipsoid, relative to its radius.
    pub fn top(&self) -> f64 {
        self.occluder_hi
    }

    /// Relief height at the direction of `y` (any length).
    fn eta(&self, y: &Vector3<f64>) -> f64 {
        self.height.sample(y) as f64
    }

    /// The surface point in body direction `d` from the centre.
    pub fn point_toward(&self, d: &Vector3<f64>) -> Vector3<f64> {
        let s = d.component_mul(&self.inv).normalize();
        self.semi_axes.component_mul(&(s * (1.0 + self.eta(&s))))
    }

    /// Where a body-frame point falls in the relief's maps (and in any map of the same
    /// width: the albedo, a shadow map), so one lookup serves all of a point's shading.
    pub fn locate(&self, x: &Vector3<f64>) -> Lookup {
        self.height.locate(&x.component_mul(&self.inv))
    }

    /// Outward unit normal at a surface point `x` (body frame) found at `l`. In y space the
    /// surface is the zero set of F(y) = |y| - 1 - eta(y / |y|), whose gradient is
    /// s - grad eta / |y|; a normal maps back by the inverse transpose of x = semi_axes .* y,
    /// the same scaling.
    pub fn normal(&self, x: &Vector3<f64>, l: &Lookup) -> Vector3<f64> {
        let y = x.component_mul(&self.inv);
        let r = y.norm();
        let g: Vector3<f64> = self.gradient.at(l).map(f64::from).into();
        (y / r - g / r).component_mul(&self.inv).normalize()
    }

    /// Nearest ray parameter `t > 0` at which `origin + t dir` meets the surface. `hint`, a
    /// neighbouring ray's hit, lets the march start just before it.
    pub fn intersect(
        &self,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        hint: Option<f64>,
    ) -> Option<f64> {
        let o = origin.component_mul(&self.inv);
        let d = dir.component_mul(&self.inv);
        let (t_in, t_out) = sphere_span(&o, &d, 1.0 + self.hi)?;
        if t_out <= 0.0 {
            return None;
        }
        // Inside the shell's inner sphere everything is solid: the surface comes before it.
        let inner = sphere_span(&o, &d, 1.0 + self.lo).map(|(a, _)| a).filter(|&a| a > 0.0);
        let t_end = inner.unwrap_or(t_out);
        let f = |t: f64| {
            let y = o + d * t;
            y.norm() - 1.0 - self.eta(&y)
        };
        let speed = d.norm() * (1.0 + self.slope);
        let mut t = t_in.max(0.0);
        if let Some(h) = hint.map(|h| h - HINT_MARGIN_M) {
            if h > t && h < t_end && f(h) > 0.0 {
                t = h;
            }
        }
        let mut v = f(t);
        if v <= 0.0 {
            return Some(t);
        }
        // Slope-bounded steps, lengthened toward the secant's root once two samples show the
        // way; the first sample below the surface brackets the root.
        let mut last: Option<(f64, f64)> = None;
        for _ in 0..MAX_STEPS {
            if v < CONVERGED {
                return Some(t);
            }
            let safe = OVERRELAX * v / speed;
            let step = match last {
                Some((tp, vp)) if vp > v => {
                    (1.05 * v * (t - tp) / (vp - v)).clamp(safe, SECANT_CAP * safe)
                }
                _ => safe,
            };
            let tn = (t + step).min(t_end);
            let vn = f(tn);
            if vn <= 0.0 {
                return Some(false_position(&f, t, v, tn, vn));
            }
            if tn >= t_end {
                // Left the shell without meeting the surface (the inner sphere always meets
                // it, so this is a miss above the relief).
                return None;
            }
            last = Some((t, v));
            (t, v) = (tn, vn);
        }
        Some(t)
    }

    /// `intersect` for a ray from the same origin as a neighbour that hit at `near`: the
    /// neighbour's tangent plane predicts this ray's hit, one lookup checks it (and serves
    /// the shading), one Newton step along the ray refines it. A prediction off the surface
    /// (an edge between the rays) is marched instead.
    pub fn intersect_from(
        &self,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        near: Option<&SurfaceHit>,
    ) -> Option<SurfaceHit> {
        let o = origin.component_mul(&self.inv);
        let d = dir.component_mul(&self.inv);
        if let Some(n) = near {
            let across = n.grad.dot(&d);
            if across < -1e-3 * n.grad.norm() * d.norm() {
                let t = n.grad.dot(&n.offset) / across;
                let y = o + d * t;
                let lookup = self.height.locate(&y);
                let v = y.norm() - 1.0 - self.height.at(&lookup) as f64;
                // The gradient only for a prediction on the surface: near half are not.
                if v.abs() < PLANE_ACCEPT {
                    let hit = self.hit_at(&o, &d, t, lookup);
                    let slope = hit.grad.dot(&d);
                    if slope < 0.0 {
                        let t = t - v / slope;
                        return Some(SurfaceHit { t, offset: d * t, ..hit });
                    }
                }
            }
        }
        let t = self.intersect(origin, dir, near.map(|n| n.t))?;
        Some(self.hit(&o, &d, t))
    }

    /// The hit of a body-frame ray at a parameter `t` known to be on the surface (a ray
    /// marched before): a neighbouring ray's prediction.
    pub fn hit_along(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, t: f64) -> SurfaceHit {
        self.hit(&origin.component_mul(&self.inv), &dir.component_mul(&self.inv), t)
    }

    /// The hit at parameter `t` of the y-space ray `o + t d`.
    fn hit(&self, o: &Vector3<f64>, d: &Vector3<f64>, t: f64) -> SurfaceHit {
        self.hit_at(o, d, t, self.height.locate(&(o + d * t)))
    }

    /// `hit`, with the point's lookup already found.
    fn hit_at(&self, o: &Vector3<f64>, d: &Vector3<f64>, t: f64, lookup: Lookup) -> SurfaceHit {
        let offset = d * t;
        let y = o + offset;
        let r = y.norm();
        let g: Vector3<f64> = self.gradient.at(&lookup).map(f64::from).into();
        SurfaceHit { t, lookup, grad: (y - g) / r, offset }
    }

    /// Outward unit normal (body frame) at a hit.
    pub fn hit_normal(&self, hit: &SurfaceHit) -> Vector3<f64> {
        hit.grad.component_mul(&self.inv).normalize()
    }

    /// Lit fraction of the LED panel (a disc of `radius_m` at `light`, body frame) seen from
    /// each texel of the occluder's surface: 1 in full light, 0 in the umbra, a soft ramp
    /// across the penumbra. The shadow ray is sampled out to the largest crater's reach;
    /// the closest it passes above the occluders, as a slope, against the panel's angular
    /// radius sets the fraction.
    pub fn shadow_map(&self, light: &Vector3<f64>, radius_m: f64) -> SphereMap<f32> {
        let occ = &self.occluder;
        SphereMap::bake(occ.width(), |i, s| {
            let p = self.semi_axes.component_mul(&(s * (1.0 + occ.texels()[i] as f64)));
            self.lit_fraction(&p, light, radius_m) as f32
        })
    }

    /// Lit fraction of the panel (as `shadow_map`) at one point `p` on the occluders'
    /// surface (the relief, or a pad's top face), body frame.
    pub fn lit_fraction(&self, p: &Vector3<f64>, light: &Vector3<f64>, radius_m: f64) -> f64 {
        let to = light - p;
        let dist = to.norm();
        let l = to / dist;
        let n0 = p.component_mul(&self.inv).component_mul(&self.inv).normalize();
        if n0.dot(&l) < SELF_SHADOW_COS {
            return 0.0;
        }
        let tan_a = radius_m / dist;
        let mut closest = f64::INFINITY;
        for step in SHADOW_STEPS {
            let q = p + l * step;
            let y = q.component_mul(&self.inv);
            let r = y.norm();
            if r > 1.0 + self.occluder_hi {
                break;
            }
            let above = (r - 1.0 - self.occluder.sample(&y) as f64) * q.norm() / r;
            closest = closest.min(above / step);
            if closest < -tan_a {
                break;
            }
        }
        smoothstep(0.5 + closest / (2.0 * tan_a))
    }

    /// Width of every map of this relief (and of the albedo drawn from the same config).
    pub fn width(&self) -> usize {
        self.height.width()
    }
}

/// Sum of the features' heights at unit direction `s`, and its gradient on the sphere.
fn features_height(features: &Features, shape: &Shape, s: &Vector3<f64>) -> (f64, Vector3<f64>) {
    let mut h = 0.0;
    let mut g = Vector3::zeros();
    for f in features.near(s) {
        let d = s - f.center;
        let dist = d.norm();
        let rho = dist / f.radius;
        if rho >= REACH || (!f.crater && rho >= 1.0) {
            continue;
        }
        let (v, dv) = f.profile(rho, shape);
        h += v;
        if dist > 0.0 {
            g += d * (dv / (f.radius * dist));
        }
    }
    (h, g - s * s.dot(&g))
}

/// The relief's weight near the pads: 0 on a pad and its margin, 1 beyond the ramp.
fn pad_fade(near: &[&Pad], semi_axes: &Vector3<f64>, s: &Vector3<f64>) -> f64 {
    let x = semi_axes.component_mul(s);
    near.iter().fold(1.0, |w: f64, p| {
        let (a, b) = p.local(&x);
        let out = a.abs().max(b.abs()) - p.pad_side / 2.0;
        w.min(smoothstep((out - PAD_MARGIN_M) / PAD_RAMP_M))
    })
}

/// Ray parameters where `o + t d` enters and leaves the sphere of `radius` about the origin.
fn sphere_span(o: &Vector3<f64>, d: &Vector3<f64>, radius: f64) -> Option<(f64, f64)> {
    let a = d.norm_squared();
    let b = o.dot(d);
    let c = o.norm_squared() - radius * radius;
    let disc = b * b - a * c;
    (disc >= 0.0).then(|| {
        let sq = disc.sqrt();
        ((-b - sq) / a, (-b + sq) / a)
    })
}

/// The root of `f` between `t0` (outside, `v0 > 0`) and `t1` (inside), by the Illinois
/// variant of false position.
fn false_position(f: &impl Fn(f64) -> f64, t0: f64, v0: f64, t1: f64, v1: f64) -> f64 {
    let (mut a, mut fa, mut b, mut fb) = (t0, v0, t1, v1);
    let mut side = 0;
    for _ in 0..12 {
        let c = (a * fb - b * fa) / (fb - fa);
        let fc = f(c);
        if fc.abs() < CONVERGED {
            return c;
        }
        if fc > 0.0 {
            (a, fa) = (c, fc);
            if side == 1 {
                fb /= 2.0;
            }
            side = 1;
        } else {
            (b, fb) = (c, fc);
            if side == -1 {
                fa /= 2.0;
            }
            side = -1;
        }
    }
    a
}

fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

#[cfg(test)]
mod tests {
    use super::*;

    const AXES: [f64; 3] = [0.080, 0.065, 0.050];
    const SHAPE: Shape = Shape {
        crater_depth_to_diameter: 0.15,
        rim_to_depth: 0.3,
        boulder_height_to_diameter: 0.25,
    };

    /// One crater of radius 0.1 (6.5 to 8 mm) facing +x, one boulder beside it.
    fn relief() -> Relief {
        let f = Features::from_list(vec![
            Feature { center: Vector3::x(), radius: 0.1, crater: true },
            Feature {
                center: Vector3::new(1.0, 0.0, 0.25).normalize(),
                radius: 0.02,
                crater: false,
            },
        ]);
        Relief::bake(Vector3::from(AXES), &f, &SHAPE, &[], 1024)
    }

    #[test]
    fn a_marched_ray_stops_at_the_first_crossing() {
        let r = relief();
        let o = Vector3::new(0.3, 0.01, 0.02);
        for (i, j) in (0..40).flat_map(|i| (0..40).map(move |j| (i, j))) {
            let target = Vector3::new(0.07, (i as f64 - 20.0) * 0.0006, (j as f64 - 20.0) * 0.0009);
            let d = (target - o).normalize();
            let t = r.intersect(&o, &d, None).unwrap();
            let x = o + t * d;
            let y = x.component_mul(&r.inv);
            assert!((y.norm() - 1.0 - r.eta(&y)).abs() < 1e-5, "ray {i} {j} stops off the surface");
            // Nothing solid before it: sampled every 20 um.
            let mut s = 0.0;
            while s < t - 2e-5 {
                let y = (o + s * d).component_mul(&r.inv);
                assert!(y.norm() - 1.0 - r.eta(&y) > 0.0, "ray {i} {j} passed through at {s}");
                s += 2e-5;
            }
            // A hint from a neighbour changes nothing.
            let again = r.intersect(&o, &d, Some(t + 1e-4)).unwrap();
            assert!((again - t).abs() < 1e-6, "ray {i} {j}: {again} vs {t}");
        }
    }

    #[test]
    fn a_hit_predicted_from_the_neighbouring_ray_is_the_marched_one() {
        let r = relief();
        let o = Vector3::new(0.3, 0.01, 0.02);
        let mut near: Option<SurfaceHit> = None;
        // Rays 20 um apart on the surface, across the crater, its rim and the boulder: most
        // come from the prediction, those across an edge from the march; all must agree.
        for i in 0..2000 {
            let target = Vector3::new(
                0.07,
                -0.012 + i as f64 * 1.2e-5,
                0.002 + 0.006 * (i % 7) as f64 / 7.0,
            );
            let d = (target - o).normalize();
            let hit = r.intersect_from(&o, &d, near.as_ref()).unwrap();
            let t = r.intersect(&o, &d, None).unwrap();
            assert!((hit.t - t).abs() < 1e-6, "ray {i}: {} vs {t}", hit.t);
            let x = o + t * d;
            let n = r.normal(&x, &r.locate(&x));
            assert!((r.hit_normal(&hit) - n).norm() < 1e-3, "ray {i}: normal");
            near = Some(hit);
        }
    }

    #[test]
    fn the_crater_is_as_deep_as_configured_and_its_normal_is_the_slope() {
        let r = relief();
        // Directions in y space (the features' sphere): the rim is 0.1 rad from the centre.
        let rim = r.point_toward(&Vector3::new(AXES[0], AXES[1] * 0.1f64.tan(), 0.0)).norm();
        let bare = crate::ellipsoid::Ellipsoid::new(Vector3::from(AXES))
            .point_toward(&Vector3::new(AXES[0], AXES[1] * 0.1f64.tan(), 0.0))
            .norm();
        let floor = r.point_toward(&Vector3::x()).norm();
        // Depth 0.15 x diameter 0.2 = 0.03, the rim's crest 0.3 of that above the bare
        // surface (relative heights: 2.4 mm and 0.72 mm on the 80 mm semi-axis).
        assert!((floor / AXES[0] - 1.0 - (0.009 - 0.03)).abs() < 2e-4, "{floor}");
        // The crest is sharp: bilinear lookups round it off by a texel's worth of slope.
        assert!((rim / bare - 1.0 - 0.009).abs() < 1e-3, "{}", rim / bare);
        // The normal is perpendicular to the surface: chords between neighbouring points.
        for dir in [Vector3::new(1.0, 0.05, 0.02), Vector3::new(1.0, -0.09, 0.04)] {
            let x = r.point_toward(&dir);
            let n = r.normal(&x, &r.locate(&x));
            for e in [Vector3::y() * 1e-4, Vector3::z() * 1e-4] {
                let a = r.point_toward(&(dir + e));
                let b = r.point_toward(&(dir - e));
                let chord = (a - b).normalize();
                assert!(n.dot(&chord).abs() < 0.02, "{dir}: n.chord = {}", n.dot(&chord));
            }
        }
    }

    #[test]
    fn grazing_light_shadows_the_crater_floor_on_the_side_toward_the_light() {
        let r = relief();
        // Light low over the crater from +y: 10 deg above the local horizon at its centre.
        let el = 10f64.to_radians();
        let light = Vector3::new(0.08 + 0.5 * el.sin(), 0.5 * el.cos(), 0.0);
        let map = r.shadow_map(&light, 0.025);
        let lit = |y: f64| {
            let x = r.point_toward(&Vector3::new(1.0, y, 0.0));
            map.at(&r.locate(&x))
        };
        // The floor just inside the rim nearest the light sits in the rim's shadow; the far
        // wall faces the light.
        assert!(lit(0.07) < 0.05, "near wall {}", lit(0.07));
        assert!(lit(-0.07) > 0.95, "far wall {}", lit(-0.07));
        // High sun: no shadow anywhere inside.
        let map = r.shadow_map(&Vector3::new(0.6, 0.0, 0.0), 0.025);
        for y in [-0.08, -0.04, 0.0, 0.04, 0.08] {
            let x = r.point_toward(&Vector3::new(1.0, y, 0.0));
            assert!(map.at(&r.locate(&x)) > 0.99, "{y}");
        }
    }

    #[test]
    fn under_a_pad_the_surface_is_the_bare_ellipsoid() {
        let semi = Vector3::from(AXES);
        let e = crate::ellipsoid::Ellipsoid::new(semi);
        let c = e.point_toward(&Vector3::x());
        let pad = Pad {
            marker_id: 0,
            center: c,
            normal: Vector3::x(),
            u: Vector3::y(),
            v: -Vector3::z(),
            marker_side: 0.011,
            pad_side: 0.015,
        };
        let f = || {
            Features::from_list(vec![Feature { center: Vector3::x(), radius: 0.15, crater: true }])
        };
        let r = Relief::bake(semi, &f(), &SHAPE, &[pad], 1024);
        for dir in [Vector3::x(), Vector3::new(1.0, 0.08, 0.0), Vector3::new(1.0, 0.0, -0.1)] {
            let want = e.point_toward(&dir).norm();
            assert!((r.point_toward(&dir).norm() - want).abs() < 1e-6, "{dir}");
        }
        // Beyond the ramp (11 mm from the pad's centre) the crater's ejecta is as without it.
        let without = Relief::bake(semi, &f(), &SHAPE, &[], 1024);
        let far = Vector3::new(AXES[0], AXES[1] * 0.2, 0.0);
        let raised = without.point_toward(&far).norm() - e.point_toward(&far).norm();
        assert!(raised > 5e-5, "{raised}");
        assert!((r.point_toward(&far).norm() - without.point_toward(&far).norm()).abs() < 1e-6);
    }
}
