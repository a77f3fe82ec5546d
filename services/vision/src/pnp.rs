//! The initial pose from one frame, for `estimator.initial.source: pnp`: OpenCV's PnP with
//! RANSAC over the landmark map (EPnP on minimal sets), then Levenberg-Marquardt on the
//! inliers. OpenCV's answer is `x_cam = R x_body + t`; the project's pose is
//! `x_cam = R(q) (x_body - p)`, so `R(q) = R` and `p = -R^T t`.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector2, Vector3};
use opencv::calib3d;
use opencv::core::{Mat, MatTraitConst, Point2d, Point3d, Vector};
use testbed_scene::camera::Camera;
use testbed_scene::geometry::Pose;

use crate::VisionError;

#[derive(Debug, Clone, PartialEq)]
pub struct PnpSolution {
    pub pose: Pose,
    /// Correspondences consistent with the pose (RANSAC inliers).
    pub inliers: usize,
    /// Reprojection RMS over the inliers, through the camera model (px).
    pub rms_px: f64,
}

/// RANSAC inlier threshold (px): generous against detector noise, tight against a
/// mis-associated marker.
const INLIER_PX: f32 = 4.0;

/// Solve for the camera pose from landmark positions (body frame) and their pixels. Needs at
/// least 6 correspondences (EPnP is unreliable below that); fails rather than guess.
pub fn solve(
    camera: &Camera,
    points: &[(Vector3<f64>, Vector2<f64>)],
) -> Result<PnpSolution, VisionError> {
    if points.len() < 6 {
        return Err(VisionError::Pnp(format!(
            "{} correspondences; at least 6 needed",
            points.len()
        )));
    }
    let object: Vector<Point3d> = points.iter().map(|(l, _)| Point3d::new(l.x, l.y, l.z)).collect();
    let image: Vector<Point2d> = points.iter().map(|(_, u)| Point2d::new(u.x, u.y)).collect();
    let k = Mat::from_slice_2d(&[
        [camera.fx, 0.0, camera.cx],
        [0.0, camera.fy, camera.cy],
        [0.0, 0.0, 1.0],
    ])?;
    let d = &camera.dist;
    let coefficients = [d.k1, d.k2, d.p1, d.p2, d.k3];
    let dist = Mat::from_slice(&coefficients)?;
    let (mut rvec, mut tvec, mut inliers) = (Mat::default(), Mat::default(), Vector::<i32>::new());
    let found = calib3d::solve_pnp_ransac(
        &object,
        &image,
        &k,
        &dist,
        &mut rvec,
        &mut tvec,
        false,
        200,
        INLIER_PX,
        0.999,
        &mut inliers,
        calib3d::SOLVEPNP_EPNP,
    )?;
    if !found || inliers.len() < 6 {
        return Err(VisionError::Pnp(format!(
            "RANSAC found {} consistent correspondences of {}",
            inliers.len(),
            points.len()
        )));
    }
    let inlier_obj: Vector<Point3d> =
        inliers.iter().map(|i| object.get(i as usize)).collect::<Result<_, _>>()?;
    let inlier_img: Vector<Point2d> =
        inliers.iter().map(|i| image.get(i as usize)).collect::<Result<_, _>>()?;
    calib3d::solve_pnp(
        &inlier_obj,
        &inlier_img,
        &k,
        &dist,
        &mut rvec,
        &mut tvec,
        true,
        calib3d::SOLVEPNP_ITERATIVE,
    )?;
    let mut r = Mat::default();
    calib3d::rodrigues_def(&rvec, &mut r)?;
    let m = |row: i32, col: i32| -> Result<f64, VisionError> { Ok(*r.at_2d::<f64>(row, col)?) };
    let r = Matrix3::new(
        m(0, 0)?,
        m(0, 1)?,
        m(0, 2)?,
        m(1, 0)?,
        m(1, 1)?,
        m(1, 2)?,
        m(2, 0)?,
        m(2, 1)?,
        m(2, 2)?,
    );
    let t = Vector3::new(*tvec.at::<f64>(0)?, *tvec.at::<f64>(1)?, *tvec.at::<f64>(2)?);
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    let pose = Pose::new(-(q.inverse() * t), q);
    let residuals: Vec<f64> = inliers
        .iter()
        .filter_map(|i| {
            let (l, u) = &points[i as usize];
            camera.observe(&pose, l).map(|o| (o.pixel - u).norm_squared())
        })
        .collect();
    if residuals.is_empty() {
        return Err(VisionError::Pnp("the solution puts every landmark behind the camera".into()));
    }
    let rms_px = (residuals.iter().sum::<f64>() / residuals.len() as f64).sqrt();
    Ok(PnpSolution { pose, inliers: inliers.len(), rms_px })
}

#[cfg(test)]
mod tests {
    use super::*;
    use testbed_config::Config;
    use testbed_scene::body::Body;
    use testbed_scene::landmarks::LandmarkMap;
    use testbed_scene::rig::Rig;

    #[test]
    fn recovers_the_pose_through_distortion_noise_and_a_wrong_marker() {
        let c = Config::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config.yaml"
        )))
        .unwrap();
        let camera = Camera::from_config(&c.camera);
        let map = LandmarkMap::from_body(&Body::from_config(&c.body).unwrap());
        let truth = Rig::from_config(&c.stage.geometry).camera_pose(0.25, 0.4);
        // Landmarks in view (in front, facing the camera), with a deterministic +-0.5 px jitter.
        let mut points: Vec<(Vector3<f64>, Vector2<f64>)> = map
            .iter()
            .filter(|l| l.normal.dot(&(truth.p - l.position)) > 0.3 * (truth.p - l.position).norm())
            .filter_map(|l| camera.observe(&truth, &l.position).map(|o| (l.position, o.pixel)))
            .enumerate()
            .map(|(i, (l, u))| {
                (
                    l,
                    u + Vector2::new(
                        ((i * 7) % 11) as f64 / 10.0 - 0.5,
                        ((i * 5) % 13) as f64 / 12.0 - 0.5,
                    ),
                )
            })
            .collect();
        assert!(points.len() >= 20, "{} landmarks in view", points.len());
        // One marker's four corners carry another marker's pixels: a mis-association.
        for k in 0..4 {
            let other = points[points.len() - 1 - k].1;
            points[k].1 = other;
        }
        let s = solve(&camera, &points).unwrap();
        let dp = (s.pose.p - truth.p).norm();
        let dq = s.pose.q.angle_to(&truth.q).to_degrees();
        assert!(dp < 2e-3 && dq < 0.2, "PnP off by {:.2} mm, {:.3} deg", dp * 1e3, dq);
        assert!(
            s.inliers <= points.len() - 4 && s.inliers >= points.len() - 8,
            "{} inliers of {}",
            s.inliers,
            points.len()
        );
        assert!(s.rms_px < 0.6, "{} px", s.rms_px);
        assert!(matches!(solve(&camera, &points[..5]), Err(VisionError::Pnp(_))));
    }
}
