//! Which of a natural landmark's survey views (its patches) a frame is aligned against.
//!
//! What an aligned patch puts at the landmark moves as the view leaves the patch's own: the
//! relief is not the plane the patch is warped through, and its shading follows the light.
//! Both moves are smooth in the view (and, on a turntable, in the light, which turns with the
//! body), so where a view lies between two survey views the blend of the two patches, each
//! warped into it and weighted by where between, cancels their first-order parts; beyond the
//! last view only the nearest patch is left. The tracker blends a landmark's templates
//! ([`blend`]). The filter sizes the off-survey noise by what an interpolation between the
//! survey's views as a whole leaves ([`off_view_deg`], [`off_dirs_deg`] for the lights of a
//! landmark's light setting): what a view moves neighbouring landmarks share, and landmarks
//! surveyed on either side of a view pull the pose opposite ways, so the pose's error follows
//! the survey's coverage more than any one landmark's patches.

use nalgebra::{Matrix2, Vector2, Vector3};

use crate::camera::Camera;
use crate::geometry::Pose;
use crate::lighting::angle;

/// The linear map from pixel offsets around the landmark `x` (normal `n`, body frame) in the
/// view from `current` to pixel offsets around it in the view from `reference`, through the
/// plane tangent there (the local homography, by central differences of half a pixel).
pub fn affine(
    camera: &Camera,
    current: &Pose,
    reference: &Pose,
    x: &Vector3<f64>,
    n: &Vector3<f64>,
) -> Option<Matrix2<f64>> {
    let at = camera.project(&current.to_camera(x))?;
    let onto_reference = |pixel: Vector2<f64>| {
        let dir = current.q.inverse() * camera.ray(&pixel)?;
        let t = n.dot(&(x - current.p)) / n.dot(&dir);
        (t > 0.0).then_some(())?;
        camera.project(&reference.to_camera(&(current.p + t * dir)))
    };
    let mut a = Matrix2::zeros();
    for k in 0..2 {
        let mut e = Vector2::zeros();
        e[k] = 0.5;
        a.set_column(k, &(onto_reference(at + e)? - onto_reference(at - e)?));
    }
    Some(a)
}

/// One survey view of a blend: its index among the landmark's views, its weight, and the
/// warp from the current view's pixel offsets into its patch's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Part {
    pub view: usize,
    pub weight: f64,
    pub warp: Matrix2<f64>,
}

/// The views a frame is aligned against: the nearest alone (weight 1), or the nearest and
/// the view beyond the current one from it, weights summing to 1.
pub type Blend = Vec<Part>;

/// The blend for the landmark `x` (normal `n`) seen from `current`, among its survey camera
/// poses `views`. The nearest view is the one whose warp is nearest the identity (scale,
/// foreshortening, rotation); a second is one whose direction from the landmark lies beyond
/// the current direction from the nearest's ([`between`]), the nearest such by its warp,
/// weighted by where between the current direction falls. `None` when no view projects the
/// landmark.
pub fn blend(
    camera: &Camera,
    current: &Pose,
    x: &Vector3<f64>,
    n: &Vector3<f64>,
    views: &[Pose],
) -> Option<Blend> {
    let warps: Vec<(usize, Matrix2<f64>)> = views
        .iter()
        .enumerate()
        .filter_map(|(i, v)| Some((i, affine(camera, current, v, x, n)?)))
        .collect();
    let off_identity = |m: &Matrix2<f64>| (m - Matrix2::identity()).norm();
    let nearest = |a: &&(usize, Matrix2<f64>), b: &&(usize, Matrix2<f64>)| {
        off_identity(&a.1).total_cmp(&off_identity(&b.1))
    };
    let &(first, warp) = warps.iter().min_by(nearest)?;
    let dir = |p: &Vector3<f64>| (p - x).normalize();
    let (d, d1) = (dir(&current.p), dir(&views[first].p));
    let beyond = warps
        .iter()
        .filter_map(|&(i, w)| Some((i, w, between(&d, &d1, &dir(&views[i].p))?)))
        .min_by(|a, b| off_identity(&a.1).total_cmp(&off_identity(&b.1)));
    Some(match beyond {
        Some((second, w2, t)) => {
            vec![
                Part { view: first, weight: 1.0 - t, warp },
                Part { view: second, weight: t, warp: w2 },
            ]
        }
        None => vec![Part { view: first, weight: 1.0, warp }],
    })
}

/// Where the unit direction `d` lies from `d1` toward `d2`: the fraction of the way, when it
/// projects strictly between them and within 45 deg of the line through them.
pub fn between(d: &Vector3<f64>, d1: &Vector3<f64>, d2: &Vector3<f64>) -> Option<f64> {
    let seg = d2 - d1;
    let along = (d - d1).dot(&seg) / seg.norm_squared().max(f64::MIN_POSITIVE);
    let across = (d - d1 - along * seg).norm();
    (along > 0.0 && along < 1.0 && across <= along * seg.norm()).then_some(along)
}

/// What a survey whose cameras stood at `views` leaves of the view of `x` from `camera`
/// (deg, [`off_dirs_deg`] of the directions from `x`).
pub fn off_view_deg<'a>(
    x: &Vector3<f64>,
    camera: &Vector3<f64>,
    views: impl IntoIterator<Item = &'a Vector3<f64>>,
) -> f64 {
    let dirs: Vec<Vector3<f64>> = views.into_iter().map(|v| v - x).collect();
    off_dirs_deg(&(camera - x), &dirs)
}

/// What surveyed directions `dirs` leave of the direction `d` (deg, [`off_deg`]; none need
/// be unit): between two of them (the nearest by angle, and the nearest beyond `d` from it)
/// their interpolation's residual, beyond the last the angle to the nearest; 0 without any.
pub fn off_dirs_deg(d: &Vector3<f64>, dirs: &[Vector3<f64>]) -> f64 {
    let d = d.normalize();
    let dirs: Vec<Vector3<f64>> = dirs.iter().map(|v| v.normalize()).collect();
    let by_angle = |a: &&Vector3<f64>, b: &&Vector3<f64>| angle(&d, a).total_cmp(&angle(&d, b));
    let Some(d1) = dirs.iter().min_by(by_angle) else { return 0.0 };
    let beyond = dirs
        .iter()
        .filter_map(|d2| Some((d2, between(&d, d1, d2)?)))
        .min_by(|a, b| angle(&d, a.0).total_cmp(&angle(&d, b.0)));
    match beyond {
        Some((d2, t)) => off_deg(&d, &[(*d1, 1.0 - t), (*d2, t)]),
        None => off_deg(&d, &[(*d1, 1.0)]),
    }
}

/// How far (deg) the direction `current` is from what the blend of the unit directions
/// `parts` (direction, weight) interpolates: the angle to their weighted mean, which is all
/// of it beyond the last view, plus `w1 w2` times the angle between two blended views (what
/// a smooth error's curvature leaves between two views that both fit: the product of the
/// angles to each over their spread). 0 without parts.
pub fn off_deg(current: &Vector3<f64>, parts: &[(Vector3<f64>, f64)]) -> f64 {
    let mean: Vector3<f64> = parts.iter().map(|(d, w)| d * *w).sum();
    if mean.norm() == 0.0 {
        return 0.0;
    }
    let spread = match parts {
        [(a, wa), (b, wb)] => wa * wb * angle(a, b),
        _ => 0.0,
    };
    (angle(current, &mean) + spread).to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn camera() -> Camera {
        let config = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml");
        Camera::from_config(&testbed_config::Config::load(&config).unwrap().camera)
    }

    /// A camera `range` m from the landmark at the origin (normal +x), looking at it, turned
    /// by `deg` about the vertical.
    fn view_at(deg: f64, range: f64) -> Pose {
        let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), deg.to_radians());
        let p = turn * Vector3::new(range, 0.0, 0.0);
        // face_towards takes the camera's +z to -p: camera -> body.
        let q = UnitQuaternion::face_towards(&-p, &Vector3::new(0.0, 0.0, -1.0)).inverse();
        Pose::new(p, q)
    }

    fn view(deg: f64) -> Pose {
        view_at(deg, 0.4)
    }

    /// The tangent plane's map between two views of a point: the identity from the same pose,
    /// twice the scale from half the distance.
    #[test]
    fn the_affine_map_follows_distance() {
        let (x, n) = (Vector3::zeros(), Vector3::x());
        let (far, near) = (view_at(0.0, 0.6), view_at(0.0, 0.3));
        let same = affine(&camera(), &far, &far, &x, &n).unwrap();
        assert!((same - Matrix2::identity()).norm() < 1e-6, "{same}");
        let closer = affine(&camera(), &far, &near, &x, &n).unwrap();
        assert!((closer - Matrix2::identity() * 2.0).norm() < 0.02, "{closer}");
    }

    #[test]
    fn between_two_views_both_are_blended_by_where_beyond_the_last_only_the_nearest() {
        let (x, n) = (Vector3::zeros(), Vector3::x());
        let views = [view(-10.0), view(0.0), view(10.0), view(20.0)];
        let b = blend(&camera(), &view(12.5), &x, &n, &views).unwrap();
        assert_eq!(b.iter().map(|p| p.view).collect::<Vec<_>>(), vec![2, 3]);
        assert!((b[0].weight - 0.75).abs() < 0.02 && (b[1].weight - 0.25).abs() < 0.02, "{b:?}");
        // At a survey view: that view alone, its warp the identity.
        let at = blend(&camera(), &view(0.0), &x, &n, &views).unwrap();
        assert_eq!(at.len(), 1);
        assert_eq!(at[0].view, 1);
        assert!((at[0].warp - Matrix2::identity()).norm() < 1e-6);
        // Beyond the last view: it alone.
        let beyond = blend(&camera(), &view(25.0), &x, &n, &views).unwrap();
        assert_eq!((beyond.len(), beyond[0].view, beyond[0].weight), (1, 3, 1.0));
    }

    #[test]
    fn what_a_blend_leaves_is_the_angle_beyond_and_the_curvature_between() {
        let d = |deg: f64| {
            let r = deg.to_radians();
            Vector3::new(r.cos(), r.sin(), 0.0)
        };
        // Beyond a single view: the angle to it.
        assert!((off_deg(&d(5.0), &[(d(0.0), 1.0)]) - 5.0).abs() < 1e-9);
        // Midway between two 10 deg apart: nothing to first order, 1/4 of their spread left.
        assert!((off_deg(&d(5.0), &[(d(0.0), 0.5), (d(10.0), 0.5)]) - 2.5).abs() < 1e-6);
        // At one of them the other weighs nothing.
        assert!(off_deg(&d(0.0), &[(d(0.0), 1.0), (d(10.0), 0.0)]).abs() < 1e-9);
        assert_eq!(off_deg(&d(0.0), &[]), 0.0);
        // A survey's cameras: between two, the interpolation's residual; beyond, the angle.
        let x = Vector3::zeros();
        let views = [view(-10.0).p, view(0.0).p, view(10.0).p];
        assert!((off_view_deg(&x, &view(5.0).p, &views) - 2.5).abs() < 0.01);
        assert!((off_view_deg(&x, &view(2.5).p, &views) - 1.875).abs() < 0.01);
        assert!((off_view_deg(&x, &view(14.0).p, &views) - 4.0).abs() < 0.01);
        assert!(off_view_deg(&x, &view(0.0).p, &views).abs() < 1e-6);
        assert_eq!(off_view_deg(&x, &view(3.0).p, &[]), 0.0);
    }
}
