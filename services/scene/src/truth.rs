//! The truth's own uncertainty: what the stage and the rig geometry leave unknown about the
//! camera pose a run.csv row calls truth, as a covariance in the estimate's error state
//! (position in the body frame, attitude right-multiplied), so a consistency test can judge the
//! estimate against `P + P_truth` rather than against a truth taken as exact.
//!
//! Four independent 1-sigmas (`testbed_stage::budget` fills them from its terms):
//! - along the rail: the camera moves along the rail axis, `dp = R_k^T a ds`;
//! - the table's angle: the body turns about its axis `k` through the pivot `o`, so
//!   `dp = -(k x (p - o)) d(theta)` and the attitude error is `k d(theta)`;
//! - the rig geometry's position and attitude (isotropic: the calibration records their RSS
//!   over three axes). The position's grows with the stand-off (the geometry's angles turn a
//!   camera farther out by more): it is given at the run's nearest and farthest stations and
//!   taken linearly between them (held beyond).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::axis_angle;
use crate::rig::Rig;

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TruthModel {
    pub rail_sigma_m: f64,
    pub table_sigma_rad: f64,
    /// RSS over three axes (m) at the stand-offs `standoffs_m` (nearest, farthest).
    pub geometry_position_sigma_m: [f64; 2],
    pub standoffs_m: [f64; 2],
    /// RSS over three axes (rad).
    pub geometry_attitude_sigma_rad: f64,
}

/// The truth's covariance at one stage reading: position (m^2) and attitude (rad^2) blocks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthCovariance {
    pub position: Matrix3<f64>,
    pub attitude: Matrix3<f64>,
}

impl TruthModel {
    /// The geometry's position 1-sigma at a camera `d` from the body's centre.
    pub fn geometry_position_sigma(&self, d: f64) -> f64 {
        let ([near, far], [s_near, s_far]) = (self.standoffs_m, self.geometry_position_sigma_m);
        if far - near <= 0.0 {
            return s_far.max(s_near);
        }
        let t = ((d - near) / (far - near)).clamp(0.0, 1.0);
        s_near + t * (s_far - s_near)
    }

    pub fn covariance(&self, rig: &Rig, rail_m: f64, turntable_rad: f64) -> TruthCovariance {
        let k = rig.turntable_axis();
        let r_k = axis_angle(&k, rig.table_angle(turntable_rad));
        let along = r_k.inverse() * rig.rail_axis();
        let p = rig.camera_pose(rail_m, turntable_rad).p;
        let lateral: Vector3<f64> = -k.cross(&(p - rig.pivot()));
        let outer = |v: &Vector3<f64>, s: f64| v * v.transpose() * (s * s);
        let iso = |s: f64| Matrix3::identity() * (s * s / 3.0);
        TruthCovariance {
            position: outer(&along, self.rail_sigma_m)
                + outer(&lateral, self.table_sigma_rad)
                + iso(self.geometry_position_sigma(p.norm())),
            attitude: outer(&k, self.table_sigma_rad) + iso(self.geometry_attitude_sigma_rad),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::local_error;
    use testbed_config::StageGeometry;

    fn rig() -> Rig {
        Rig::from_config(&StageGeometry {
            rail_axis: [1.0, 0.0, 0.0],
            rail_zero_m: 0.65,
            mount_offset_m: [0.001, 0.0, 0.0],
            mount_offset_sigma_m: 0.0,
            mount_rotation_deg: [0.0; 3],
            up_axis: [0.0, 0.0, 1.0],
            turntable_axis: [0.0, 0.0, 1.0],
            turntable_pivot_m: [0.002, 0.001, 0.0],
            turntable_error_deg: [0.0; 2],
            turntable_error_sigma_deg: 0.0,
            angle_sigma_deg: 0.0,
            calibrated: None,
        })
    }

    /// Each term's covariance is the spread of the pose when only that term is perturbed:
    /// checked against finite differences of the rig's own pose.
    #[test]
    fn each_term_moves_the_pose_as_the_rig_does() {
        let rig = rig();
        let (s, t) = (0.3, 0.7);
        let pose = rig.camera_pose(s, t);
        let h = 1e-6;
        let table = TruthModel { table_sigma_rad: h, ..Default::default() }.covariance(&rig, s, t);
        let turned = rig.camera_pose(s, t + h);
        let dp = turned.p - pose.p;
        let dq = local_error(&pose.q, &turned.q);
        assert!((table.position - dp * dp.transpose()).norm() < 1e-15, "{dp}");
        assert!((table.attitude - dq * dq.transpose()).norm() < 1e-15, "{dq}");
        let rail = TruthModel { rail_sigma_m: h, ..Default::default() }.covariance(&rig, s, t);
        let dp = rig.camera_pose(s + h, t).p - pose.p;
        assert!((rail.position - dp * dp.transpose()).norm() < 1e-20, "{dp}");
        assert_eq!(rail.attitude, Matrix3::zeros());
    }

    #[test]
    fn the_geometry_terms_are_isotropic_with_their_rss() {
        let m = TruthModel {
            geometry_position_sigma_m: [1e-5, 3e-5],
            standoffs_m: [0.2, 0.6],
            geometry_attitude_sigma_rad: 2e-5,
            ..Default::default()
        };
        let rig = rig();
        // Rail position 0.25 is 0.4 m out (rail_zero 0.65, the mount offset 1 mm along).
        let c = m.covariance(&rig, 0.25, 0.0);
        let d = rig.camera_pose(0.25, 0.0).p.norm();
        assert!((c.position.trace().sqrt() - (1e-5 + (d - 0.2) / 0.4 * 2e-5)).abs() < 1e-15);
        assert!((c.attitude.trace().sqrt() - 2e-5).abs() < 1e-15);
        // Held beyond the stations.
        assert!((m.geometry_position_sigma(0.1) - 1e-5).abs() < 1e-18);
        assert!((m.geometry_position_sigma(0.9) - 3e-5).abs() < 1e-18);
    }
}
