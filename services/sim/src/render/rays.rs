//! The per-camera ray table: the undistorted unit ray through every pixel corner, computed
//! once per camera (inverting the distortion per pixel per frame would dominate the frame).
//!
//! Rays inside a pixel are bilinear blends of its four corner rays, renormalized: the
//! distortion is smooth on a pixel's scale, so one table serves any supersampling. The
//! pixels' centre rays, which every frame casts, are kept blended (12 bytes a pixel): the
//! blend and its square root cost a tenth of a one-ray frame.

use nalgebra::{Vector2, Vector3};
use testbed_scene::camera::Camera;

pub struct RayTable {
    width: usize,
    height: usize,
    /// (width + 1) x (height + 1) corner rays, row-major; corner (i, j) is at pixel
    /// coordinates (i - 0.5, j - 0.5).
    corners: Vec<[f32; 3]>,
    /// width x height unit rays through the pixels' centres, row-major.
    centres: Vec<[f32; 3]>,
}

#[derive(Debug, thiserror::Error)]
#[error(
    "the distortion model cannot be inverted at pixel corner ({u}, {v}): check camera.distortion"
)]
pub struct RayError {
    pub u: f64,
    pub v: f64,
}

impl RayTable {
    pub fn new(camera: &Camera) -> Result<Self, RayError> {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let mut corners = Vec::with_capacity((w + 1) * (h + 1));
        for j in 0..=h {
            for i in 0..=w {
                let (u, v) = (i as f64 - 0.5, j as f64 - 0.5);
                let r = camera.ray(&Vector2::new(u, v)).ok_or(RayError { u, v })?;
                corners.push([r.x as f32, r.y as f32, r.z as f32]);
            }
        }
        // The centres are blended from the corners, as any other ray is.
        let corners_only = RayTable { width: w, height: h, corners, centres: Vec::new() };
        let centres = (0..w * h)
            .map(|i| corners_only.ray(i % w, i / w, 0.5, 0.5).map(|c| c as f32).into())
            .collect();
        Ok(RayTable { centres, ..corners_only })
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// The unit ray through the centre of pixel (x, y): `ray(x, y, 0.5, 0.5)` to f32's
    /// precision.
    #[inline]
    pub fn centre(&self, x: usize, y: usize) -> Vector3<f64> {
        let c = self.centres[y * self.width + x];
        Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64)
    }

    /// The unit ray at fractional position (fx, fy) in [0, 1)^2 inside pixel (x, y).
    #[inline]
    pub fn ray(&self, x: usize, y: usize, fx: f32, fy: f32) -> Vector3<f64> {
        let stride = self.width + 1;
        let c00 = self.corners[y * stride + x];
        let c10 = self.corners[y * stride + x + 1];
        let c01 = self.corners[(y + 1) * stride + x];
        let c11 = self.corners[(y + 1) * stride + x + 1];
        let mix = |k: usize| {
            let top = c00[k] + (c10[k] - c00[k]) * fx;
            let bottom = c01[k] + (c11[k] - c01[k]) * fx;
            (top + (bottom - top) * fy) as f64
        };
        Vector3::new(mix(0), mix(1), mix(2)).normalize()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use testbed_scene::camera::Distortion;

    #[test]
    fn interpolated_rays_project_back_to_their_pixel() {
        let mut cam = Camera {
            width: 160,
            height: 90,
            fx: 123.0,
            fy: 124.0,
            cx: 79.5,
            cy: 44.5,
            dist: Distortion { k1: -0.1, k2: 0.05, p1: 0.001, p2: -0.001, k3: 0.0 },
            max_normalized_radius: f64::INFINITY,
        };
        cam.max_normalized_radius = 2.0;
        let t = RayTable::new(&cam).unwrap();
        for (x, y, fx, fy) in [(0, 0, 0.5, 0.5), (79, 44, 0.25, 0.75), (159, 89, 0.9, 0.1)] {
            let ray = t.ray(x, y, fx, fy);
            let p = cam.project(&ray).unwrap();
            let want = Vector2::new(x as f64 - 0.5 + fx as f64, y as f64 - 0.5 + fy as f64);
            assert!((p - want).norm() < 2e-3, "pixel ({x}, {y}) + ({fx}, {fy}): {p} vs {want}");
            if (fx, fy) == (0.5, 0.5) {
                let c = t.centre(x, y);
                assert!((c - ray).norm() < 1e-6 && (c.norm() - 1.0).abs() < 1e-6, "{c} {ray}");
            }
        }
    }
}
