//! Prior-guided fiducial detection on rendered frames: a frame tracked from a good prior finds
//! every marker a whole-frame search finds, with corners as close to the truth, and a prior
//! that is wrong or too wide makes the detector search the whole frame instead of trusting it.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use nalgebra::Vector3;
use testbed_config::Config;
use testbed_estimator::mekf::Mekf;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::geometry::Pose;
use testbed_scene::landmarks::LandmarkMap;
use testbed_scene::rig::Rig;
use testbed_sim::render::Renderer;
use testbed_sim::scene;
use testbed_vision::aruco::DetectedMarker;
use testbed_vision::frame::borrow_mono8;
use testbed_vision::guided::{GuidedDetector, Path as DetectPath, Search};
use testbed_vision::markers::marker_bitmaps;
use testbed_vision::Prior;

struct Setup {
    config: Config,
    body: Body,
    renderer: Renderer,
    camera: Camera,
    map: LandmarkMap,
}

fn setup() -> Setup {
    let config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    let body = Body::from_config(&config.body).unwrap();
    let markers = marker_bitmaps(config.body.marker_dictionary, body.pads.len()).unwrap();
    let renderer = scene::renderer(&config, &body, markers).unwrap();
    Setup {
        camera: Camera::from_config(&config.camera),
        map: LandmarkMap::from_body(&body),
        config,
        body,
        renderer,
    }
}

impl Setup {
    /// A frame at `standoff` and the camera's true pose there.
    fn frame(&mut self, standoff: f64, tt_deg: f64) -> (Vec<u8>, Pose) {
        let rig = Rig::from_config(&self.config.stage.geometry);
        let rail = rig.rail_for_standoff(standoff);
        let light = self.config.run.first_light();
        let sc = scene::scene(&self.config, rail, tt_deg.to_radians(), &light, 7, 0);
        let mut px = vec![0u8; self.renderer.width() * self.renderer.height()];
        self.renderer.render(&sc, &mut px).unwrap();
        (px, sc.pose)
    }

    fn detect(
        &self,
        detector: &mut GuidedDetector,
        px: &[u8],
        prior: Option<&Prior>,
    ) -> (DetectPath, Vec<DetectedMarker>) {
        let mat = borrow_mono8(px, self.renderer.width(), self.renderer.height()).unwrap();
        let mut out = Vec::new();
        let path = detector.detect(&mat, 0, prior, &mut out).unwrap();
        (path, out)
    }
}

/// A prior at `pose` with a 1-sigma of `sigma_m` in position and `sigma_m / 0.4` rad in attitude.
fn prior(pose: Pose, sigma_m: f64) -> Prior {
    Prior { pose, cov: Mekf::initial_covariance(sigma_m, 1e-3, sigma_m / 0.4) }
}

/// The largest corner difference between markers both lists hold, and whether they hold the
/// same markers.
fn compare(a: &[DetectedMarker], b: &[DetectedMarker]) -> (f64, bool) {
    let mut worst = 0.0f64;
    for m in a {
        if let Some(o) = b.iter().find(|o| o.id == m.id) {
            for (p, q) in m.corners.iter().zip(&o.corners) {
                worst = worst.max((p - q).norm());
            }
        }
    }
    (worst, ids(a) == ids(b))
}

fn ids(l: &[DetectedMarker]) -> Vec<u32> {
    let mut v: Vec<u32> = l.iter().map(|m| m.id).collect();
    v.sort_unstable();
    v
}

impl Setup {
    /// RMS against the truth's projection of the corners of `markers` whose id is in `of`.
    fn rms(&self, markers: &[DetectedMarker], of: &[u32], truth: &Pose) -> f64 {
        let (mut sq, mut n) = (0.0, 0);
        for m in markers.iter().filter(|m| of.contains(&m.id)) {
            for (k, c) in m.corners.iter().enumerate() {
                let l = self.map.get(m.id * 4 + k as u32).unwrap();
                sq += (self.camera.observe(truth, &l.position).unwrap().pixel - c).norm_squared();
                n += 1;
            }
        }
        (sq / n as f64).sqrt()
    }
}

#[test]
fn a_frame_tracked_from_a_good_prior_finds_what_a_search_finds_as_accurately() {
    let mut s = setup();
    for (standoff, tt) in [(0.25, 20.0), (0.4, 0.0), (0.55, 40.0)] {
        let (px, truth) = s.frame(standoff, tt);
        let good = prior(truth, 20e-6);
        let mut detector = GuidedDetector::new(&s.config, &s.body).unwrap();
        let (first, searched) = s.detect(&mut detector, &px, Some(&good));
        assert_eq!(first, DetectPath::Searched(Search::NewStation));
        assert!(searched.len() >= 3, "{standoff} m: {} markers", searched.len());
        let (second, tracked) = s.detect(&mut detector, &px, Some(&good));
        assert_eq!(second, DetectPath::Tracked, "{standoff} m");
        let both = ids(&searched);
        assert!(both.iter().all(|id| ids(&tracked).contains(id)), "{standoff} m: a marker lost");
        let (a, b) = (s.rms(&searched, &both, &truth), s.rms(&tracked, &both, &truth));
        assert!(b < 1.1 * a + 0.01, "{standoff} m: tracked corners {b:.4} px RMS, searched {a:.4}");
    }
}

#[test]
fn a_prior_that_is_wrong_or_too_wide_makes_it_search_the_whole_frame() {
    let mut s = setup();
    let (px, truth) = s.frame(0.4, 0.0);
    let mut detector = GuidedDetector::new(&s.config, &s.body).unwrap();
    let good = prior(truth, 20e-6);
    let (_, searched) = s.detect(&mut detector, &px, Some(&good));
    // Confident and 3 mm off (about 7 px here): the markers are not where it says.
    let off = Pose { p: truth.p + Vector3::new(0.0, 0.0, 3e-3), q: truth.q };
    let (path, found) = s.detect(&mut detector, &px, Some(&prior(off, 20e-6)));
    assert!(matches!(path, DetectPath::Searched(Search::Lost(_))), "{path:?}");
    let (worst, same) = compare(&searched, &found);
    assert!(same && worst < 1e-9, "a search after a lost marker is a search");
    // Right, but unsure by millimetres: it does not guide.
    let (path, _) = s.detect(&mut detector, &px, Some(&prior(truth, 2e-3)));
    assert_eq!(path, DetectPath::Searched(Search::PriorTooWide));
    // And without any prior.
    let (path, _) = s.detect(&mut detector, &px, None);
    assert_eq!(path, DetectPath::Searched(Search::NoPrior));
}
