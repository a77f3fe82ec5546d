//! Error of one row's estimate against its truth, in the filter's own error-state convention:
//! position `p_est - p_true` (body frame, m) and attitude `dtheta` with
//! `q_true = q_est * exp(dtheta)` (rad), plus the NEES of each against the row's covariance.

use nalgebra::Vector3;
use testbed_core::geometry::local_error;
use testbed_core::record::RunRow;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowError {
    pub position: Vector3<f64>,
    pub attitude: Vector3<f64>,
    /// `e^T P^-1 e` for the 3 x 3 position block; NaN when the block is singular.
    pub nees_position: f64,
    pub nees_attitude: f64,
}

impl RowError {
    pub fn of(row: &RunRow) -> Self {
        let (est, truth) = (row.estimate(), row.truth());
        let position = est.p - truth.p;
        let attitude = local_error(&est.q, &truth.q);
        let nees = |e: &Vector3<f64>, p: nalgebra::Matrix3<f64>| {
            p.cholesky().map_or(f64::NAN, |c| e.dot(&c.solve(e)))
        };
        RowError {
            position,
            attitude,
            nees_position: nees(&position, row.cov_position()),
            nees_attitude: nees(&attitude, row.cov_attitude()),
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
