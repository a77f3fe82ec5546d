//! The tri-axial ellipsoid: the body's bare shape.

use nalgebra::Vector3;

#[derive(Debug, Clone, PartialEq)]
pub struct Ellipsoid {
    pub semi_axes: Vector3<f64>,
    /// 1 / semi_axes: the renderer intersects a million rays a frame, and a multiply is
    /// several times cheaper than a divide.
    inv: Vector3<f64>,
}

impl Ellipsoid {
    pub fn new(semi_axes: Vector3<f64>) -> Self {
        Self { semi_axes, inv: semi_axes.map(|a| 1.0 / a) }
    }

    /// The surface point in direction `d` from the centre.
    pub fn point_toward(&self, d: &Vector3<f64>) -> Vector3<f64> {
        let s = d.component_div(&self.semi_axes);
        d / s.norm()
    }

    /// Outward unit normal at a surface point: the gradient of (x/a)^2 + (y/b)^2 + (z/c)^2.
    pub fn normal(&self, x: &Vector3<f64>) -> Vector3<f64> {
        let a2 = self.semi_axes.component_mul(&self.semi_axes);
        x.component_div(&a2).normalize()
    }

    /// Implicit function: < 1 inside, 1 on the surface, > 1 outside.
    pub fn level(&self, x: &Vector3<f64>) -> f64 {
        x.component_div(&self.semi_axes).norm_squared()
    }

    /// Nearest ray parameter `t > 0` at which `origin + t dir` enters the ellipsoid.
    /// Scaling by the semi-axes maps the ellipsoid to the unit sphere, where the
    /// intersection is a quadratic in `t`.
    pub fn intersect(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<f64> {
        let o = origin.component_mul(&self.inv);
        let d = dir.component_mul(&self.inv);
        let a = d.norm_squared();
        let b = o.dot(&d);
        let c = o.norm_squared() - 1.0;
        let disc = b * b - a * c;
        if disc < 0.0 {
            return None;
        }
        let sq = disc.sqrt();
        let t0 = (-b - sq) / a;
        let t1 = (-b + sq) / a;
        if t0 > 0.0 {
            Some(t0)
        } else if t1 > 0.0 {
            Some(t1)
        } else {
            None
        }
    }
}
