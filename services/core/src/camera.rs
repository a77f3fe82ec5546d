//! Pinhole camera with OpenCV's distortion model (k1, k2, p1, p2, k3) and the analytic
//! Jacobians the filter and the map builder need.
//!
//! Camera frame: x right, y down, z forward. Pixel (0, 0) is the centre of the top-left pixel,
//! so the image centre of a W x H image is ((W - 1) / 2, (H - 1) / 2).

use nalgebra::{Matrix2, Matrix2x3, Matrix3, SMatrix, Vector2, Vector3};

use crate::config::CameraConfig;
use crate::geometry::{skew, Pose};

/// Jacobian of a pixel with respect to the 9-dimensional error state [dp, dv, dtheta].
pub type PixelJacobian = SMatrix<f64, 2, 9>;

/// Points closer to the image plane than this (m, camera z) are not projected: the
/// projection's 1/z blows up and the point is behind or inside the lens anyway.
const MIN_DEPTH_M: f64 = 1e-4;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub dist: Distortion,
    /// Largest normalized radius |(x/z, y/z)| a visible point may have. The polynomial model
    /// is only monotonic out to about the image corners; beyond, a far-off-axis point can fold
    /// back into the image, so projections past this radius are treated as outside.
    pub max_normalized_radius: f64,
}

impl Camera {
    pub fn from_config(c: &CameraConfig) -> Self {
        let d = &c.distortion;
        let mut cam = Camera {
            width: c.width_px,
            height: c.height_px,
            fx: c.fx_px,
            fy: c.fy_px,
            cx: c.cx_px,
            cy: c.cy_px,
            dist: Distortion { k1: d.k1, k2: d.k2, p1: d.p1, p2: d.p2, k3: d.k3 },
            max_normalized_radius: f64::INFINITY,
        };
        // The image corner farthest from the principal point, undistorted, with a 10% margin.
        let corners = [(-0.5, -0.5), (c.width_px as f64 - 0.5, -0.5), (-0.5, c.height_px as f64 - 0.5),
            (c.width_px as f64 - 0.5, c.height_px as f64 - 0.5)];
        let r = corners
            .iter()
            .filter_map(|&(u, v)| cam.undistort(&Vector2::new(u, v)))
            .map(|n| n.norm())
            .fold(0.0, f64::max);
        cam.max_normalized_radius = 1.1 * r;
        cam
    }

    /// Distort normalized coordinates (x/z, y/z), returning the distorted normalized point and
    /// its 2x2 Jacobian.
    pub fn distort(&self, n: &Vector2<f64>) -> (Vector2<f64>, Matrix2<f64>) {
        let Distortion { k1, k2, p1, p2, k3 } = self.dist;
        let (x, y) = (n.x, n.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let d_radial_d_r2 = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2);
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        // d r2 / dx = 2x, d r2 / dy = 2y.
        let j = Matrix2::new(
            radial + x * d_radial_d_r2 * 2.0 * x + 2.0 * p1 * y + p2 * 6.0 * x,
            x * d_radial_d_r2 * 2.0 * y + 2.0 * p1 * x + p2 * 2.0 * y,
            y * d_radial_d_r2 * 2.0 * x + p1 * 2.0 * x + 2.0 * p2 * y,
            radial + y * d_radial_d_r2 * 2.0 * y + p1 * 6.0 * y + 2.0 * p2 * x,
        );
        (Vector2::new(xd, yd), j)
    }

    /// Project a camera-frame point to a pixel, with d pixel / d x_cam. `None` if the point
    /// is behind the camera or outside the model's valid field (see `max_normalized_radius`).
    pub fn project_with_jacobian(&self, x: &Vector3<f64>) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        if x.z < MIN_DEPTH_M {
            return None;
        }
        let inv_z = 1.0 / x.z;
        let n = Vector2::new(x.x * inv_z, x.y * inv_z);
        if n.norm() > self.max_normalized_radius {
            return None;
        }
        let (d, jd) = self.distort(&n);
        let pixel = Vector2::new(self.fx * d.x + self.cx, self.fy * d.y + self.cy);
        let jn = Matrix2x3::new(inv_z, 0.0, -n.x * inv_z, 0.0, inv_z, -n.y * inv_z);
        let k = Matrix2::new(self.fx, 0.0, 0.0, self.fy);
        Some((pixel, k * jd * jn))
    }

    pub fn project(&self, x: &Vector3<f64>) -> Option<Vector2<f64>> {
        self.project_with_jacobian(x).map(|(p, _)| p)
    }

    /// Pixel -> undistorted normalized coordinates (x/z, y/z), by Newton's method on the
    /// distortion polynomial. `None` if it does not converge (far outside the calibrated field).
    pub fn undistort(&self, pixel: &Vector2<f64>) -> Option<Vector2<f64>> {
        let target = Vector2::new((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy);
        let mut n = target;
        for _ in 0..50 {
            let (d, j) = self.distort(&n);
            let step = j.try_inverse()? * (target - d);
            n += step;
            if step.norm() < 1e-14 {
                return Some(n);
            }
        }
        let (d, _) = self.distort(&n);
        ((d - target).norm() < 1e-10).then_some(n)
    }

    /// Unit ray (camera frame) through a pixel.
    pub fn ray(&self, pixel: &Vector2<f64>) -> Option<Vector3<f64>> {
        self.undistort(pixel).map(|n| Vector3::new(n.x, n.y, 1.0).normalize())
    }

    /// Whether a pixel lies inside the image, `margin` pixels in from every edge.
    pub fn in_image(&self, pixel: &Vector2<f64>, margin: f64) -> bool {
        pixel.x >= margin - 0.5
            && pixel.y >= margin - 0.5
            && pixel.x <= self.width as f64 - 0.5 - margin
            && pixel.y <= self.height as f64 - 0.5 - margin
    }

    /// The measurement model of the filter: the pixel of body-frame landmark `l` seen from
    /// `pose`, with its Jacobian against the error state [dp, dv, dtheta] and against `l`.
    ///
    /// With `x = R (l - p)` and `q_true = q * exp(dtheta)` (so `R_true ~= R (I + [dtheta]x)`):
    /// `dx/dp = -R`, `dx/dtheta = -R [l - p]x`, `dx/dl = R`; the velocity does not enter.
    pub fn observe(&self, pose: &Pose, l: &Vector3<f64>) -> Option<Observed> {
        self.observe_with(&pose.q.to_rotation_matrix().into_inner(), &pose.p, l)
    }

    /// [`Camera::observe`] with `R(q)` computed once by the caller (the filter's inner loop).
    pub fn observe_with(&self, r: &Matrix3<f64>, p: &Vector3<f64>, l: &Vector3<f64>) -> Option<Observed> {
        let pose_p = p;
        let x = r * (l - pose_p);
        let (pixel, jx) = self.project_with_jacobian(&x)?;
        let d_dp = -(jx * r);
        let d_dtheta = -(jx * r * skew(&(l - pose_p)));
        let mut h = PixelJacobian::zeros();
        h.fixed_view_mut::<2, 3>(0, 0).copy_from(&d_dp);
        h.fixed_view_mut::<2, 3>(0, 6).copy_from(&d_dtheta);
        Some(Observed { pixel, h, d_dl: jx * r, depth: x.z })
    }
}

/// A predicted observation and its Jacobians.
#[derive(Debug, Clone, Copy)]
pub struct Observed {
    pub pixel: Vector2<f64>,
    /// d pixel / d [dp, dv, dtheta].
    pub h: PixelJacobian,
    /// d pixel / d landmark (body frame), for map building.
    pub d_dl: Matrix2x3<f64>,
    /// Depth of the landmark along the optical axis (m).
    pub depth: f64,
}
