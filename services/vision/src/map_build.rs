//! Building the natural map from frames with good poses (a fiducial run): ORB keypoints cast
//! from each frame's estimated pose onto the known ellipsoid, merged across frames and
//! stations by surface proximity and descriptor distance, never across light arm settings: a
//! relief feature's apparent centroid moves with the light, so each surveyed setting keeps
//! its own landmarks. On the simulator the same keypoints are cast from the true
//! pose as well, so every landmark carries its own truth error.

use std::collections::{HashMap, HashSet};

use nalgebra::Vector3;
use opencv::core::ToInputArray;

use testbed_config::NaturalConfig;
use testbed_estimator::association::{cast, Cast, Feature};
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::geometry::Pose;
use testbed_scene::natural_map::{
    hamming, Descriptor, NaturalLandmark, Patch, PoseCov, SurveyLight, PATCH_PX,
};

use crate::natural::OrbDetector;
use crate::patch::{sample_patch, Gray};
use crate::VisionError;

struct Obs {
    point: Vector3<f64>,
    /// The ray it was cast along (body frame): camera centre and unit direction.
    origin: Vector3<f64>,
    dir: Vector3<f64>,
    truth: Option<Vector3<f64>>,
    descriptor: Descriptor,
    frame: u32,
    station: u32,
    /// Index into `MapBuilder::settings`, and the unit direction toward the panel (body frame).
    light: Option<(usize, Vector3<f64>)>,
}

/// What happened to the keypoints of the frames added.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CastCounts {
    pub keypoints: u64,
    pub surface: u64,
    pub marker: u64,
    pub oblique: u64,
    pub miss: u64,
}

pub struct MapBuilder {
    config: NaturalConfig,
    body: Body,
    /// The body the truth is cast onto: the model body unless a test says otherwise.
    truth_body: Body,
    camera: Camera,
    orb: OrbDetector,
    features: Vec<Feature>,
    obs: Vec<Obs>,
    /// The surveyed light arm settings (arm, elevation; deg), in the order first seen.
    settings: Vec<(f64, f64)>,
    frames: u32,
    /// Each added frame's estimated pose, its covariance, its station and where it put the
    /// LED panel (body frame), by frame index.
    poses: Vec<(Pose, PoseCov, u32, Option<Vector3<f64>>)>,
    pub counts: CastCounts,
}

impl MapBuilder {
    pub fn new(config: &NaturalConfig, body: Body, camera: Camera) -> Result<Self, VisionError> {
        Ok(MapBuilder {
            config: config.clone(),
            orb: OrbDetector::new(config)?,
            truth_body: body.clone(),
            body,
            camera,
            features: Vec::new(),
            obs: Vec::new(),
            settings: Vec::new(),
            frames: 0,
            poses: Vec::new(),
            counts: CastCounts::default(),
        })
    }

    /// Cast the truth onto `body` instead of the model (a simulated print that differs from
    /// the ellipsoid the map is built on).
    pub fn with_truth_body(mut self, body: Body) -> Self {
        self.truth_body = body;
        self
    }

    /// Detect on one frame and cast its keypoints from `estimate` (and `truth`, where exact).
    /// `light`, where the run recorded it: the arm's setting (arm, elevation; deg, as run.csv
    /// records it) and where it put the LED panel in the body frame. `cov`: the estimate's
    /// covariance, which the patches keep (zero for an exact pose).
    #[allow(clippy::too_many_arguments)]
    pub fn add_frame(
        &mut self,
        image: &impl ToInputArray,
        estimate: &Pose,
        cov: &PoseCov,
        truth: Option<&Pose>,
        station: u32,
        light: Option<((f64, f64), &Vector3<f64>)>,
    ) -> Result<(), VisionError> {
        let light = light.map(|(setting, at)| (self.setting_index(setting), at.normalize()));
        self.orb.detect(image, None, &mut self.features)?;
        let (margin, max_inc) =
            (self.config.marker_margin_m, self.config.max_incidence_deg.to_radians());
        for f in &self.features {
            self.counts.keypoints += 1;
            match cast(&self.camera, &self.body, estimate, &f.pixel, margin, max_inc) {
                Cast::Surface(point, _) => {
                    self.counts.surface += 1;
                    // Cast from the truth with no margin or incidence limit: where this very
                    // keypoint really is on the body.
                    let truth = truth.and_then(|t| {
                        match cast(
                            &self.camera,
                            &self.truth_body,
                            t,
                            &f.pixel,
                            0.0,
                            std::f64::consts::FRAC_PI_2,
                        ) {
                            Cast::Surface(x, _) => Some(x),
                            _ => None,
                        }
                    });
                    let dir = (point - estimate.p).normalize();
                    self.obs.push(Obs {
                        point,
                        origin: estimate.p,
                        dir,
                        truth,
                        descriptor: f.descriptor,
                        frame: self.frames,
                        station,
                        light,
                    });
                }
                Cast::Marker => self.counts.marker += 1,
                Cast::Oblique => self.counts.oblique += 1,
                Cast::Miss => self.counts.miss += 1,
            }
        }
        self.frames += 1;
        self.poses.push((*estimate, *cov, station, light.map(|(_, at)| at)));
        Ok(())
    }

    fn setting_index(&mut self, setting: (f64, f64)) -> usize {
        match self.settings.iter().position(|s| *s == setting) {
            Some(i) => i,
            None => {
                self.settings.push(setting);
                self.settings.len() - 1
            }
        }
    }

    /// Merge the observations into landmarks. Greedy clustering on a grid of `merge_radius`
    /// cells: an observation joins the nearest cluster of its arm setting within the radius whose
    /// first descriptor is within `max_hamming`, or starts one. Kept: clusters seen in at least
    /// `min_observations` frames of `min_stations` stations, at the mean of their points
    /// pulled back onto the ellipsoid (or triangulated, with `triangulate`), with the medoid
    /// descriptor.
    pub fn finish(self) -> Vec<NaturalLandmark> {
        self.clusters().into_iter().map(|(l, _)| l).collect()
    }

    /// [`MapBuilder::finish`], and each landmark's patches: per station that saw it, the mean
    /// of the `PATCH_PX`-square samples centred on its projection in every frame there that
    /// observed it (averaging the station's frames takes the image noise out of the template,
    /// which every later alignment would share), each sampled from the station's last frame's
    /// estimate (the most converged), whose pose and covariance the patch keeps: all of a
    /// station's patches name one survey view.
    /// `image_of(k)` gives the k-th added frame's pixels again (row-major, the camera's size):
    /// the frames are read a second time rather than held.
    pub fn finish_with_patches<E>(
        self,
        mut image_of: impl FnMut(u32) -> Result<Vec<u8>, E>,
    ) -> Result<Vec<NaturalLandmark>, E> {
        let kept = self.clusters();
        // Per landmark and station: the frames, the sum of their samples, and the station's
        // first frame (whose pose the patch keeps).
        struct Slot {
            sum: Vec<f64>,
            frames: u32,
            station: u32,
        }
        let mut last_of_station: HashMap<u32, usize> = HashMap::new();
        for (k, (_, _, station, _)) in self.poses.iter().enumerate() {
            last_of_station.insert(*station, k);
        }
        let mut slots: Vec<Vec<Slot>> = Vec::with_capacity(kept.len());
        let mut by_frame: HashMap<u32, Vec<(usize, usize)>> = HashMap::new();
        for (li, (_, members)) in kept.iter().enumerate() {
            let mut stations: Vec<(u32, Vec<u32>)> = Vec::new();
            for &i in members {
                let o = &self.obs[i];
                match stations.iter_mut().find(|(s, _)| *s == o.station) {
                    Some((_, frames)) if !frames.contains(&o.frame) => frames.push(o.frame),
                    Some(_) => {}
                    None => stations.push((o.station, vec![o.frame])),
                }
            }
            let mut of_landmark = Vec::new();
            for (si, (station, frames)) in stations.iter().enumerate() {
                for &f in frames {
                    by_frame.entry(f).or_default().push((li, si));
                }
                let sum = vec![0.0; PATCH_PX * PATCH_PX];
                of_landmark.push(Slot { sum, frames: 0, station: *station });
            }
            slots.push(of_landmark);
        }
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let mut frames: Vec<u32> = by_frame.keys().copied().collect();
        frames.sort_unstable();
        for f in frames {
            let pixels = image_of(f)?;
            let image = Gray { pixels: &pixels, width: w, height: h, stride: w };
            for &(li, si) in &by_frame[&f] {
                // Sampled where the station's reference pose projects it: the stage is at rest
                // through a station's frames, so the landmark is at the same pixel in each,
                // and an earlier, less converged estimate would blur the patch off its centre.
                let pose = &self.poses[last_of_station[&slots[li][si].station]].0;
                let x = Vector3::from(kept[li].0.position);
                let Some(at) = self.camera.project(&pose.to_camera(&x)) else { continue };
                if let Some(samples) = sample_patch(&image, &at) {
                    let slot = &mut slots[li][si];
                    slot.sum.iter_mut().zip(samples).for_each(|(s, v)| *s += v);
                    slot.frames += 1;
                }
            }
        }
        Ok(kept
            .into_iter()
            .zip(slots)
            .map(|((mut l, _), slots)| {
                l.patches = slots
                    .into_iter()
                    .filter(|s| s.frames > 0)
                    .map(|s| {
                        let n = s.frames as f64;
                        let pixels = s.sum.iter().map(|v| (v / n).round() as u8).collect();
                        let (pose, cov, _, light) = &self.poses[last_of_station[&s.station]];
                        Patch::new(pose, cov, light.as_ref(), pixels)
                    })
                    .collect();
                l
            })
            .collect())
    }

    /// The kept clusters as landmarks (no patches yet), each with its observations.
    fn clusters(&self) -> Vec<(NaturalLandmark, Vec<usize>)> {
        let mb = &self.config.map_build;
        let r = mb.merge_radius_m;
        let cell = |x: &Vector3<f64>| {
            ((x.x / r).floor() as i64, (x.y / r).floor() as i64, (x.z / r).floor() as i64)
        };
        struct Cluster {
            sum: Vector3<f64>,
            members: Vec<usize>,
        }
        let mut clusters: Vec<Cluster> = Vec::new();
        let mut grid: HashMap<(i64, i64, i64), Vec<usize>> = HashMap::new();
        for (i, o) in self.obs.iter().enumerate() {
            let (cx, cy, cz) = cell(&o.point);
            let mut best: Option<(usize, f64)> = None;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        for &c in grid.get(&(cx + dx, cy + dy, cz + dz)).into_iter().flatten() {
                            let k = &clusters[c];
                            let d = (k.sum / k.members.len() as f64 - o.point).norm();
                            let setting = |o: &Obs| o.light.map(|(i, _)| i);
                            if setting(&self.obs[k.members[0]]) == setting(o)
                                && d <= r
                                && hamming(&self.obs[k.members[0]].descriptor, &o.descriptor)
                                    <= mb.max_hamming
                                && best.is_none_or(|(_, bd)| d < bd)
                            {
                                best = Some((c, d));
                            }
                        }
                    }
                }
            }
            match best {
                Some((c, _)) => {
                    clusters[c].sum += o.point;
                    clusters[c].members.push(i);
                }
                None => {
                    grid.entry((cx, cy, cz)).or_default().push(clusters.len());
                    clusters.push(Cluster { sum: o.point, members: vec![i] });
                }
            }
        }
        let body = &self.body;
        clusters
            .iter()
            .filter_map(|k| {
                let frames: HashSet<u32> = k.members.iter().map(|&i| self.obs[i].frame).collect();
                let stations: HashSet<u32> =
                    k.members.iter().map(|&i| self.obs[i].station).collect();
                if (frames.len() as u32) < mb.min_observations
                    || (stations.len() as u32) < mb.min_stations
                {
                    return None;
                }
                let n = k.members.len() as f64;
                let on_surface = body.point_toward(&(k.sum / n));
                let (position, triangulated) = match mb
                    .triangulate
                    .then(|| self.triangulate(&k.members, &on_surface))
                    .flatten()
                {
                    Some(x) => (x, true),
                    None => (on_surface, false),
                };
                let scatter = (k
                    .members
                    .iter()
                    .map(|&i| (self.obs[i].point - position).norm_squared())
                    .sum::<f64>()
                    / n)
                    .sqrt();
                let medoid = k
                    .members
                    .iter()
                    .min_by_key(|&&a| {
                        k.members
                            .iter()
                            .map(|&b| hamming(&self.obs[a].descriptor, &self.obs[b].descriptor))
                            .sum::<u32>()
                    })
                    .map(|&i| self.obs[i].descriptor)?;
                let truths: Vec<Vector3<f64>> =
                    k.members.iter().filter_map(|&i| self.obs[i].truth).collect();
                let truth_error_m = if truths.len() == k.members.len() {
                    (truths.iter().sum::<Vector3<f64>>() / n - position).norm()
                } else {
                    f64::NAN
                };
                let normal = body.normal(&on_surface);
                let landmark = NaturalLandmark {
                    position: position.into(),
                    normal: normal.into(),
                    triangulated,
                    surface_offset_m: (position - on_surface).dot(&normal),
                    descriptor: medoid,
                    observations: frames.len() as u32,
                    stations: stations.len() as u32,
                    scatter_m: scatter,
                    truth_error_m,
                    survey_light: self.survey_light(&k.members),
                    patches: Vec::new(),
                };
                Some((landmark, k.members.clone()))
            })
            .collect()
    }

    /// The light a cluster (all of one setting) was seen under: its setting, and the mean
    /// direction toward the panel over its observations.
    fn survey_light(&self, members: &[usize]) -> Option<SurveyLight> {
        let (setting, _) = self.obs.get(*members.first()?)?.light?;
        let sum: Vector3<f64> =
            members.iter().filter_map(|&i| self.obs[i].light).map(|(_, d)| d).sum();
        let (arm_deg, elevation_deg) = self.settings[setting];
        Some(SurveyLight { arm_deg, elevation_deg, direction: sum.normalize().into() })
    }

    /// Multi-view refinement of one landmark: the point nearest, in the least-squares sense,
    /// to all its rays, each weighted by its angular noise at its range, with the ellipsoid
    /// as a prior along the normal (`surface_sigma_m`: how far the print may differ from the
    /// model). Minimizes `sum |(I - d d^T)(x - c)|^2 / (sigma_ang t)^2 + (n.(x - s))^2 / sigma_s^2`,
    /// a 3 x 3 linear system. `None` below `min_parallax_deg` between the rays: the rail's
    /// radial moves alone give almost none, and then the ellipsoid is the better estimate.
    fn triangulate(&self, members: &[usize], surface: &Vector3<f64>) -> Option<Vector3<f64>> {
        let mb = &self.config.map_build;
        let dirs: Vec<Vector3<f64>> = members.iter().map(|&i| self.obs[i].dir).collect();
        let parallax = dirs
            .iter()
            .flat_map(|a| dirs.iter().map(move |b| a.dot(b).clamp(-1.0, 1.0).acos()))
            .fold(0.0, f64::max);
        if parallax < mb.min_parallax_deg.to_radians() {
            return None;
        }
        let sigma_ang = self.config.sigma_px / self.camera.fx;
        let normal = self.body.normal(surface);
        let ws = 1.0 / (mb.surface_sigma_m * mb.surface_sigma_m);
        let mut a = normal * normal.transpose() * ws;
        let mut b = a * surface;
        for &i in members {
            let o = &self.obs[i];
            let p = nalgebra::Matrix3::identity() - o.dir * o.dir.transpose();
            let t = (o.point - o.origin).norm();
            let w = 1.0 / (sigma_ang * t).powi(2);
            a += p * w;
            b += p * o.origin * w;
        }
        a.cholesky().map(|c| c.solve(&b))
    }
}
