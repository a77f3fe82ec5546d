//! A frame's landmarks as the filter saw them (`LandmarkView`), for a viewer: each observed
//! one used or gated, where the prior predicted it, and the ones predicted in view that were
//! not observed. Built by the estimate daemon only while a viewer subscribes.

use nalgebra::Vector3;
use testbed_estimator::estimator::Model;
use testbed_ipc_types::{landmark_status, LandmarkView, Observation, ViewedLandmark};
use testbed_scene::ellipsoid::Ellipsoid;
use testbed_scene::geometry::Pose;
use testbed_scene::landmarks::{visibility, Visibility};

/// What "predicted in view" means: the simulator's visibility test (facing within
/// `max_incidence_rad`, `margin_px` inside the image, not hidden by the ellipsoid).
pub struct InViewTest {
    pub ellipsoid: Ellipsoid,
    pub max_incidence_rad: f64,
    pub margin_px: f64,
}

/// `observed` in the batch's order; `used` per observation whose id is in the map, as
/// [`testbed_estimator::estimator::Estimator::used`] reports it; `prior` the pose the update
/// started from.
pub fn landmark_view(
    seq: u64,
    model: &Model,
    test: &InViewTest,
    observed: &[Observation],
    used: &[bool],
    prior: &Pose,
) -> LandmarkView {
    let mut view = LandmarkView { seq, ..LandmarkView::default() };
    let project = |x: &Vector3<f64>| model.camera.project(&prior.to_camera(x));
    let mut in_map = used.iter();
    let mut seen = std::collections::HashSet::with_capacity(observed.len());
    for o in observed {
        let Some(l) = model.map.get(o.id) else { continue };
        seen.insert(o.id);
        let accepted = in_map.next().copied().unwrap_or(false);
        let p = project(&l.position);
        view.push(ViewedLandmark {
            id: o.id,
            status: if accepted { landmark_status::ACCEPTED } else { landmark_status::GATED },
            u: o.u,
            v: o.v,
            predicted_u: p.map_or(f64::NAN, |p| p.x),
            predicted_v: p.map_or(f64::NAN, |p| p.y),
            position: l.position.into(),
        });
    }
    for l in model.map.iter().filter(|l| !seen.contains(&l.id)) {
        let (v, pixel) = visibility(
            &model.camera,
            &test.ellipsoid,
            prior,
            l,
            test.max_incidence_rad,
            test.margin_px,
        );
        if let (Visibility::Visible, Some(p)) = (v, pixel) {
            view.push(ViewedLandmark {
                id: l.id,
                status: landmark_status::MISSED,
                u: p.x,
                v: p.y,
                predicted_u: p.x,
                predicted_v: p.y,
                position: l.position.into(),
            });
        }
    }
    view
}

#[cfg(test)]
mod tests {
    use super::*;
    use testbed_config::Config;
    use testbed_scene::body::Body;
    use testbed_scene::rig::Rig;

    #[test]
    fn observed_landmarks_carry_their_use_and_the_unobserved_in_view_are_missed() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml");
        let config = Config::load(&path).unwrap();
        let model = crate::natural::Detection::Aruco.filter_model(&config).unwrap();
        let body = Body::from_config(&config.body).unwrap();
        let rig = Rig::from_config(&config.stage.geometry);
        let pose = rig.camera_pose(rig.rail_for_standoff(0.4), 0.0);
        let test = InViewTest {
            ellipsoid: body.ellipsoid.clone(),
            max_incidence_rad: config.simulator.max_incidence_deg.to_radians(),
            margin_px: config.simulator.edge_margin_px,
        };
        let in_view: Vec<_> = model
            .map
            .iter()
            .filter_map(|l| match visibility(&model.camera, &body.ellipsoid, &pose, l, 1.2, 5.0) {
                (Visibility::Visible, Some(p)) => Some((l.id, p)),
                _ => None,
            })
            .collect();
        assert!(in_view.len() > 8, "{} in view", in_view.len());
        // Observe the first three exactly where predicted, plus an id no map has; the filter
        // used the first two.
        let mut obs: Vec<_> =
            in_view[..3].iter().map(|(id, p)| Observation { id: *id, u: p.x, v: p.y }).collect();
        obs.insert(1, Observation { id: 999_999, u: 1.0, v: 1.0 });
        let view = landmark_view(7, &model, &test, &obs, &[true, true, false], &pose);
        let l = view.landmarks();
        let status: Vec<u32> = l[..3].iter().map(|l| l.status).collect();
        use landmark_status::*;
        assert_eq!(status, [ACCEPTED, ACCEPTED, GATED]);
        assert_eq!(l[0].id, in_view[0].0);
        assert!(
            (l[0].predicted_u - l[0].u).abs() < 1e-9 && (l[0].predicted_v - l[0].v).abs() < 1e-9
        );
        // Every other landmark in view (by the configured test) is missed, none observed twice.
        let missed: Vec<u32> = l[3..].iter().map(|l| l.status).collect();
        assert!(missed.iter().all(|s| *s == MISSED) && !missed.is_empty());
        assert!(l[3..].iter().all(|m| !obs.iter().any(|o| o.id == m.id)));
        assert_eq!((view.seq, view.truncated), (7, 0));
    }
}
