use std::path::Path;
use testbed_core::{body::Body, landmarks::LandmarkMap, Config};

#[test]
fn shipped_config_is_valid_and_builds_140_landmarks() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml");
    let config = Config::load(&path).unwrap_or_else(|e| panic!("{e}"));
    let body = Body::from_config(&config.body).unwrap();
    assert_eq!(body.pads.len(), 35);
    assert_eq!(LandmarkMap::from_body(&body).len(), 140);
}
