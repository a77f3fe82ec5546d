//! Error of one row's estimate against its truth, in the filter's own error-state convention:
//! position `p_est - p_true` (body frame, m) and attitude `dtheta` with
//! `q_true = q_est * exp(dtheta)` (rad), plus the NEES of each against the row's covariance,
//! and against that covariance plus the truth's own (`TruthUncertainty`).

use nalgebra::{Matrix3, Vector3};
use testbed_config::StageGeometry;
use testbed_estimator::record::RunRow;
use testbed_scene::geometry::local_error;
use testbed_scene::rig::Rig;
use testbed_scene::truth::{TruthCovariance, TruthModel};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowError {
    pub position: Vector3<f64>,
    pub attitude: Vector3<f64>,
    /// `e^T P^-1 e` for the 3 x 3 position block; NaN when the block is singular.
    pub nees_position: f64,
    pub nees_attitude: f64,
    /// The same against `P + P_truth`; NaN without a truth model.
    pub nees_position_truth: f64,
    pub nees_attitude_truth: f64,
    /// Per axis of the estimated camera (x across, y down, z along the line of sight), the
    /// 1-dof NEES of position then attitude, each against its variance on that axis. The
    /// 3-dof NEES can lie inside its band with one direction optimistic and the others
    /// cautious; these cannot.
    pub nees_camera_axes: [f64; 6],
}

/// What the truth of a run's rows is uncertain by: the stage's budget (its 1-sigmas by what
/// they are errors of) on the rig the run believed in.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthUncertainty {
    pub model: TruthModel,
    rig: Rig,
}

impl TruthUncertainty {
    pub fn new(model: TruthModel, geometry: &StageGeometry) -> Self {
        TruthUncertainty { model, rig: Rig::from_config(geometry) }
    }

    /// At a row's stage reading.
    pub fn at(&self, row: &RunRow) -> TruthCovariance {
        self.model.covariance(&self.rig, row.rail_m, row.turntable_deg.to_radians())
    }
}

fn nees(e: &Vector3<f64>, p: Matrix3<f64>) -> f64 {
    p.cholesky().map_or(f64::NAN, |c| e.dot(&c.solve(e)))
}

/// `e^2 / var` per axis of the frame `r` turns `e` and `p` into (`r e`, `r p r^T`).
fn axes_nees(e: &Vector3<f64>, p: &Matrix3<f64>, r: &Matrix3<f64>) -> [f64; 3] {
    let (e, p) = (r * e, r * p * r.transpose());
    std::array::from_fn(|i| e[i] * e[i] / p[(i, i)])
}

impl RowError {
    pub fn of(row: &RunRow, truth: Option<&TruthUncertainty>) -> Self {
        let (est, true_pose) = (row.estimate(), row.truth());
        let position = est.p - true_pose.p;
        let attitude = local_error(&est.q, &true_pose.q);
        let (p, a) = (row.cov_position(), row.cov_attitude());
        // Body to camera; the attitude error is in the body frame (`q_true = q_est exp(e)`).
        let to_camera = est.q.to_rotation_matrix().into_inner();
        let [px, py, pz] = axes_nees(&position, &p, &to_camera);
        let [ax, ay, az] = axes_nees(&attitude, &a, &to_camera);
        let (nees_position_truth, nees_attitude_truth) = match truth.map(|t| t.at(row)) {
            Some(t) => (nees(&position, p + t.position), nees(&attitude, a + t.attitude)),
            None => (f64::NAN, f64::NAN),
        };
        RowError {
            position,
            attitude,
            nees_position: nees(&position, p),
            nees_attitude: nees(&attitude, a),
            nees_position_truth,
            nees_attitude_truth,
            nees_camera_axes: [px, py, pz, ax, ay, az],
        }
    }

    /// Per-axis |error| <= 3 sigma for the 3 position then the 3 attitude components.
    pub fn inside_3sigma(&self, row: &RunRow) -> [bool; 6] {
        let s = [row.sig_px, row.sig_py, row.sig_pz, row.sig_thx, row.sig_thy, row.sig_thz];
        let e = [
            self.position.x,
            self.position.y,
            self.position.z,
            self.attitude.x,
            self.attitude.y,
            self.attitude.z,
        ];
        std::array::from_fn(|i| e[i].abs() <= 3.0 * s[i])
    }
}
