//! Ground truth: the camera's pose in the body frame from the stage state.
//!
//! Frames. The rig frame is fixed to the table and coincides with the body frame when the
//! turntable reads 0. With `a` = rail_axis (from the body toward the camera), `m` =
//! mount_offset, `s` = rail position from the home switch (positive toward the body), `k` and
//! `o` the turntable axis and pivot, and `theta` the turntable angle:
//!
//! 1. Optical centre in the rig frame: `c(s) = (rail_zero_m - s) a + m`.
//! 2. Camera axes in the rig frame: `z_c = -a` (looking at the body), `y_c` = rig down
//!    orthogonalized against `z_c`, `x_c = y_c x z_c`; stacked as rows they form `R_cr0`
//!    (rig -> nominal camera). The mount rotation `exp(r)` maps nominal camera coordinates
//!    to actual ones: `R_cr = exp(r) R_cr0`.
//! 3. The turntable turns the body about `k` through `o`: `x_rig = o + R_k(theta) (x_body - o)`,
//!    `theta` the table's angle at the stage's reading `t`:
//!    `theta = t + a (cos t - 1) + b sin t` (`turntable_error_deg`: the reduction's wheel off
//!    its bearing's centre; zero at the homed reading, which the zero already holds).
//! 4. Substituting 3 into `x_cam = R_cr (x_rig - c)`:
//!    `x_cam = R_cr R_k(theta) (x_body - p)` with `p = o + R_k(theta)^T (c - o)`,
//!    i.e. the pose `(p, q)` with `R(q) = R_cr R_k(theta)`.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::geometry::{axis_angle, exp_map, Pose};
use testbed_config::Light;
use testbed_config::StageGeometry;

#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    rail_axis: Vector3<f64>,
    rail_zero_m: f64,
    mount_offset: Vector3<f64>,
    /// Rig -> camera rotation.
    r_cam_rig: UnitQuaternion<f64>,
    turntable_axis: Vector3<f64>,
    pivot: Vector3<f64>,
    /// Rig up, orthogonalized against the rail axis.
    up: Vector3<f64>,
    /// The table's once-per-revolution angle error `[a, b]` (rad).
    table_error: [f64; 2],
}

impl Rig {
    pub fn from_config(g: &StageGeometry) -> Self {
        let a = Vector3::from(g.rail_axis).normalize();
        let up = Vector3::from(g.up_axis);
        let z_c = -a;
        let y_c = (-up + up.dot(&a) * a).normalize();
        let x_c = y_c.cross(&z_c);
        let r0 = Rotation3::from_matrix_unchecked(Matrix3::from_rows(&[
            x_c.transpose(),
            y_c.transpose(),
            z_c.transpose(),
        ]));
        let mount = exp_map(&Vector3::from(g.mount_rotation_deg).map(f64::to_radians));
        Rig {
            rail_axis: a,
            rail_zero_m: g.rail_zero_m,
            mount_offset: Vector3::from(g.mount_offset_m),
            r_cam_rig: mount * UnitQuaternion::from_rotation_matrix(&r0),
            turntable_axis: Vector3::from(g.turntable_axis).normalize(),
            pivot: Vector3::from(g.turntable_pivot_m),
            up: -y_c,
            table_error: g.turntable_error_deg.map(f64::to_radians),
        }
    }

    pub fn rail_axis(&self) -> Vector3<f64> {
        self.rail_axis
    }

    pub fn turntable_axis(&self) -> Vector3<f64> {
        self.turntable_axis
    }

    pub fn pivot(&self) -> Vector3<f64> {
        self.pivot
    }

    /// The table's angle at the stage's reading `turntable_rad` (step 3).
    pub fn table_angle(&self, turntable_rad: f64) -> f64 {
        let [a, b] = self.table_error;
        turntable_rad + a * (turntable_rad.cos() - 1.0) + b * turntable_rad.sin()
    }

    /// Rail position (m from home) that puts the camera at stand-off `d` along the rail.
    pub fn rail_for_standoff(&self, d: f64) -> f64 {
        self.rail_zero_m - d
    }

    /// Optical centre in the rig frame at rail position `s` (step 1).
    pub fn camera_center_rig(&self, s: f64) -> Vector3<f64> {
        (self.rail_zero_m - s) * self.rail_axis + self.mount_offset
    }

    /// The table's rotation `R_k` at a turntable reading (step 3: body -> rig about the pivot).
    pub fn table_rotation(&self, turntable_rad: f64) -> UnitQuaternion<f64> {
        axis_angle(&self.turntable_axis, self.table_angle(turntable_rad))
    }

    /// The camera's pose in the body frame (step 4) at a stage reading.
    pub fn camera_pose(&self, rail_m: f64, turntable_rad: f64) -> Pose {
        let r_k = self.table_rotation(turntable_rad);
        let c = self.camera_center_rig(rail_m);
        Pose::new(self.pivot + r_k.inverse() * (c - self.pivot), self.r_cam_rig * r_k)
    }

    /// Rig -> camera rotation (steps 2 and the mount rotation).
    pub fn camera_rotation_rig(&self) -> UnitQuaternion<f64> {
        self.r_cam_rig
    }

    /// Position of the LED panel in the body frame at a turntable angle.
    ///
    /// The arm stands on the rig: azimuth `arm_rad` from the rail axis about up, elevation
    /// above the horizontal plane through the pivot, `distance_m` from it. Step 3 inverted
    /// carries it into the body frame: `x_body = o + R_k(theta)^T (x_rig - o)`.
    pub fn light_position_body(
        &self,
        light: &Light,
        distance_m: f64,
        turntable_rad: f64,
    ) -> Vector3<f64> {
        let (az, el) = (light.arm_rad, light.elevation_rad);
        let up = self.up;
        let side = up.cross(&self.rail_axis).normalize();
        let dir = el.cos() * (az.cos() * self.rail_axis + az.sin() * side) + el.sin() * up;
        self.rig_to_body(&(self.pivot + distance_m * dir), turntable_rad)
    }

    /// Rig -> body transform at a turntable reading (step 3 inverted).
    pub fn rig_to_body(&self, x_rig: &Vector3<f64>, turntable_rad: f64) -> Vector3<f64> {
        let r_k = self.table_rotation(turntable_rad);
        self.pivot + r_k.inverse() * (x_rig - self.pivot)
    }

    /// Body -> rig transform at a turntable reading (step 3), for independent checks.
    pub fn body_to_rig(&self, x_body: &Vector3<f64>, turntable_rad: f64) -> Vector3<f64> {
        let r_k = self.table_rotation(turntable_rad);
        self.pivot + r_k * (x_body - self.pivot)
    }
}

/// A commanded stage move seen from the body frame: `p' = D^T p + b`, `v' = D^T v`,
/// `q' = q D`. Both stage motions have this form: the rail translates the camera, the turntable
/// rotates the body about its axis (`D` is that rotation, the same axis in rig and body).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyMotion {
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

impl BodyMotion {
    /// The motion taking pose `from` to pose `to`, exact for any rigid stage move.
    pub fn between(from: &Pose, to: &Pose) -> Self {
        let d = from.q.inverse() * to.q;
        BodyMotion { rotation: d, translation: to.p - d.inverse() * from.p }
    }

    pub fn apply(&self, pose: &Pose) -> Pose {
        Pose::new(self.rotation.inverse() * pose.p + self.translation, pose.q * self.rotation)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use testbed_config::StageGeometry;

    fn geometry() -> StageGeometry {
        StageGeometry {
            rail_axis: [1.0, 0.0, 0.0],
            rail_zero_m: 0.65,
            mount_offset_m: [0.002, -0.001, 0.003],
            mount_offset_sigma_m: 0.0005,
            mount_rotation_deg: [0.5, -0.3, 0.2],
            up_axis: [0.0, 0.0, 1.0],
            turntable_axis: [0.0, 0.0, 1.0],
            turntable_pivot_m: [0.001, 0.002, 0.0],
            turntable_error_deg: [0.0; 2],
            turntable_error_sigma_deg: 0.0,
            angle_sigma_deg: 0.0,
            calibrated: None,
        }
    }

    #[test]
    fn pose_agrees_with_chaining_body_to_rig_to_camera() {
        let rig = Rig::from_config(&geometry());
        for (s, th) in [(0.05, 0.0), (0.25, 0.5), (0.45, -1.2)] {
            let pose = rig.camera_pose(s, th);
            let c = rig.camera_center_rig(s);
            for x_body in [Vector3::new(0.07, 0.0, 0.0), Vector3::new(0.01, -0.05, 0.03)] {
                let direct = rig.camera_rotation_rig() * (rig.body_to_rig(&x_body, th) - c);
                assert!((pose.to_camera(&x_body) - direct).norm() < 1e-12);
            }
        }
    }

    #[test]
    fn camera_looks_at_the_body_with_image_down_along_rig_down() {
        let mut g = geometry();
        g.mount_offset_m = [0.0; 3];
        g.mount_rotation_deg = [0.0; 3];
        g.turntable_pivot_m = [0.0; 3];
        let rig = Rig::from_config(&g);
        let pose = rig.camera_pose(rig.rail_for_standoff(0.4), 0.0);
        assert!((pose.p - Vector3::new(0.4, 0.0, 0.0)).norm() < 1e-12);
        // The body centre is straight ahead at 0.4 m; body +z (up) is camera -y (image up).
        assert!((pose.to_camera(&Vector3::zeros()) - Vector3::new(0.0, 0.0, 0.4)).norm() < 1e-12);
        let up = pose.q * Vector3::z();
        assert!((up - -Vector3::y()).norm() < 1e-12);
        // Turning the table by +90 deg about +z carries body -y to the camera side.
        let pose = rig.camera_pose(rig.rail_for_standoff(0.4), std::f64::consts::FRAC_PI_2);
        assert!((pose.p - Vector3::new(0.0, -0.4, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn light_arm_angle_is_measured_from_the_rail_about_up() {
        let mut g = geometry();
        g.turntable_pivot_m = [0.0; 3];
        let rig = Rig::from_config(&g);
        let deg = |arm: f64, elevation: f64| Light {
            level: 1.0,
            arm_rad: arm.to_radians(),
            elevation_rad: elevation.to_radians(),
        };
        // Rail +x, up +z: 90 deg about up is +y.
        let side = rig.light_position_body(&deg(90.0, 0.0), 0.5, 0.0);
        assert!((side - Vector3::new(0.0, 0.5, 0.0)).norm() < 1e-12);
        // Zero azimuth, 90 deg elevation: straight above.
        let above = rig.light_position_body(&deg(0.0, 90.0), 0.5, 1.0);
        assert!((above - Vector3::new(0.0, 0.0, 0.5)).norm() < 1e-12);
        // The light stays in the rig while the body turns: +90 deg of table carries a light on
        // the rail axis (+x) to body -y.
        let turned = rig.light_position_body(&deg(0.0, 0.0), 0.5, std::f64::consts::FRAC_PI_2);
        assert!((turned - Vector3::new(0.0, -0.5, 0.0)).norm() < 1e-12, "{turned}");
    }

    #[test]
    fn the_table_error_vanishes_at_the_homed_reading_and_turns_the_body_elsewhere() {
        let mut g = geometry();
        g.turntable_error_deg = [0.02, -0.03];
        let rig = Rig::from_config(&g);
        assert_eq!(rig.table_angle(0.0), 0.0);
        let t = std::f64::consts::FRAC_PI_2;
        // At a quarter turn, a (cos t - 1) + b sin t = -a + b.
        let expected = t + (-0.02 - 0.03_f64).to_radians();
        assert!((rig.table_angle(t) - expected).abs() < 1e-15);
        // The same pose as a rig without the error read at the table's true angle.
        g.turntable_error_deg = [0.0; 2];
        let exact = Rig::from_config(&g).camera_pose(0.2, rig.table_angle(t));
        let pose = rig.camera_pose(0.2, t);
        assert!((pose.p - exact.p).norm() < 1e-15 && pose.q.angle_to(&exact.q) < 1e-15);
    }

    #[test]
    fn body_motion_between_stations_is_exact() {
        let rig = Rig::from_config(&geometry());
        let a = rig.camera_pose(0.1, 0.2);
        let b = rig.camera_pose(0.3, 0.9);
        let m = BodyMotion::between(&a, &b);
        let moved = m.apply(&a);
        assert!((moved.p - b.p).norm() < 1e-12);
        assert!(moved.q.angle_to(&b.q) < 1e-12);
    }
}
