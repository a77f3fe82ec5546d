//! Natural features over borrowed frames: ORB keypoints with descriptors, refined to sub-pixel,
//! and pyramidal Lucas-Kanade (KLT) tracking from one frame to the next with a
//! forward-backward check. Association to the map is pure and lives in
//! `testbed_estimator::association`.

use std::collections::HashMap;

use nalgebra::Vector2;
use opencv::core::{
    KeyPoint, Mat, Point2f, Ptr, Size, TermCriteria, TermCriteria_Type, ToInputArray, Vector,
};
use opencv::features2d::{ORB_ScoreType, ORB};
use opencv::prelude::*;
use opencv::{imgproc, video};

use testbed_config::Config;
use testbed_config::NaturalConfig;
use testbed_estimator::association::{
    cast, global_match, guided_match, predict, Cast, Feature, Prediction,
};
use testbed_estimator::mekf::Mekf;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::geometry::Pose;
use testbed_scene::landmarks::LandmarkMap;
use testbed_scene::lighting::Shadows;
use testbed_scene::map_coverage::{self, Survey};
use testbed_scene::natural_map::{ByLight, Descriptor, NaturalMap, Patch};
use testbed_scene::patch_views;

use crate::patch::{self, Gray, Template};
use crate::{Prior, VisionError};

pub struct OrbDetector {
    orb: Ptr<ORB>,
    scale_factor: f32,
    subpixel_win: i32,
    criteria: TermCriteria,
    keypoints: Vector<KeyPoint>,
    descriptors: Mat,
    points: Vector<Point2f>,
}

impl OrbDetector {
    pub fn new(c: &NaturalConfig) -> Result<Self, VisionError> {
        let o = &c.orb;
        let orb = ORB::create(
            o.features as i32,
            o.scale_factor as f32,
            o.levels as i32,
            o.edge_px as i32,
            0,
            2,
            ORB_ScoreType::HARRIS_SCORE,
            o.edge_px as i32,
            o.fast_threshold as i32,
        )?;
        let criteria = TermCriteria::new(
            TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
            30,
            0.01,
        )?;
        Ok(OrbDetector {
            orb,
            scale_factor: o.scale_factor as f32,
            subpixel_win: o.subpixel_win_px as i32,
            criteria,
            keypoints: Vector::new(),
            descriptors: Mat::default(),
            points: Vector::new(),
        })
    }

    /// Keypoints and descriptors of `image` (Mono8), outside `mask`'s zeros if one is given.
    ///
    /// Sub-pixel positions: ORB reports a keypoint found on pyramid level k at
    /// `x_k * s` (s = scale_factor^k), but the level was resized so that its pixel centres sit
    /// at `(x_k + 0.5) s - 0.5` in the full image: OpenCV's coordinate is `(s - 1) / 2` px up
    /// and left of the truth (1.3 px at level 7). Since one surface feature is found on
    /// different levels at different ranges, the uncorrected offset is a range-dependent bias.
    /// With `subpixel_win_px > 0`, level-0 keypoints are refined further by cornerSubPix (a
    /// coarse-level keypoint is not a corner at full resolution, so it is left alone) and one
    /// the refinement moves beyond its window is dropped. Measured on rendered sweeps
    /// (BENCHMARKS.md), the correction alone gives the most consistent positions.
    pub fn detect(
        &mut self,
        image: &impl ToInputArray,
        mask: Option<&Mat>,
        out: &mut Vec<Feature>,
    ) -> Result<(), VisionError> {
        out.clear();
        let no_mask = Mat::default();
        self.orb.detect_and_compute(
            image,
            mask.unwrap_or(&no_mask),
            &mut self.keypoints,
            &mut self.descriptors,
            false,
        )?;
        if self.keypoints.is_empty() {
            return Ok(());
        }
        let scale = self.scale_factor;
        let corrected = |k: &KeyPoint| {
            let c = 0.5 * (scale.powi(k.octave()) - 1.0);
            Point2f::new(k.pt().x + c, k.pt().y + c)
        };
        self.points.clear();
        for k in self.keypoints.iter() {
            self.points.push(corrected(&k));
        }
        let w = self.subpixel_win;
        if w > 0 {
            imgproc::corner_sub_pix(
                image,
                &mut self.points,
                Size::new(w, w),
                Size::new(-1, -1),
                self.criteria,
            )?;
        }
        // ORB descriptors are 32 bytes, one row per keypoint.
        let rows = self.descriptors.data_bytes()?.chunks_exact(32);
        for ((k, refined), row) in self.keypoints.iter().zip(self.points.iter()).zip(rows) {
            let start = corrected(&k);
            let p = if k.octave() == 0 { refined } else { start };
            if ((p.x - start.x).powi(2) + (p.y - start.y).powi(2)).sqrt() > w as f32 {
                continue;
            }
            let mut descriptor = [0u8; 32];
            descriptor.copy_from_slice(row);
            out.push(Feature { pixel: Vector2::new(p.x as f64, p.y as f64), descriptor });
        }
        Ok(())
    }
}

/// Pyramidal Lucas-Kanade between consecutive frames. Each frame's pyramid (with its
/// derivatives, so it serves as either end of the flow) is built once, when the frame
/// arrives, and kept for the next: the forward and the backward flow of a frame would
/// otherwise build four pyramids and two sets of derivatives (they are what OpenCV builds
/// itself, so the flow is the same to the bit: `klt::tests`). Keeping it also means the
/// previous frame itself is not needed.
pub struct Klt {
    flow: Flow,
    /// The previous frame's pyramid and the current one's.
    prev: Vector<Mat>,
    next: Vector<Mat>,
    frames: u32,
}

/// The forward-backward flow and its scratch, reused every frame.
struct Flow {
    window: i32,
    levels: i32,
    max_fb: f64,
    criteria: TermCriteria,
    from: Vector<Point2f>,
    to: Vector<Point2f>,
    back: Vector<Point2f>,
    status: Vector<u8>,
    status_back: Vector<u8>,
    err: Vector<f32>,
}

impl Flow {
    fn new(c: &NaturalConfig) -> Result<Self, VisionError> {
        Ok(Flow {
            window: c.klt.window_px as i32,
            levels: c.klt.levels as i32,
            max_fb: c.klt.max_forward_backward_px,
            criteria: TermCriteria::new(
                TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
                30,
                0.01,
            )?,
            from: Vector::new(),
            to: Vector::new(),
            back: Vector::new(),
            status: Vector::new(),
            status_back: Vector::new(),
            err: Vector::new(),
        })
    }

    fn window(&self) -> Size {
        Size::new(self.window, self.window)
    }

    /// The flow of `points` from `prev` to `next` (images, or pyramids with derivatives):
    /// `None` where it failed or the backward flow from the result misses the start by more
    /// than `max_forward_backward_px` (a track that slid along an edge or jumped to a
    /// look-alike).
    fn forward_backward<I: ToInputArray>(
        &mut self,
        prev: &I,
        next: &I,
        points: &[Vector2<f64>],
        out: &mut Vec<Option<Vector2<f64>>>,
    ) -> Result<(), VisionError> {
        out.clear();
        self.from.clear();
        for p in points {
            self.from.push(Point2f::new(p.x as f32, p.y as f32));
        }
        let (win, levels, criteria) = (self.window(), self.levels, self.criteria);
        let flow =
            |from: &Vector<Point2f>, a: &I, b: &I, to: &mut _, status: &mut _, err: &mut _| {
                video::calc_optical_flow_pyr_lk(
                    a, b, from, to, status, err, win, levels, criteria, 0, 1e-4,
                )
            };
        flow(&self.from, prev, next, &mut self.to, &mut self.status, &mut self.err)?;
        flow(&self.to, next, prev, &mut self.back, &mut self.status_back, &mut self.err)?;
        for i in 0..points.len() {
            let ok = self.status.get(i)? == 1 && self.status_back.get(i)? == 1;
            let (a, t, b) = (self.from.get(i)?, self.to.get(i)?, self.back.get(i)?);
            let fb = (((a.x - b.x).powi(2) + (a.y - b.y).powi(2)) as f64).sqrt();
            out.push((ok && fb <= self.max_fb).then(|| Vector2::new(t.x as f64, t.y as f64)));
        }
        Ok(())
    }
}

impl Klt {
    pub fn new(c: &NaturalConfig) -> Result<Self, VisionError> {
        Ok(Klt { flow: Flow::new(c)?, prev: Vector::new(), next: Vector::new(), frames: 0 })
    }

    /// A new frame: the current pyramid becomes the previous one, and `image`'s is built (the
    /// image is copied into it, so it need not outlive this call).
    pub fn next_frame(&mut self, image: &impl ToInputArray) -> Result<(), VisionError> {
        std::mem::swap(&mut self.prev, &mut self.next);
        // calcOpticalFlowPyrLK's own construction: derivatives, reflected borders, the
        // derivatives' border constant, the input reused where it can be.
        video::build_optical_flow_pyramid(
            image,
            &mut self.next,
            self.flow.window(),
            self.flow.levels,
            true,
            opencv::core::BORDER_REFLECT_101,
            opencv::core::BORDER_CONSTANT,
            true,
        )?;
        self.frames += 1;
        Ok(())
    }

    /// Whether there is a previous frame to track from.
    pub fn has_previous(&self) -> bool {
        self.frames >= 2
    }

    /// Track `points` from the previous frame to the current one ([`Klt::next_frame`]), as
    /// [`Flow::forward_backward`] does; all `None` before there is a previous frame.
    pub fn track(
        &mut self,
        points: &[Vector2<f64>],
        out: &mut Vec<Option<Vector2<f64>>>,
    ) -> Result<(), VisionError> {
        if points.is_empty() || !self.has_previous() {
            out.clear();
            out.resize(points.len(), None);
            return Ok(());
        }
        self.flow.forward_backward(&self.prev, &self.next, points, out)
    }
}

/// A landmark followed in the image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Track {
    pub id: u32,
    pub pixel: Vector2<f64>,
}

/// What one frame's tracking did, for the batch and the CSV.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FrameReport {
    /// Landmarks predicted in view (0 without a prior: nothing was predicted).
    pub predicted: u32,
    /// Landmarks looked for: the tracks carried in, plus the predicted ones matched for when
    /// detection ran (with a track budget, most predicted landmarks are never looked for).
    pub searched: u32,
    /// Looked for and not found.
    pub missed: u32,
    /// Map landmarks not predicted in view (back-facing, occluded, out of the image, in shadow).
    pub not_predicted: u32,
    /// Tracks of the previous frame (at the same station) that KLT or the prediction dropped.
    pub lost: u32,
    /// Tracks new this frame (from detection and matching, not carried by KLT).
    pub new: u32,
    /// Whether the frame was associated without a prior (global matching and PnP).
    pub global: bool,
    /// Associated landmarks left out because their patch did not align (`natural.direct`).
    pub unrefined: u32,
}

/// Each predicted landmark's search window: centre and radius (px).
type Windows = std::collections::HashMap<u32, (Vector2<f64>, f64)>;

fn windows(prediction: &Prediction) -> Windows {
    prediction.visible.iter().map(|p| (p.id, (p.pixel, p.window_px))).collect()
}

/// Whether `pixel` lies in landmark `id`'s window (a landmark not predicted in view has none).
fn inside(windows: &Windows, id: u32, pixel: &Vector2<f64>) -> bool {
    windows.get(&id).is_some_and(|(centre, r)| (pixel - centre).norm() <= *r)
}

/// The natural-feature front end: KLT carries the previous frame's tracks; when fewer than
/// `redetect_below` survive, ORB runs and new keypoints are associated to the map (guided by
/// the prior, or globally with PnP when there is none or it is too uncertain).
pub struct NaturalTracker {
    config: NaturalConfig,
    sigma_px: f64,
    camera: Camera,
    body: Body,
    /// The map's landmarks by survey light setting: each frame uses those of the settings
    /// near its own.
    map: ByLight,
    descriptors: Vec<Descriptor>,
    /// Each landmark's surveyed patches, by id (`natural.direct`).
    patches: Vec<Vec<Patch>>,
    /// The patches warped into this station's view, by id: at rest the view does not move, so
    /// a landmark's template is warped once a station.
    templates: HashMap<u32, Option<Template>>,
    orb: OrbDetector,
    klt: Klt,
    tracks: Vec<Track>,
    features: Vec<Feature>,
    flow: Vec<Option<Vector2<f64>>>,
    /// The turntable angles the map's survey saw (deg; empty: not known).
    surveyed_turntable_deg: Vec<f64>,
}

impl NaturalTracker {
    /// The body as printed (its relief too), which the truth is cast onto.
    pub fn body(&self) -> &Body {
        &self.body
    }

    pub fn new(config: &Config, map: &NaturalMap) -> Result<Self, VisionError> {
        Ok(NaturalTracker {
            config: config.natural.clone(),
            sigma_px: config.natural.sigma_px,
            camera: Camera::from_config(&config.camera),
            // The truth is cast onto the surface as printed: its relief too.
            body: Body::from_config(&config.body)
                .map_err(|e| VisionError::Body(e.to_string()))?
                .with_relief(&config.body, &config.simulator.render),
            map: ByLight::new(map),
            descriptors: map.landmarks.iter().map(|l| l.descriptor).collect(),
            patches: map.landmarks.iter().map(|l| l.patches.clone()).collect(),
            templates: HashMap::new(),
            orb: OrbDetector::new(&config.natural)?,
            klt: Klt::new(&config.natural)?,
            tracks: Vec::new(),
            features: Vec::new(),
            flow: Vec::new(),
            surveyed_turntable_deg: Survey::from_config_yaml(&map.provenance.config_yaml)
                .map(|s| s.turntable_deg)
                .unwrap_or_default(),
        })
    }

    /// Whether the map covers a frame at this turntable angle
    /// ([`map_coverage::covers_turntable`]): beyond, its landmarks match well enough to be
    /// confidently wrong, and the frame is not associated at all.
    pub fn covers(&self, turntable_rad: f64) -> bool {
        map_coverage::covers_turntable(&self.surveyed_turntable_deg, turntable_rad.to_degrees())
    }

    /// Drop every track (a frame that is not associated: the next one starts afresh).
    pub fn reset(&mut self) {
        self.tracks.clear();
        self.templates.clear();
    }

    pub fn tracks(&self) -> &[Track] {
        &self.tracks
    }

    /// The landmarks a frame lit as `shadows` says is matched against, nearest surveyed
    /// setting first ([`ByLight::for_light`]; all of them when the light is unknown).
    pub fn landmarks(&self, shadows: Option<&Shadows>) -> Vec<&LandmarkMap> {
        self.map.for_light(shadows.map(Shadows::setting))
    }

    /// Process one frame. `at_rest`: the stage has not moved since the previous frame this
    /// tracker processed (the one the tracks are in), so KLT carries them; otherwise the
    /// tracks are dropped and the frame is associated afresh. KLT's translation-only model cannot follow the 1.2x to 1.5x scale
    /// change of a station move: carried tracks drifted by pixels and 2 to 5% of them ended on
    /// another feature (rendered sweep), while re-detection with the fed-forward prior finds
    /// them again at once. With `shadows` (the frame's light), only the landmarks surveyed
    /// under light settings near the frame's are used (`landmarks`), and those in shadow are not
    /// predicted, so they are neither looked for nor missed.
    pub fn process<I: ToInputArray>(
        &mut self,
        at_rest: bool,
        image: &I,
        prior: Option<&Prior>,
        shadows: Option<&Shadows>,
    ) -> Result<FrameReport, VisionError> {
        let c = &self.config;
        let max_inc = c.max_incidence_deg.to_radians();
        let mut report = FrameReport::default();
        let maps = self.map.for_light(shadows.map(Shadows::setting));
        let prediction = prior
            .map(|p| {
                predict(
                    &self.camera,
                    &self.body.ellipsoid,
                    maps.iter().flat_map(|m| m.iter()),
                    &p.pose,
                    &p.cov,
                    self.sigma_px,
                    &c.association,
                    max_inc,
                    c.orb.edge_px as f64,
                    shadows,
                )
            })
            .filter(|pr| !pr.too_uncertain(c.association.max_window_px));

        // 1. Carry the tracks by KLT; the prediction drops those that left its window.
        // Tracks dropped for a stage move are re-associated, not lost: count only frames at rest.
        self.klt.next_frame(image)?;
        let at_rest = at_rest && self.klt.has_previous();
        let before = if at_rest { self.tracks.len() } else { 0 };
        match at_rest {
            true if !self.tracks.is_empty() => {
                let points: Vec<Vector2<f64>> = self.tracks.iter().map(|t| t.pixel).collect();
                self.klt.track(&points, &mut self.flow)?;
                let windows = prediction.as_ref().map(windows);
                let mut flow = self.flow.iter();
                self.tracks.retain_mut(|t| {
                    let Some(Some(px)) = flow.next() else { return false };
                    if windows.as_ref().is_some_and(|w| !inside(w, t.id, px)) {
                        return false;
                    }
                    t.pixel = *px;
                    true
                });
            }
            _ => {
                self.tracks.clear();
                self.templates.clear();
            }
        }
        report.lost = (before - self.tracks.len()) as u32;
        report.searched = before as u32;

        // 2. Too few: detect, and associate the keypoints away from the surviving tracks.
        let mut prediction = prediction;
        let mut view = prior.map(|p| p.pose);
        let mut carried = self.tracks.len();
        if self.tracks.len() < c.redetect_below as usize {
            self.orb.detect(image, None, &mut self.features)?;
            if prediction.is_none() {
                report.global = true;
                let global = self.global_prior(&maps, shadows)?;
                view = global.as_ref().map(|(_, pose)| *pose);
                prediction = global.map(|(p, _)| p);
                // Tracks carried without a usable prior were never checked: check them now
                // against the PnP pose, or drop them if there is none (a few wrong tracks,
                // fed frame after frame to a filter whose gate widens while it starves, are
                // how a bald patch turns into a jump of centimetres).
                let windows = prediction.as_ref().map(windows).unwrap_or_default();
                let kept_before = self.tracks.len();
                self.tracks.retain(|t| inside(&windows, t.id, &t.pixel));
                report.lost += (kept_before - self.tracks.len()) as u32;
                carried = self.tracks.len();
            }
            let spacing = c.klt.window_px as f64 / 2.0;
            let tracks = &self.tracks;
            self.features.retain(|f| tracks.iter().all(|t| (t.pixel - f.pixel).norm() > spacing));
            if let Some(pr) = &prediction {
                let tracked: std::collections::HashSet<u32> =
                    self.tracks.iter().map(|t| t.id).collect();
                let open: Vec<_> =
                    pr.visible.iter().filter(|p| !tracked.contains(&p.id)).copied().collect();
                report.searched += open.len() as u32;
                for (k, id) in
                    guided_match(&self.features, &open, &self.descriptors, &c.association)
                {
                    self.tracks.push(Track { id, pixel: self.features[k].pixel });
                }
            }
        }
        self.tracks.truncate(c.max_tracks as usize);
        // 3. Where each landmark really is: its patch aligned from the keypoint or track.
        if let Some(view) = view.filter(|_| self.config.direct.enabled) {
            let before = self.tracks.len();
            carried -= self.align(image, &view, carried)?;
            report.unrefined = (before - self.tracks.len()) as u32;
        }
        report.new = self.tracks.len().saturating_sub(carried) as u32;
        report.missed = report.searched.saturating_sub(self.tracks.len() as u32);
        if let Some(pr) = &prediction {
            report.predicted = pr.visible.len() as u32;
            report.not_predicted = pr.not_predicted;
        }
        Ok(report)
    }

    /// Move each track to where its landmark's nearest surveyed patch, warped into the view
    /// from `view` (once a station), aligns ([`patch::align`]), and drop those that do not
    /// align or correlate below `min_ncc`. A landmark without patches keeps its keypoint.
    /// Returns how many of the first `carried` tracks (those KLT carried) were dropped.
    fn align<I: ToInputArray>(
        &mut self,
        image: &I,
        view: &Pose,
        carried: usize,
    ) -> Result<usize, VisionError> {
        let input = image.input_array()?;
        let mat = input.get_mat(-1)?;
        let image = Gray {
            pixels: mat.data_bytes()?,
            width: mat.cols() as usize,
            height: mat.rows() as usize,
            stride: mat.step1(0)?,
        };
        let (all, patches, templates) = (self.map.all(), &self.patches, &mut self.templates);
        let (camera, c) = (&self.camera, &self.config.direct);
        let (mut k, mut carried_dropped) = (0, 0);
        self.tracks.retain_mut(|t| {
            k += 1;
            let drop = |dropped: &mut usize| {
                *dropped += (k <= carried) as usize;
                false
            };
            let (Some(l), Some(of)) = (all.get(t.id), patches.get(t.id as usize)) else {
                return drop(&mut carried_dropped);
            };
            if of.is_empty() {
                return true;
            }
            let template = templates.entry(t.id).or_insert_with(|| {
                let views: Vec<Pose> = of.iter().map(Patch::camera).collect();
                let parts = patch_views::blend(camera, view, &l.position, &l.normal, &views)?;
                Template::blend(of, &parts, c.window_px)
            });
            let aligned = template.as_ref().and_then(|tp| patch::align(&image, tp, &t.pixel, c));
            match aligned.filter(|a| a.ncc >= c.min_ncc) {
                Some(a) => {
                    t.pixel = a.pixel;
                    true
                }
                None => drop(&mut carried_dropped),
            }
        });
        Ok(carried_dropped)
    }

    /// No usable prior: match the keypoints against the landmarks of the nearest surveyed
    /// light setting (`maps[0]`; a feature surveyed under two settings is two landmarks whose
    /// descriptors may differ too little for the ratio test), solve PnP with RANSAC on those matches and the
    /// carried tracks, and predict every one of `maps` from that pose (1-sigma 1 mm and 0.1
    /// deg: a one-frame PnP on hundreds of matches is that good) so guided matching finds the
    /// rest.
    fn global_prior(
        &self,
        maps: &[&LandmarkMap],
        shadows: Option<&Shadows>,
    ) -> Result<Option<(Prediction, Pose)>, VisionError> {
        let c = &self.config;
        let Some(nearest) = maps.first() else { return Ok(None) };
        let matches = global_match(&self.features, nearest, &self.descriptors, &c.association);
        let all = self.map.all();
        let points: Vec<_> = matches
            .iter()
            .map(|&(k, id)| (id, self.features[k].pixel))
            .chain(self.tracks.iter().map(|t| (t.id, t.pixel)))
            .filter_map(|(id, pixel)| all.get(id).map(|l| (l.position, pixel)))
            .collect();
        // As many consistent matches as an update needs: a PnP on a handful of look-alikes
        // can agree with itself and still be wrong.
        let solution = match crate::pnp::solve(&self.camera, &points) {
            Ok(s) if s.inliers >= self.config.min_accepted as usize => s,
            _ => return Ok(None),
        };
        let sigma_p: f64 = 0.001;
        let sigma_th = 0.1f64.to_radians();
        let cov = Mekf::initial_covariance(sigma_p, 0.01, sigma_th);
        let max_inc = c.max_incidence_deg.to_radians();
        let prediction = predict(
            &self.camera,
            &self.body.ellipsoid,
            maps.iter().flat_map(|m| m.iter()),
            &solution.pose,
            &cov,
            self.sigma_px,
            &c.association,
            max_inc,
            c.orb.edge_px as f64,
            shadows,
        );
        Ok(Some((prediction, solution.pose)))
    }

    /// Tracks whose pixel, cast from the true pose onto the body, lands farther than
    /// `truth_tolerance_m` from their landmark (exact only where the truth is: the simulator).
    pub fn truth_mismatches(&self, truth: &Pose) -> u32 {
        let tol = self.config.association.truth_tolerance_m;
        self.tracks
            .iter()
            .filter(|t| {
                let Some(l) = self.map.all().get(t.id) else { return true };
                match cast(
                    &self.camera,
                    &self.body,
                    truth,
                    &t.pixel,
                    0.0,
                    std::f64::consts::FRAC_PI_2,
                ) {
                    Cast::Surface(x, _) => (x - l.position).norm() > tol,
                    _ => true,
                }
            })
            .count() as u32
    }
}

#[cfg(test)]
mod klt {
    use super::*;

    /// A textured Mono8 image: smooth blobs, shifted by (dx, dy) px.
    fn texture(w: i32, h: i32, dx: f64, dy: f64) -> Mat {
        let mut m = Mat::new_rows_cols_with_default(h, w, opencv::core::CV_8UC1, 0.into()).unwrap();
        for y in 0..h {
            for x in 0..w {
                let (u, v) = (x as f64 - dx, y as f64 - dy);
                let g = 128.0
                    + 60.0 * (u * 0.21).sin() * (v * 0.17).cos()
                    + 40.0 * ((u + 2.0 * v) * 0.05).sin();
                *m.at_2d_mut::<u8>(y, x).unwrap() = g.clamp(0.0, 255.0) as u8;
            }
        }
        m
    }

    /// The kept pyramids give the flow OpenCV computes from the two images itself, to the bit.
    #[test]
    fn flow_from_kept_pyramids_equals_flow_from_the_images() {
        let c = Config::load(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml"),
        )
        .unwrap();
        let (a, b) = (texture(320, 240, 0.0, 0.0), texture(320, 240, 1.3, -0.7));
        let points: Vec<Vector2<f64>> = (0..40)
            .map(|k| Vector2::new(40.0 + (k % 8) as f64 * 30.0, 40.0 + (k / 8) as f64 * 35.0))
            .collect();
        let mut klt = Klt::new(&c.natural).unwrap();
        let mut kept = Vec::new();
        klt.next_frame(&a).unwrap();
        klt.track(&points, &mut kept).unwrap();
        assert!(kept.iter().all(Option::is_none), "no previous frame: nothing tracked");
        klt.next_frame(&b).unwrap();
        klt.track(&points, &mut kept).unwrap();

        // The same flow on the two images, OpenCV building their pyramids itself (as the
        // flow was computed before the pyramids were kept).
        let mut direct = Vec::new();
        let mut flow = Flow::new(&c.natural).unwrap();
        flow.forward_backward(&a, &b, &points, &mut direct).unwrap();
        assert_eq!(kept, direct);
        let tracked = kept.iter().flatten().count();
        // And the flow is the shift.
        assert!(tracked > 30, "{tracked} of 40 tracked");
        for d in kept.iter().zip(&points).filter_map(|(k, p)| k.map(|k| k - p)) {
            assert!((d.x - 1.3).abs() < 0.05 && (d.y + 0.7).abs() < 0.05, "{d:?}");
        }
    }
}
