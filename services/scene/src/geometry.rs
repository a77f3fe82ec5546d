//! Rotation helpers on nalgebra's Hamilton quaternions.
//!
//! Conventions (docs/ARCHITECTURE.md): `q` maps body to camera, `x_cam = R(q) (x_body - p)`; the attitude
//! error is local and right-multiplied, `q_true = q_nom * exp(dtheta)`, so `dtheta` lives on
//! the body side of `R`.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// Below this angle (rad) the series forms are used: the closed forms divide by the angle.
const SMALL_ANGLE: f64 = 1e-6;

/// The cross-product matrix: `skew(a) * b == a.cross(&b)`.
pub fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// The symmetric 3 x 3 matrix whose upper triangle is `[xx, xy, xz, yy, yz, zz]`.
pub fn sym3([xx, xy, xz, yy, yz, zz]: [f64; 6]) -> Matrix3<f64> {
    Matrix3::new(xx, xy, xz, xy, yy, yz, xz, yz, zz)
}

/// A 3 x 3 matrix's upper triangle, as [`sym3`] takes it.
pub fn upper3(m: &Matrix3<f64>) -> [f64; 6] {
    [m[(0, 0)], m[(0, 1)], m[(0, 2)], m[(1, 1)], m[(1, 2)], m[(2, 2)]]
}

/// Exponential map: the rotation by `|phi|` about `phi / |phi|`.
pub fn exp_map(phi: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*phi)
}

/// Logarithm map, the inverse of [`exp_map`], with the angle in [0, pi].
pub fn log_map(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    q.scaled_axis()
}

/// The small-angle error quaternion `[1, dtheta/2]`, normalized. First-order equal to
/// `exp_map(dtheta)`; it is what linearizations mean by "dq".
pub fn small_angle_quaternion(dtheta: &Vector3<f64>) -> UnitQuaternion<f64> {
    let half = dtheta * 0.5;
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(1.0, half.x, half.y, half.z))
}

/// The local error `dtheta` with `q = q_ref * exp(dtheta)`.
pub fn local_error(q_ref: &UnitQuaternion<f64>, q: &UnitQuaternion<f64>) -> Vector3<f64> {
    log_map(&(q_ref.inverse() * q))
}

/// Rotation angle between two attitudes (rad), in [0, pi].
pub fn angle_between(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    local_error(a, b).norm()
}

/// Right Jacobian of SO(3): `exp(phi + d) ~= exp(phi) exp(Jr(phi) d)`.
///
/// The iterated update uses it to carry the prior covariance, defined in the tangent space at
/// the prior, into the tangent space at the current iterate (the MEKF's "attitude reset").
pub fn right_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let k = skew(phi);
    if theta < SMALL_ANGLE {
        return Matrix3::identity() - 0.5 * k + k * k / 6.0;
    }
    let t2 = theta * theta;
    Matrix3::identity() - (1.0 - theta.cos()) / t2 * k
        + (theta - theta.sin()) / (t2 * theta) * k * k
}

/// Rotation about a unit `axis` by `angle` (rad).
pub fn axis_angle(axis: &Vector3<f64>, angle: f64) -> UnitQuaternion<f64> {
    exp_map(&(axis.normalize() * angle))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A pose and a symmetric matrix survive their array forms exactly.
    #[test]
    fn array_forms_round_trip() {
        let pose = Pose::new(Vector3::new(0.1, -0.2, 0.5), exp_map(&Vector3::new(0.3, -0.1, 0.2)));
        let (p, q) = pose.to_arrays();
        assert_eq!(Pose::from_arrays(p, q), pose);
        let m = Matrix3::new(4.0, 1.0, 2.0, 1.0, 5.0, 3.0, 2.0, 3.0, 6.0);
        assert_eq!(upper3(&m), [4.0, 1.0, 2.0, 5.0, 3.0, 6.0]);
        assert_eq!(sym3(upper3(&m)), m);
    }

    fn vec3(max: f64) -> impl Strategy<Value = Vector3<f64>> {
        (-max..max, -max..max, -max..max).prop_map(|(x, y, z)| Vector3::new(x, y, z))
    }

    #[test]
    fn hamilton_product_composes_rotations_right_to_left() {
        // Hamilton: (a * b) rotates by b first, then a. A JPL product would fail this.
        let a = axis_angle(&Vector3::z(), std::f64::consts::FRAC_PI_2);
        let b = axis_angle(&Vector3::x(), std::f64::consts::FRAC_PI_2);
        let v = Vector3::y();
        let composed = (a * b) * v;
        let sequential = a * (b * v);
        assert!((composed - sequential).norm() < 1e-12);
        // Rotating y by +90 deg about x gives +z (right hand rule); z about z stays z.
        assert!((composed - Vector3::z()).norm() < 1e-12);
    }

    proptest! {
        #[test]
        fn skew_is_cross_product(a in vec3(10.0), b in vec3(10.0)) {
            prop_assert!((skew(&a) * b - a.cross(&b)).norm() < 1e-9);
        }

        #[test]
        fn log_inverts_exp(phi in vec3(1.7)) {
            // |phi| < pi for every draw (1.7 * sqrt(3) < pi).
            prop_assert!((log_map(&exp_map(&phi)) - phi).norm() < 1e-9);
        }

        #[test]
        fn local_error_is_right_multiplied(phi in vec3(1.0), d in vec3(0.5)) {
            let q_ref = exp_map(&phi);
            let q = q_ref * exp_map(&d);
            prop_assert!((local_error(&q_ref, &q) - d).norm() < 1e-9);
        }

        #[test]
        fn small_angle_quaternion_matches_exp_to_second_order(d in vec3(1e-3)) {
            let err = angle_between(&small_angle_quaternion(&d), &exp_map(&d));
            prop_assert!(err <= 1e-8 + d.norm().powi(3));
        }

        #[test]
        fn right_jacobian_matches_central_differences(phi in vec3(1.5)) {
            // Column i of Jr: log(exp(phi)^-1 exp(phi + h e_i)) / h, by central differences.
            let h = 1e-6;
            let jr = right_jacobian(&phi);
            let q = exp_map(&phi);
            for i in 0..3 {
                let mut e = Vector3::zeros();
                e[i] = h;
                let plus = local_error(&q, &exp_map(&(phi + e)));
                let minus = local_error(&q, &exp_map(&(phi - e)));
                let col = (plus - minus) / (2.0 * h);
                prop_assert!((col - jr.column(i)).norm() < 1e-6, "column {i}: {col} vs {}", jr.column(i));
            }
        }
    }
}

/// The camera's pose relative to the body: `p` is the camera's position in the body frame,
/// `q` maps body to camera, so `x_cam = R(q) (x_body - p)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub p: Vector3<f64>,
    pub q: UnitQuaternion<f64>,
}

impl Pose {
    pub fn new(p: Vector3<f64>, q: UnitQuaternion<f64>) -> Self {
        Self { p, q }
    }

    /// From a position and a unit quaternion's (w, x, y, z), as the wire, run.csv and the
    /// natural map store a pose.
    pub fn from_arrays(p: [f64; 3], [w, x, y, z]: [f64; 4]) -> Self {
        Self::new(Vector3::from(p), UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)))
    }

    /// Its position and its quaternion's (w, x, y, z): [`Pose::from_arrays`] inverted.
    pub fn to_arrays(&self) -> ([f64; 3], [f64; 4]) {
        let q = self.q.quaternion();
        (self.p.into(), [q.w, q.i, q.j, q.k])
    }

    /// A body-frame point in camera coordinates.
    pub fn to_camera(&self, x_body: &Vector3<f64>) -> Vector3<f64> {
        self.q * (x_body - self.p)
    }
}
