//! Direct landmark simulator: visible landmarks projected through the camera model with
//! Gaussian pixel noise, uniform dropout and an optional fraction of mis-associations.
//!
//! It predicts nothing about detection (no distortion error, no blur, a uniform dropout); its
//! results are a lower bound on error, which is what the rendered pipeline is for.

use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use testbed_config::SimulatorConfig;
use testbed_scene::camera::Camera;
use testbed_scene::ellipsoid::Ellipsoid;
use testbed_scene::geometry::Pose;
use testbed_scene::landmarks::{visibility, LandmarkMap, Visibility};

/// One simulated detection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimObservation {
    /// The id the detector reports.
    pub id: u32,
    pub pixel: Vector2<f64>,
    /// The landmark the pixel really came from (differs from `id` when mis-associated).
    pub true_id: u32,
}

pub struct DirectSimulator {
    camera: Camera,
    ellipsoid: Ellipsoid,
    map: LandmarkMap,
    noise: Normal<f64>,
    dropout: f64,
    outlier_fraction: f64,
    oblique_noise: bool,
    max_incidence_rad: f64,
    edge_margin_px: f64,
    rng: ChaCha8Rng,
    visible: Vec<(u32, Vector2<f64>)>,
}

impl DirectSimulator {
    pub fn new(
        camera: Camera,
        ellipsoid: Ellipsoid,
        map: LandmarkMap,
        c: &SimulatorConfig,
        seed: u64,
    ) -> Result<Self, rand_distr::NormalError> {
        Ok(DirectSimulator {
            camera,
            ellipsoid,
            map,
            noise: Normal::new(0.0, c.pixel_noise_px)?,
            dropout: c.dropout,
            outlier_fraction: c.outlier_fraction,
            oblique_noise: c.oblique_noise,
            max_incidence_rad: c.max_incidence_deg.to_radians(),
            edge_margin_px: c.edge_margin_px,
            rng: ChaCha8Rng::seed_from_u64(seed),
            visible: Vec::new(),
        })
    }

    pub fn map(&self) -> &LandmarkMap {
        &self.map
    }

    /// Simulate one frame from the true pose into `out` (cleared first).
    pub fn observe(&mut self, truth: &Pose, out: &mut Vec<SimObservation>) {
        out.clear();
        self.visible.clear();
        for l in self.map.iter() {
            if let (Visibility::Visible, Some(pixel)) = visibility(
                &self.camera,
                &self.ellipsoid,
                truth,
                l,
                self.max_incidence_rad,
                self.edge_margin_px,
            ) {
                self.visible.push((l.id, pixel));
            }
        }
        for k in 0..self.visible.len() {
            if self.rng.random::<f64>() < self.dropout {
                continue;
            }
            let (id, _) = self.visible[k];
            // A mis-association reports this id at another visible landmark's pixel: the
            // detector found a real feature and gave it the wrong name.
            let source =
                if self.visible.len() > 1 && self.rng.random::<f64>() < self.outlier_fraction {
                    let mut j = self.rng.random_range(0..self.visible.len() - 1);
                    if j >= k {
                        j += 1;
                    }
                    j
                } else {
                    k
                };
            let (true_id, pixel) = self.visible[source];
            let scale = match (self.oblique_noise, self.map.get(true_id)) {
                (true, Some(l)) => {
                    testbed_scene::landmarks::oblique_scale(&l.position, &l.normal, &truth.p)
                }
                _ => 1.0,
            };
            let noisy = pixel
                + scale
                    * Vector2::new(
                        self.noise.sample(&mut self.rng),
                        self.noise.sample(&mut self.rng),
                    );
            out.push(SimObservation { id, pixel: noisy, true_id });
        }
    }
}
