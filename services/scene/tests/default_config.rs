// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]
use std::path::Path;
use testbed_config::Config;
use testbed_scene::{body::Body, landmarks::LandmarkMap};

#[test]
fn shipped_config_is_valid_and_builds_140_landmarks() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml");
    let config = Config::load(&path).unwrap_or_else(|e| panic!("{e}"));
    let body = Body::from_config(&config.body).unwrap();
    assert_eq!(body.pads.len(), 35);
    assert_eq!(LandmarkMap::from_body(&body).len(), 140);
}

#[test]
fn committed_landmark_map_matches_the_body_in_config() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let config = Config::load(&root.join("config.yaml")).unwrap();
    let derived = LandmarkMap::from_body(&Body::from_config(&config.body).unwrap());
    let committed = LandmarkMap::read_csv(&root.join("data/landmark_map.csv")).unwrap();
    assert_eq!(
        derived.len(),
        committed.len(),
        "regenerate with `testbed landmarks --out data/landmark_map.csv`"
    );
    for (a, b) in derived.iter().zip(committed.iter()) {
        assert_eq!(a.id, b.id);
        assert!(
            (a.position - b.position).norm() < 1e-12,
            "landmark {} moved: regenerate data/landmark_map.csv",
            a.id
        );
    }
}
