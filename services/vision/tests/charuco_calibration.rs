//! Camera calibration end to end on rendered views: a ChArUco board drawn by OpenCV, rendered
//! through the configured camera (distortion included) from 20 poses that cover the image,
//! detected, and calibrated. The known camera must come back.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use testbed_config::Config;
use testbed_scene::camera::Camera;
use testbed_sim::board::{calibration_poses, BoardRenderer, BoardTexture};
use testbed_vision::charuco::Charuco;
use testbed_vision::frame::borrow_mono8;

#[test]
fn rendered_views_give_back_the_camera() {
    let config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    let camera = Camera::from_config(&config.camera);
    let mut charuco = Charuco::new(&config.calibration.board).unwrap();
    let px_per_square = 400;
    let (texels, tw, th) = charuco.image(px_per_square).unwrap();
    let texture = BoardTexture {
        texels: &texels,
        width: tw,
        height: th,
        texel_m: config.calibration.board.square_m / px_per_square as f64,
    };
    let renderer = BoardRenderer::new(&camera, 2);
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut img = vec![0u8; w * h];
    let mut views = Vec::new();
    for pose in calibration_poses(&config) {
        renderer.render(&texture, &pose, 30, &mut img);
        let v = charuco.detect(&borrow_mono8(&img, w, h).unwrap()).unwrap();
        if v.ids.len() >= config.calibration.min_corners as usize {
            views.push(v);
        }
    }
    assert!(views.len() >= config.calibration.min_views as usize, "{} usable views", views.len());
    let k = charuco.calibrate(&views, camera.width, camera.height).unwrap();
    println!(
        "fx {:.2} fy {:.2} cx {:.2} cy {:.2} dist {:?} rms {:.3} px over {} views",
        k.fx,
        k.fy,
        k.cx,
        k.cy,
        k.dist,
        k.rms_px,
        views.len()
    );
    assert!((k.fx / camera.fx - 1.0).abs() < 0.005, "fx {} against {}", k.fx, camera.fx);
    assert!((k.fy / camera.fy - 1.0).abs() < 0.005, "fy {} against {}", k.fy, camera.fy);
    assert!(k.rms_px < 0.5, "reprojection RMS {} px", k.rms_px);
}
