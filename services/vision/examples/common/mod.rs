//! What the corner probes share: a config's body rendered as built (the camera's true pose
//! exact) and its fiducial corners detected over frames at rest.

// Each probe compiles this module as its own and uses part of it.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::Vector2;
use testbed_config::Config;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::geometry::Pose;
use testbed_scene::landmarks::LandmarkMap;
use testbed_scene::rig::Rig;
use testbed_sim::render::Renderer;
use testbed_sim::scene;
use testbed_vision::aruco::ArucoDetector;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::markers::marker_bitmaps;

/// The shipped config.yaml.
pub fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")
}

/// The config of `--config FILE` (else the shipped one) and the other arguments, as numbers.
pub fn config_and_numbers() -> (Config, Vec<f64>) {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let path = match args.iter().position(|a| a == "--config") {
        Some(i) => PathBuf::from(args.drain(i..i + 2).nth(1).expect("--config FILE")),
        None => shipped(),
    };
    let numbers = args.iter().map(|a| a.parse().expect("numbers")).collect();
    (Config::load(&path).unwrap(), numbers)
}

pub struct Probe {
    pub config: Config,
    pub body: Body,
    pub map: LandmarkMap,
    pub camera: Camera,
    /// The rig as believed (`stage.geometry`): where the stations are.
    pub rig: Rig,
    renderer: Renderer,
    detector: ArucoDetector,
    px: Vec<u8>,
}

/// One view's frames at rest.
pub struct AtRest {
    /// Every detected corner's positions over the frames, by landmark id.
    pub corners: BTreeMap<u32, Vec<Vector2<f64>>>,
    /// The camera's true pose.
    pub pose: Pose,
    /// Markers left out over the frames, their edges unrefined.
    pub unrefined: u32,
}

impl Probe {
    pub fn new(config: Config) -> Probe {
        let body = Body::from_config(&config.body).expect("the body");
        let markers = marker_bitmaps(config.body.marker_dictionary, body.pads.len()).unwrap();
        let renderer = scene::renderer(&config, &body, markers).unwrap();
        let detector = ArucoDetector::new(config.body.marker_dictionary, &config.detector).unwrap();
        let px = vec![0u8; renderer.width() * renderer.height()];
        Probe {
            map: LandmarkMap::from_body(&body),
            camera: Camera::from_config(&config.camera),
            rig: Rig::from_config(&config.stage.geometry),
            body,
            config,
            renderer,
            detector,
            px,
        }
    }

    /// `frames` frames at rest at rail position `rail_m` and turntable angle `turntable_rad`
    /// under the sweep's first light (render seed 1).
    pub fn at_rest(&mut self, rail_m: f64, turntable_rad: f64, frames: u64) -> AtRest {
        let mut corners: BTreeMap<u32, Vec<Vector2<f64>>> = BTreeMap::new();
        let (mut pose, mut unrefined) = (None, 0);
        let light = self.config.run.first_light();
        for frame in 0..frames {
            let sc = scene::scene(&self.config, rail_m, turntable_rad, &light, 1, frame);
            self.renderer.render(&sc, &mut self.px).unwrap();
            let mut found = Vec::new();
            let (w, h) = (self.renderer.width(), self.renderer.height());
            self.detector.detect(&borrow_mono8(&self.px, w, h).unwrap(), &mut found).unwrap();
            unrefined += self.detector.unrefined();
            for d in found.iter().filter(|d| (d.id as usize) < self.body.pads.len()) {
                for (k, c) in d.corners.iter().enumerate() {
                    corners.entry(d.id * 4 + k as u32).or_default().push(*c);
                }
            }
            pose = Some(sc.pose);
        }
        AtRest { corners, pose: pose.expect("at least one frame"), unrefined }
    }
}
