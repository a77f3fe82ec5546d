//! Building the renderer and its per-frame scene from config and a stage state: the glue
//! every caller of the renderer needs (the `render` tool, the capture daemon, tests).

use nalgebra::Vector3;
use testbed_config::Config;
use testbed_config::Light;
use testbed_scene::body::{Body, MarkerBitmap};
use testbed_scene::camera::Camera;
use testbed_scene::rig::Rig;

use crate::render::{RenderError, Renderer, Scene};

/// Where the light-arm post stands when it is in view: beside the body, behind it as seen
/// from the rail (rig frame, m).
const POST_RIG: [f64; 3] = [-0.12, 0.09, 0.0];

pub fn renderer(
    config: &Config,
    body: &Body,
    markers: Vec<MarkerBitmap>,
) -> Result<Renderer, RenderError> {
    Renderer::new(
        &Camera::from_config(&config.camera),
        body,
        &config.body,
        markers,
        &config.simulator.render,
        config.light.distance_m,
    )
}

/// The scene at a stage state and light setting: the camera pose, light and post in the
/// body frame.
pub fn scene(
    config: &Config,
    rail_m: f64,
    turntable_rad: f64,
    light: &Light,
    seed: u64,
    frame: u64,
) -> Scene {
    // Where the camera really is: the rig as built, not as believed.
    let rig = Rig::from_config(&config.true_geometry());
    let post = rig.rig_to_body(&Vector3::from(POST_RIG), turntable_rad);
    Scene {
        pose: rig.camera_pose(rail_m, turntable_rad),
        light_body: rig.light_position_body(light, config.light.distance_m, turntable_rad),
        light_level: light.level,
        post_body: post,
        seed,
        frame,
    }
}
