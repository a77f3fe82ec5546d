//! What every landmark of a frame off its map's survey shares, as a consider term on the pose.
//!
//! Off the survey (a view or light between or beyond the surveyed ones) the natural estimate
//! errs along two directions of the pose, measured per camera axis over the natural Monte
//! Carlos (BENCHMARKS.md, "Natural path"): an apparent turn of the body about its vertical
//! through the surface in view (across the view and pan, locked: correlation -0.99 to -1.00),
//! and the range along the optical axis. Independent per-landmark terms cannot say that: they
//! cover every direction alike, too little along those two and several times too much along
//! the rest. So the per-landmark terms (`RepeatNoise`) keep what is each landmark's own, and
//! this term, added to the estimate published like the survey poses' (Schmidt: the filter
//! cannot learn it from pixels that fit the map), carries what the frame shares.

use nalgebra::Vector3;

use crate::estimator::VIEW_REFERENCE_M;
use crate::mekf::{Mat9, Vec9, P, TH};
use testbed_scene::geometry::Pose;
use testbed_scene::landmarks::LandmarkMap;

/// The shared term's sizes, per degree off the survey at [`VIEW_REFERENCE_M`]
/// (`natural.repeat_noise.turn_mrad_per_deg`, `range_um_per_deg`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SharedOffSurvey {
    /// Of the apparent turn (rad per degree), as the square root of the depth elsewhere.
    pub turn_rad_per_deg: f64,
    /// Of the range (m per degree), as the depth squared elsewhere.
    pub range_m_per_deg: f64,
}

/// The body axis the turntable turns it about (its z, up; to within the as-built tilt, which
/// does not matter to a covariance's direction).
fn turntable_axis() -> Vector3<f64> {
    Vector3::z()
}

impl SharedOffSurvey {
    /// From `natural.repeat_noise`; `None` when the repeat model is off or both sizes are 0.
    pub fn natural(c: &testbed_config::NaturalConfig) -> Option<Self> {
        let r = &c.repeat_noise;
        (r.enabled && (r.turn_mrad_per_deg > 0.0 || r.range_um_per_deg > 0.0)).then_some(
            SharedOffSurvey {
                turn_rad_per_deg: r.turn_mrad_per_deg * 1e-3,
                range_m_per_deg: r.range_um_per_deg * 1e-6,
            },
        )
    }

    /// The consider covariance, in the filter's error state, of a camera at `camera` (body
    /// frame) whose view centres on `pivot`, `off_deg` off its map's survey.
    pub fn covariance(&self, camera: &Pose, pivot: &Vector3<f64>, off_deg: f64) -> Mat9 {
        let depth = (camera.p - pivot).norm().max(0.05);
        let s = depth / VIEW_REFERENCE_M;
        let turn = self.turn_rad_per_deg * off_deg * s.sqrt();
        let range = self.range_m_per_deg * off_deg * s * s;
        let turned = orbit(&camera.p, pivot, &turntable_axis());
        // Along the optical axis, not towards the pivot: near the body the surface facing the
        // camera centres well off its axis, and the range error is the camera's own.
        let mut ranged = Vec9::zeros();
        ranged.fixed_rows_mut::<3>(P).copy_from(&(camera.q.inverse() * Vector3::z()));
        turned * turned.transpose() * turn.powi(2) + ranged * ranged.transpose() * range.powi(2)
    }
}

/// The error state's change per radian of the camera orbiting `axis` (unit, body frame)
/// through `pivot`: what the body turned the other way about it looks like. The camera moves
/// along `axis x (camera - pivot)` and its attitude turns by `-axis` (`q' = q exp(-b axis)`
/// keeps the pivot where it was in the image).
fn orbit(camera: &Vector3<f64>, pivot: &Vector3<f64>, axis: &Vector3<f64>) -> Vec9 {
    let mut d = Vec9::zeros();
    d.fixed_rows_mut::<3>(P).copy_from(&axis.cross(&(camera - pivot)));
    d.fixed_rows_mut::<3>(TH).copy_from(&-axis);
    d
}

/// The centroid of the landmarks of `map` facing `camera` (body frame): the surface a view of
/// the body centres on, which an apparent turn pivots about. `None` when none faces it.
pub fn pivot(map: &LandmarkMap, camera: &Vector3<f64>) -> Option<Vector3<f64>> {
    let (sum, n) = map
        .iter()
        .filter(|l| l.normal.dot(&(camera - l.position)) > 0.0)
        .fold((Vector3::zeros(), 0usize), |(s, n), l| (s + l.position, n + 1));
    (n > 0).then(|| sum / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;
    use nalgebra::UnitQuaternion;
    use testbed_scene::geometry::local_error;

    fn block(m: &Mat9, r: usize, c: usize) -> Matrix3<f64> {
        m.fixed_view::<3, 3>(r, c).into_owned()
    }

    #[test]
    fn an_orbit_is_the_camera_orbiting_the_pivot_in_the_filter_s_error_state() {
        // A camera 0.5 m out along x looking back at the body, a pivot on its surface.
        let look = UnitQuaternion::face_towards(&-Vector3::x(), &Vector3::z()).inverse();
        let camera = Pose::new(Vector3::new(0.5, 0.02, 0.01), look);
        let pivot = Vector3::new(0.07, 0.0, 0.0);
        for axis in [Vector3::z_axis(), Vector3::y_axis()] {
            // The camera orbits the axis through the pivot by b, carrying its view along.
            let b = 1e-6;
            let turn = UnitQuaternion::from_axis_angle(&axis, b);
            let orbited = Pose::new(pivot + turn * (camera.p - pivot), camera.q * turn.inverse());
            // The pivot stays where it was in the image.
            let (a, o) = (camera.to_camera(&pivot), orbited.to_camera(&pivot));
            assert!((a - o).norm() < 1e-12, "{a} {o}");
            let d = orbit(&camera.p, &pivot, &axis);
            let numeric_p = (orbited.p - camera.p) / b;
            let numeric_th = local_error(&camera.q, &orbited.q) / b;
            assert!((numeric_p - d.fixed_rows::<3>(P)).norm() < 1e-6, "{numeric_p} {d}");
            assert!((numeric_th - d.fixed_rows::<3>(TH)).norm() < 1e-6, "{numeric_th} {d}");
        }
    }

    #[test]
    fn on_the_survey_nothing_is_shared_and_off_it_the_turn_locks_across_against_pan() {
        let shared = SharedOffSurvey { turn_rad_per_deg: 3e-4, range_m_per_deg: 5e-5 };
        let look = UnitQuaternion::face_towards(&-Vector3::x(), &Vector3::z()).inverse();
        let camera = Pose::new(Vector3::new(0.47, 0.0, 0.0), look);
        let pivot = Vector3::new(0.07, 0.0, 0.0);
        assert_eq!(shared.covariance(&camera, &pivot, 0.0), Mat9::zeros());
        let c = shared.covariance(&camera, &pivot, 2.0);
        // At 0.4 m, 2 deg off: 0.6 mrad of turn, 0.1 mm of range.
        let (p, th, cross) = (block(&c, P, P), block(&c, TH, TH), block(&c, P, TH));
        assert!((th[(2, 2)].sqrt() - 6e-4).abs() < 1e-12);
        assert!((p[(0, 0)].sqrt() - 1e-4).abs() < 1e-12);
        // Across (y) 0.4 m of lever per radian of turn, the opposite of the attitude's z.
        assert!((p[(1, 1)].sqrt() - 0.4 * 6e-4).abs() < 1e-12);
        assert!((cross[(1, 2)] / (p[(1, 1)] * th[(2, 2)]).sqrt() + 1.0).abs() < 1e-12);
        // Nothing down, nor about the line of sight.
        assert_eq!((p[(2, 2)], th[(0, 0)], th[(1, 1)]), (0.0, 0.0, 0.0));
        // A pivot well above the optical axis (near the body) puts no range error down.
        let above = Vector3::new(0.07, 0.0, 0.1);
        let down = block(&shared.covariance(&camera, &above, 2.0), P, P)[(2, 2)];
        assert!(down.abs() < 1e-24, "{down}");
    }
}
