//! The natural front end against the renderer's truth: a map cast from the true poses of
//! rendered frames, then frames of another noise seed tracked against it as the detect daemon
//! does (no prior on the first frame of a station, the true pose as the prior after). Tracks
//! must land where their landmarks project from the true pose (within 0.28 mm on the surface),
//! and almost none on another feature. This pins the keypoint positions (the pyramid-level correction) and the
//! re-association after a stage move, which decided the natural path's accuracy.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use nalgebra::Vector3;
use testbed_config::Config;
use testbed_config::Light;
use testbed_estimator::mekf::Mekf;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::natural_map::{ByLight, NaturalMap, PoseCov, Provenance};
use testbed_scene::rig::Rig;

use testbed_sim::render::Renderer;
use testbed_sim::scene;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::map_build::MapBuilder;
use testbed_vision::markers::marker_bitmaps;
use testbed_vision::natural::NaturalTracker;
use testbed_vision::Prior;

/// The shipped config with a rig built as it believes itself (tracks are checked against the
/// rig's truth), the body with its relief (the map is cast onto the surface the frames are
/// rendered from), its renderer, the rig and the camera.
fn setup() -> (Config, Body, Renderer, Rig, Camera) {
    let mut config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    config.simulator.as_built = None;
    let body = Body::from_config(&config.body)
        .unwrap()
        .with_relief(&config.body, &config.simulator.render);
    let markers = marker_bitmaps(config.body.marker_dictionary, body.pads.len()).unwrap();
    let renderer = scene::renderer(&config, &body, markers).unwrap();
    let rig = Rig::from_config(&config.stage.geometry);
    let camera = Camera::from_config(&config.camera);
    (config, body, renderer, rig, camera)
}

/// The provenance of a map built here from `frames` rendered frames of `config`'s body.
fn rendered(config: &Config, frames: u32) -> Provenance {
    Provenance {
        run: "test".into(),
        frames: "rendered".into(),
        config_yaml: String::new(),
        built: String::new(),
        testbed_version: String::new(),
        frames_used: frames,
        frames_skipped: 0,
        semi_axes_m: config.body.semi_axes_m,
        surface_seed: Some(config.simulator.render.surface_seed),
    }
}

#[test]
fn tracks_land_on_their_landmarks_at_every_range() {
    let (config, body, mut renderer, rig, camera) = setup();
    let (w, h) = (renderer.width(), renderer.height());
    let mut px = vec![0u8; w * h];
    let ranges = [0.6, 0.4, 0.25];

    let mut builder = MapBuilder::new(&config.natural, body.clone(), camera.clone()).unwrap();
    let mut survey = Vec::new();
    for (st, d) in ranges.iter().enumerate() {
        for f in 0..2 {
            let sc = scene::scene(
                &config,
                rig.rail_for_standoff(*d),
                0.0,
                &config.run.first_light(),
                7 + f,
                0,
            );
            renderer.render(&sc, &mut px).unwrap();
            builder
                .add_frame(
                    &borrow_mono8(&px, w, h).unwrap(),
                    &sc.pose,
                    &PoseCov::default(),
                    Some(&sc.pose),
                    st as u32,
                    None,
                )
                .unwrap();
            survey.push(px.clone());
        }
    }
    // With each landmark's patches, read from the survey's frames again.
    let landmarks = builder.finish_with_patches(|k| Ok::<_, ()>(survey[k as usize].clone()));
    let map = NaturalMap { provenance: rendered(&config, 6), landmarks: landmarks.unwrap() };
    assert!(map.landmarks.iter().all(|l| !l.patches.is_empty() && l.patches.len() <= 3));
    assert!(map.landmarks.len() > 300, "{} landmarks", map.landmarks.len());
    let positions = map.landmark_map();

    let mut tracker = NaturalTracker::new(&config, &map).unwrap();
    let mut prev: Option<Vec<u8>> = None;
    for d in ranges {
        for f in 0..2 {
            let sc = scene::scene(
                &config,
                rig.rail_for_standoff(d),
                0.0,
                &config.run.first_light(),
                99 + f,
                1,
            );
            renderer.render(&sc, &mut px).unwrap();
            let image = borrow_mono8(&px, w, h).unwrap();
            // The first frame at a range: the stage moved, no KLT and no prior (whole map +
            // PnP). The second: KLT from the first, the true pose as a tight prior.
            let prior = Prior { pose: sc.pose, cov: Mekf::initial_covariance(5e-4, 1e-2, 5e-4) };
            let prev_image =
                prev.as_ref().filter(|_| f == 1).map(|p| borrow_mono8(p, w, h).unwrap());
            let report = tracker
                .process(prev_image.is_some(), &image, (f == 1).then_some(&prior), None)
                .unwrap();
            assert_eq!(report.global, f == 0);
            let residuals: Vec<f64> = tracker
                .tracks()
                .iter()
                .filter_map(|t| {
                    camera
                        .project(&sc.pose.to_camera(&positions.get(t.id)?.position))
                        .map(|p| (t.pixel - p).norm_squared())
                })
                .collect();
            let rms = (residuals.iter().sum::<f64>() / residuals.len() as f64 / 2.0).sqrt();
            let wrong = tracker.truth_mismatches(&sc.pose);
            let n = tracker.tracks().len();
            eprintln!(
                "{d} m, frame {f}: {n} tracks, RMS {rms:.3} px at the true pose, {wrong} wrong"
            );
            assert!(n >= 150, "{d} m: {n} tracks");
            // Each landmark where its patch aligns (`natural.direct`), from a prior the true
            // pose or (a range's first frame) a PnP on the keypoints: with keypoints, 0.49 px
            // RMS at 0.6 m on the bare ellipsoid and 0.71 to 1.72 px with the relief (a rim's
            // or a shadow's edge is no fixed point of the surface: where ORB puts it moves with
            // the viewpoint and the scale it is seen at).
            assert!(rms < 0.1, "{d} m: tracks {rms:.3} px RMS from their landmarks");
            assert!(
                report.unrefined < n as u32 / 4,
                "{d} m: {} of {} associated did not align",
                report.unrefined,
                n as u32 + report.unrefined
            );
            assert!(
                (wrong as f64) < 0.02 * n as f64,
                "{d} m: {wrong} of {n} tracks on another feature"
            );
            drop(prev_image);
            prev = Some(px.clone());
        }
    }
}

/// A survey under two lights keeps two sets of landmarks, each exactly what a survey under
/// that light alone builds, and a frame under one light, far from the other, is tracked
/// against its landmarks alone.
#[test]
fn a_survey_keeps_its_lights_apart_and_a_frame_uses_its_own() {
    let (config, body, mut renderer, rig, camera) = setup();
    let (w, h) = (renderer.width(), renderer.height());
    let mut px = vec![0u8; w * h];
    let light = |arm: f64, el: f64| Light {
        level: config.run.first_light().level,
        arm_rad: arm.to_radians(),
        elevation_rad: el.to_radians(),
    };
    let settings = [(20.0, 12.0), (80.0, 30.0)];
    let lights = settings.map(|(a, e)| light(a, e));
    let at = |l: &Light| rig.light_position_body(l, config.light.distance_m, 0.0);

    let mut apart = MapBuilder::new(&config.natural, body.clone(), camera.clone()).unwrap();
    let mut alone = MapBuilder::new(&config.natural, body.clone(), camera.clone()).unwrap();
    for (l, setting) in lights.iter().zip(settings) {
        for (st, d) in [0.5, 0.35].iter().enumerate() {
            for f in 0..2 {
                let sc = scene::scene(&config, rig.rail_for_standoff(*d), 0.0, l, 7 + f, 0);
                renderer.render(&sc, &mut px).unwrap();
                let image = borrow_mono8(&px, w, h).unwrap();
                let st = st as u32;
                let light = Some((setting, &at(l)));
                apart
                    .add_frame(&image, &sc.pose, &PoseCov::default(), Some(&sc.pose), st, light)
                    .unwrap();
                if l == &lights[1] {
                    alone
                        .add_frame(&image, &sc.pose, &PoseCov::default(), Some(&sc.pose), st, None)
                        .unwrap();
                }
            }
        }
    }
    let map = NaturalMap { provenance: rendered(&config, 8), landmarks: apart.finish() };
    let alone = alone.finish();
    let by = ByLight::new(&map);
    assert_eq!(by.settings().map(|(s, _)| s).collect::<Vec<_>>(), settings);
    let sizes: Vec<usize> = by.settings().map(|(_, m)| m.len()).collect();
    eprintln!("kept apart: {sizes:?} landmarks");
    assert!(sizes.iter().all(|&n| n > 100), "{sizes:?}");
    assert_eq!(sizes.iter().sum::<usize>(), map.landmarks.len());
    // Each landmark's light is where its setting put the panel (one turntable angle here).
    for l in &map.landmarks {
        let s = l.survey_light.unwrap();
        let k = settings.iter().position(|x| *x == (s.arm_deg, s.elevation_deg)).unwrap();
        let d = at(&lights[k]).normalize();
        assert!((Vector3::from(s.direction) - d).norm() < 1e-9);
    }
    // The second light's landmarks are the survey of that light alone, point for point.
    let second: Vec<_> = map
        .landmarks
        .iter()
        .filter(|l| l.survey_light.is_some_and(|s| s.arm_deg == 80.0))
        .collect();
    assert_eq!(second.len(), alone.len());
    for (a, b) in second.iter().zip(&alone) {
        assert_eq!((a.position, a.descriptor), (b.position, b.descriptor));
    }

    // A frame under the first light, with a prior: every track is one of its landmarks.
    let in_view = testbed_scene::lighting::InView::new(&config, body.clone());
    let mut tracker = NaturalTracker::new(&config, &map).unwrap();
    // The two lights are farther apart than the reach: the first light's landmarks alone.
    let first = by.for_light(Some(&lights[0]));
    assert_eq!(first.len(), 1);
    let first = first[0];
    let sc = scene::scene(&config, rig.rail_for_standoff(0.4), 0.0, &lights[0], 99, 1);
    renderer.render(&sc, &mut px).unwrap();
    let image = borrow_mono8(&px, w, h).unwrap();
    let prior = Prior { pose: sc.pose, cov: Mekf::initial_covariance(5e-4, 1e-2, 5e-4) };
    let shadows = in_view.shadows(&lights[0], 0.0);
    assert_eq!(tracker.landmarks(shadows.as_ref()), vec![first]);
    let report = tracker.process(false, &image, Some(&prior), shadows.as_ref()).unwrap();
    let n = tracker.tracks().len();
    assert!(n >= 50, "{n} tracks");
    assert!(tracker.tracks().iter().all(|t| first.get(t.id).is_some()));
    assert!(report.predicted as usize + report.not_predicted as usize == first.len());
}
