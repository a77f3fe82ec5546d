//! Map building when the body model is wrong, as a print's is: frames rendered from the true
//! body, the map cast onto an ellipsoid 1% too large. Casting alone puts every landmark on the
//! wrong surface; triangulation over a turntable survey (the parallax comes from the table)
//! pulls the landmarks back to where the keypoints really are.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use testbed_config::Config;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::natural_map::{NaturalLandmark, PoseCov};
use testbed_scene::rig::Rig;

use testbed_sim::scene;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::map_build::MapBuilder;
use testbed_vision::markers::marker_bitmaps;

fn median_mm(map: &[NaturalLandmark]) -> f64 {
    let mut e: Vec<f64> =
        map.iter().map(|l| l.truth_error_m * 1e3).filter(|e| e.is_finite()).collect();
    assert!(e.len() > 100, "{} landmarks with a truth error", e.len());
    e.sort_by(f64::total_cmp);
    e[e.len() / 2]
}

#[test]
fn triangulation_corrects_a_wrong_body_model() {
    let config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    // The print's relief is on both: the model is wrong in size only.
    let render = &config.simulator.render;
    let truth_body = Body::from_config(&config.body).unwrap().with_relief(&config.body, render);
    let mut wrong = config.body.clone();
    wrong.semi_axes_m = wrong.semi_axes_m.map(|a| a * 1.01);
    let model = Body::from_config(&wrong).unwrap().with_relief(&wrong, render);
    let markers = marker_bitmaps(config.body.marker_dictionary, truth_body.pads.len()).unwrap();
    let mut renderer = scene::renderer(&config, &truth_body, markers).unwrap();
    let rig = Rig::from_config(&config.stage.geometry);
    let camera = Camera::from_config(&config.camera);
    let (w, h) = (renderer.width(), renderer.height());
    let mut px = vec![0u8; w * h];

    let mut nc = config.natural.clone();
    nc.map_build.min_observations = 2;
    let mut cast_only = MapBuilder::new(&nc, model.clone(), camera.clone())
        .unwrap()
        .with_truth_body(truth_body.clone());
    nc.map_build.triangulate = true;
    nc.map_build.surface_sigma_m = 0.002; // a loose prior: the model is known to be off
    let mut triangulated = MapBuilder::new(&nc, model, camera).unwrap().with_truth_body(truth_body);
    for (st, tt) in [-24.0f64, -12.0, 0.0, 12.0, 24.0].iter().enumerate() {
        for d in [0.35, 0.28] {
            let sc = scene::scene(
                &config,
                rig.rail_for_standoff(d),
                tt.to_radians(),
                &config.run.first_light(),
                3,
                0,
            );
            renderer.render(&sc, &mut px).unwrap();
            let image = borrow_mono8(&px, w, h).unwrap();
            cast_only
                .add_frame(&image, &sc.pose, &PoseCov::default(), Some(&sc.pose), st as u32, None)
                .unwrap();
            triangulated
                .add_frame(&image, &sc.pose, &PoseCov::default(), Some(&sc.pose), st as u32, None)
                .unwrap();
        }
    }
    let (a, b) = (cast_only.finish(), triangulated.finish());
    let refined = b.iter().filter(|l| l.triangulated).count();
    let (ma, mb) = (median_mm(&a), median_mm(&b));
    let offset = {
        let mut o: Vec<f64> =
            b.iter().filter(|l| l.triangulated).map(|l| l.surface_offset_m * 1e3).collect();
        o.sort_by(f64::total_cmp);
        o[o.len() / 2]
    };
    eprintln!("cast only: median {ma:.3} mm; triangulated ({refined} of {}): median {mb:.3} mm, median offset {offset:.3} mm", b.len());
    assert!(refined > b.len() / 2, "{refined} of {} triangulated", b.len());
    assert!(ma > 0.3, "a 1% larger model should misplace the cast landmarks: {ma:.3} mm");
    // Not all the way back: the relief's shadows move over the surface as the table turns the
    // body under the light, so a keypoint on a shadow's edge is no fixed point of the body
    // (on the bare ellipsoid 0.39 mm against 1.00 cast only; with relief 0.44 against 0.86).
    assert!(mb < 0.6 * ma, "triangulation: {mb:.3} mm against {ma:.3} mm cast only");
    // The model is too large: the true points lie inside it.
    assert!(offset < -0.2, "median offset {offset:.3} mm");
}
