//! Pinhole camera with OpenCV's distortion model (k1, k2, p1, p2, k3) and the analytic
//! Jacobians the filter and the map builder need.
//!
//! Camera frame: x right, y down, z forward. Pixel (0, 0) is the centre of the top-left pixel,
//! so the image centre of a W x H image is ((W - 1) / 2, (H - 1) / 2).

use nalgebra::{Matrix2, Matrix2x3, Matrix3, SMatrix, Vector2, Vector3};

use crate::geometry::{skew, Pose};
use testbed_config::CameraConfig;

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
        let corners = [
            (-0.5, -0.5),
            (c.width_px as f64 - 0.5, -0.5),
            (-0.5, c.height_px as f64 - 0.5),
            (c.width_px as f64 - 0.5, c.height_px as f64 - 0.5),
        ];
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
    pub fn project_with_jacobian(
        &self,
        x: &Vector3<f64>,
    ) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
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
    pub fn observe_with(
        &self,
        r: &Matrix3<f64>,
        p: &Vector3<f64>,
        l: &Vector3<f64>,
    ) -> Option<Observed> {
        let pose_p = p;
        let x = r * (l - pose_p);
        let (pixel, jx) = self.project_with_jacobian(&x)?;
        let d_dl = jx * r;
        let mut h = PixelJacobian::zeros();
        h.fixed_view_mut::<2, 3>(0, 0).copy_from(&-d_dl);
        h.fixed_view_mut::<2, 3>(0, 6).copy_from(&-(d_dl * skew(&(l - pose_p))));
        Some(Observed { pixel, h, d_dl, depth: x.z })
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::exp_map;
    use nalgebra::UnitQuaternion;
    use proptest::prelude::*;

    /// A camera with strong distortion, so a wrong distortion derivative cannot hide.
    fn camera() -> Camera {
        let mut c = Camera {
            width: 1536,
            height: 864,
            fx: 1182.6,
            fy: 1179.3,
            cx: 770.2,
            cy: 428.9,
            dist: Distortion { k1: -0.12, k2: 0.08, p1: 0.002, p2: -0.0015, k3: -0.02 },
            max_normalized_radius: f64::INFINITY,
        };
        c.max_normalized_radius = 1.0;
        c
    }

    fn vec3(max: f64) -> impl Strategy<Value = Vector3<f64>> {
        (-max..max, -max..max, -max..max).prop_map(|(x, y, z)| Vector3::new(x, y, z))
    }

    /// A pose whose camera sees the landmark in front of it: camera 0.2..0.7 m out along a
    /// random direction, looking roughly at the origin, plus a random tilt.
    fn pose_and_landmark() -> impl Strategy<Value = (Pose, Vector3<f64>)> {
        (vec3(1.0), 0.2..0.7f64, vec3(0.3), vec3(0.05)).prop_filter_map(
            "degenerate",
            |(dir, range, tilt, l)| {
                if dir.norm() < 0.1 {
                    return None;
                }
                let p = dir.normalize() * range;
                let look = UnitQuaternion::rotation_between(&(-p).normalize(), &Vector3::z())?;
                let q = exp_map(&tilt) * look;
                let pose = Pose::new(p, q);
                (pose.to_camera(&l).z > 0.05).then_some((pose, l))
            },
        )
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(500))]

        #[test]
        fn pixel_jacobians_match_central_differences((pose, l) in pose_and_landmark()) {
            let cam = camera();
            let Some(obs) = cam.observe(&pose, &l) else { return Ok(()); };
            let h = 1e-7;
            let pixel = |pose: &Pose, l: &Vector3<f64>| cam.observe(pose, l).map(|o| o.pixel);
            for i in 0..3 {
                let mut e = Vector3::zeros();
                e[i] = h;
                // d / d dp: perturb the position additively.
                let (Some(a), Some(b)) = (pixel(&Pose::new(pose.p + e, pose.q), &l), pixel(&Pose::new(pose.p - e, pose.q), &l)) else { return Ok(()); };
                let num = (a - b) / (2.0 * h);
                prop_assert!((num - obs.h.fixed_view::<2, 1>(0, i)).norm() < 1e-4 * (1.0 + num.norm()), "dp[{i}]: {num} vs {}", obs.h.column(i));
                // d / d dtheta: right-multiplied attitude error, q * exp(dtheta).
                let (Some(a), Some(b)) = (pixel(&Pose::new(pose.p, pose.q * exp_map(&e)), &l), pixel(&Pose::new(pose.p, pose.q * exp_map(&-e)), &l)) else { return Ok(()); };
                let num = (a - b) / (2.0 * h);
                prop_assert!((num - obs.h.fixed_view::<2, 1>(0, 6 + i)).norm() < 1e-4 * (1.0 + num.norm()), "dtheta[{i}]: {num} vs {}", obs.h.column(6 + i));
                // d / d landmark.
                let (Some(a), Some(b)) = (pixel(&pose, &(l + e)), pixel(&pose, &(l - e))) else { return Ok(()); };
                let num = (a - b) / (2.0 * h);
                prop_assert!((num - obs.d_dl.column(i)).norm() < 1e-4 * (1.0 + num.norm()), "dl[{i}]: {num} vs {}", obs.d_dl.column(i));
            }
            // Velocity does not enter a pixel.
            prop_assert!(obs.h.fixed_view::<2, 3>(0, 3).norm() == 0.0);
        }

        #[test]
        fn distortion_jacobian_matches_central_differences(x in -0.6..0.6f64, y in -0.4..0.4f64) {
            let cam = camera();
            let n = Vector2::new(x, y);
            let (_, j) = cam.distort(&n);
            let h = 1e-7;
            for i in 0..2 {
                let mut e = Vector2::zeros();
                e[i] = h;
                let num = (cam.distort(&(n + e)).0 - cam.distort(&(n - e)).0) / (2.0 * h);
                prop_assert!((num - j.column(i)).norm() < 1e-6);
            }
        }

        #[test]
        fn undistort_inverts_projection(x in -0.6..0.6f64, y in -0.35..0.35f64, z in 0.1..2.0f64) {
            let cam = camera();
            let p = Vector3::new(x * z, y * z, z);
            let pixel = cam.project(&p).unwrap();
            let n = cam.undistort(&pixel).unwrap();
            prop_assert!((n - Vector2::new(x, y)).norm() < 1e-10);
            let ray = cam.ray(&pixel).unwrap();
            prop_assert!((ray - p.normalize()).norm() < 1e-10);
        }
    }

    #[test]
    fn principal_point_and_axes_follow_opencv() {
        let cam = camera();
        // On the optical axis: the principal point, whatever the distortion.
        assert!(
            (cam.project(&Vector3::new(0.0, 0.0, 1.0)).unwrap() - Vector2::new(cam.cx, cam.cy))
                .norm()
                < 1e-12
        );
        // x right, y down.
        let right = cam.project(&Vector3::new(0.1, 0.0, 1.0)).unwrap();
        let down = cam.project(&Vector3::new(0.0, 0.1, 1.0)).unwrap();
        assert!(right.x > cam.cx && (right.y - cam.cy).abs() < 1.0);
        assert!(down.y > cam.cy);
        assert!(cam.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn valid_field_reaches_the_image_corners() {
        let mut cam = camera();
        cam.max_normalized_radius = f64::INFINITY;
        let cfg = testbed_config::CameraConfig {
            width_px: cam.width,
            height_px: cam.height,
            fx_px: cam.fx,
            fy_px: cam.fy,
            cx_px: cam.cx,
            cy_px: cam.cy,
            distortion: testbed_config::DistortionConfig {
                k1: cam.dist.k1,
                k2: cam.dist.k2,
                p1: cam.dist.p1,
                p2: cam.dist.p2,
                k3: cam.dist.k3,
            },
            hfov_deg: 66.0,
            calibrated_at: None,
        };
        let cam = Camera::from_config(&cfg);
        let corner = cam.ray(&Vector2::new(-0.5, -0.5)).unwrap();
        assert!(cam.project(&corner).is_some(), "the corner ray must stay projectable");
    }
}
