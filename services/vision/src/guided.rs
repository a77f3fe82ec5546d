//! Prior-guided fiducial detection. The filter knows where every marker will be in the next
//! frame to a fraction of a pixel; searching the whole frame for them again (adaptive
//! thresholds at several window sizes, contours, decoding) is most of a frame's time. So a
//! marker the last search found is tracked instead: its id checked by sampling its cells
//! through the homography of its predicted corners, and its corners refined from the
//! prediction by the edge lines, as the search refines a found marker's after cornerSubPix.
//!
//! The whole frame is searched (within the body's predicted image, when the prior is one the
//! frame follows from) at a station's first frame (the view changed, markers came into
//! it), without a prior, when the prior's corner uncertainty exceeds `detector.guide_max_px`,
//! when a tracked marker fails its check, when nothing is tracked, and every
//! `detector.search_every` frames. Both paths end in the same edge-line refinement; started
//! from the prediction it succeeds on more markers than from cornerSubPix's corners, and on
//! some markers it lands elsewhere than from them (BENCHMARKS.md, "Detection").

use nalgebra::{Matrix3, SMatrix, SVector, Vector2, Vector3};
use opencv::core::{Rect, ToInputArray};
use opencv::prelude::*;

use testbed_config::Config;
use testbed_scene::body::Body;
use testbed_scene::camera::Camera;
use testbed_scene::landmarks::LandmarkMap;

use crate::aruco::{gray, since, ArucoDetector, DetectedMarker, Phases};
use crate::edges::Gray;
use crate::markers::marker_bitmaps;
use crate::{Prior, VisionError};

/// Why a frame was searched whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Search {
    /// No prior (the first frame, or the filter did not answer).
    NoPrior,
    /// The first frame at a station.
    NewStation,
    /// `search_every` frames since the last search.
    Scheduled,
    /// The last search found no marker.
    NothingTracked,
    /// The prior's corner uncertainty (3 sigma) exceeded `guide_max_px`.
    PriorTooWide,
    /// A tracked marker failed its check (moved, occluded, or not where it was predicted).
    Lost(u32),
}

/// How a frame was detected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Path {
    Searched(Search),
    Tracked,
}

/// Around the body's predicted image: its relief, the grid's gaps, the quiet zone's reach,
/// the threshold's window.
const REGION_MARGIN_PX: f64 = 32.0;
/// Latitude steps of the grid that samples the body's outline (twice as many in longitude):
/// 7.5 deg, whose chord misses the outline by under 0.1% of the body's size.
const REGION_GRID: usize = 24;
/// A region larger than this fraction of the frame is not worth a view: the whole frame.
const MAX_REGION_FRACTION: f64 = 0.7;

/// The fewest grey levels between a marker's black and white cells for its id to be read.
const MIN_CONTRAST: f64 = 20.0;
/// Sample points per cell side: a 3 x 3 grid over the cell's central half.
const SAMPLES: [f64; 3] = [0.25, 0.5, 0.75];

pub struct GuidedDetector {
    detector: ArucoDetector,
    camera: Camera,
    /// The body's marker corners: landmark `4 * id + k` is corner `k` of marker `id`.
    corners: LandmarkMap,
    /// Each marker's cells, row-major, border included: true where white.
    patterns: Vec<Vec<bool>>,
    side: usize,
    /// The body's half extents (m): its bounding box bounds where it can be in the image.
    semi_axes: Vector3<f64>,
    search_every: u32,
    guide_max_px: f64,
    /// The markers the last search found and refined: each must be found again.
    tracked: Vec<u32>,
    /// Those it found and left out unrefined: tried again from the prediction, used when
    /// they refine (as a search at every frame uses them on the frames they refine).
    left_out: Vec<u32>,
    station: Option<u32>,
    since_search: u32,
}

impl GuidedDetector {
    pub fn new(config: &Config, body: &Body) -> Result<Self, VisionError> {
        let dict = config.body.marker_dictionary;
        let bitmaps = marker_bitmaps(dict, body.pads.len())?;
        Ok(GuidedDetector {
            detector: ArucoDetector::new(dict, &config.detector)?,
            camera: Camera::from_config(&config.camera),
            corners: LandmarkMap::from_body(body),
            side: dict.bits() as usize + 2,
            patterns: bitmaps.into_iter().map(|b| b.cells).collect(),
            semi_axes: body.ellipsoid.semi_axes,
            search_every: config.detector.search_every.max(1),
            guide_max_px: config.detector.guide_max_px,
            tracked: Vec::new(),
            left_out: Vec::new(),
            station: None,
            since_search: 0,
        })
    }

    /// Markers of the last frame left out because their edges could not be refined.
    pub fn unrefined(&self) -> u32 {
        self.detector.unrefined()
    }

    /// Where the last frame's time went.
    pub fn phases(&self) -> Phases {
        self.detector.phases()
    }

    /// The markers of one Mono8 frame at `station`, guided by `prior` where it can be.
    pub fn detect(
        &mut self,
        image: &(impl ToInputArray + MatTraitConst),
        station: u32,
        prior: Option<&Prior>,
        out: &mut Vec<DetectedMarker>,
    ) -> Result<Path, VisionError> {
        let search = match prior {
            None => Some(Search::NoPrior),
            Some(_) if self.station != Some(station) => Some(Search::NewStation),
            Some(_) if self.since_search + 1 >= self.search_every => Some(Search::Scheduled),
            Some(_) if self.tracked.is_empty() => Some(Search::NothingTracked),
            Some(p) => match self.predict(p) {
                Some(predicted) => self.track(image, &predicted, out)?.map(Search::Lost),
                None => Some(Search::PriorTooWide),
            },
        };
        let Some(why) = search else {
            self.since_search += 1;
            return Ok(Path::Tracked);
        };
        // A prior the frame follows from (not one a lost marker just belied) bounds the body's
        // image: the backdrop around it holds no marker.
        let trusted = matches!(why, Search::NewStation | Search::Scheduled | Search::PriorTooWide);
        let (w, h) = (image.cols(), image.rows());
        let guided = trusted && self.search_every > 1;
        let region = prior.filter(|_| guided).and_then(|p| self.body_region(p, w, h));
        self.detector.detect_in(image, region, out)?;
        self.tracked = out.iter().map(|m| m.id).collect();
        self.tracked.sort_unstable();
        self.left_out = self.detector.unrefined_ids().to_vec();
        self.station = Some(station);
        self.since_search = 0;
        Ok(Path::Searched(why))
    }

    /// The image region the body can cover under `prior`: its surface sampled on a latitude
    /// and longitude grid and projected, with [`REGION_MARGIN_PX`] and three sigmas of the
    /// prior around it; `None` when that is most of a `w` x `h` frame (or a point is behind
    /// the camera).
    fn body_region(&self, prior: &Prior, w: i32, h: i32) -> Option<Rect> {
        let a = self.semi_axes;
        let (mut lo, mut hi) = (Vector2::repeat(f64::INFINITY), Vector2::repeat(f64::NEG_INFINITY));
        let mut nearest = f64::INFINITY;
        for i in 0..=REGION_GRID {
            let lat = std::f64::consts::PI * (i as f64 / REGION_GRID as f64 - 0.5);
            for j in 0..2 * REGION_GRID {
                let lon = std::f64::consts::PI * j as f64 / REGION_GRID as f64;
                let on_body = Vector3::new(
                    a.x * lat.cos() * lon.cos(),
                    a.y * lat.cos() * lon.sin(),
                    a.z * lat.sin(),
                );
                let in_camera = prior.pose.to_camera(&on_body);
                nearest = nearest.min(in_camera.z);
                let px = self.camera.project(&in_camera)?;
                lo = lo.inf(&px);
                hi = hi.sup(&px);
            }
        }
        // Three sigmas of the prior, in pixels: its position at the nearest depth, its attitude.
        let cov = &prior.cov;
        let largest = |i: usize| {
            cov.fixed_view::<3, 3>(i, i).into_owned().symmetric_eigenvalues().max().max(0.0).sqrt()
        };
        let f = self.camera.fx.max(self.camera.fy);
        let margin = REGION_MARGIN_PX + 3.0 * f * (largest(0) / nearest.max(1e-3) + largest(6));
        let (x0, y0) = ((lo.x - margin).floor().max(0.0), (lo.y - margin).floor().max(0.0));
        let (x1, y1) = ((hi.x + margin).ceil().min(w as f64), (hi.y + margin).ceil().min(h as f64));
        let area = (x1 - x0).max(0.0) * (y1 - y0).max(0.0);
        (area < MAX_REGION_FRACTION * (w * h) as f64 && x1 > x0 && y1 > y0)
            .then(|| Rect::new(x0 as i32, y0 as i32, (x1 - x0) as i32, (y1 - y0) as i32))
    }

    /// The corners of the tracked markers and then of those left out, predicted from
    /// `prior`; `None` when one of them is more uncertain than `guide_max_px` (3 sigma, the
    /// largest axis) or not in front of the camera.
    fn predict(&self, prior: &Prior) -> Option<Vec<(u32, [Vector2<f64>; 4])>> {
        let max_var = (self.guide_max_px / 3.0).powi(2);
        self.tracked
            .iter()
            .chain(&self.left_out)
            .map(|&id| {
                let mut quad = [Vector2::zeros(); 4];
                for (k, corner) in quad.iter_mut().enumerate() {
                    let l = self.corners.get(4 * id + k as u32)?;
                    let o = self.camera.observe(&prior.pose, &l.position)?;
                    let s = o.h * prior.cov * o.h.transpose();
                    if s.symmetric_eigenvalues().max() > max_var {
                        return None;
                    }
                    *corner = o.pixel;
                }
                Some((id, quad))
            })
            .collect()
    }

    /// Check and refine each predicted marker (`predict`'s order); the first tracked one
    /// that fails its check, if any. One the search left out that fails is left out again.
    fn track(
        &mut self,
        image: &(impl ToInputArray + MatTraitConst),
        predicted: &[(u32, [Vector2<f64>; 4])],
        out: &mut Vec<DetectedMarker>,
    ) -> Result<Option<u32>, VisionError> {
        out.clear();
        self.detector.begin();
        let (w, h) = (image.cols() as f64, image.rows() as f64);
        let pixels = gray(image)?;
        for (k, (id, quad)) in predicted.iter().enumerate() {
            let t = std::time::Instant::now();
            let inside =
                quad.iter().all(|c| c.x >= 0.0 && c.y >= 0.0 && c.x <= w - 1.0 && c.y <= h - 1.0);
            let pattern = self.patterns.get(*id as usize).map(Vec::as_slice);
            let reads = inside && pattern.is_some_and(|p| reads_as(&pixels, quad, self.side, p));
            self.detector.phases_mut().verify_ns += since(t);
            match (reads, k < self.tracked.len()) {
                (true, _) => {}
                (false, true) => return Ok(Some(*id)),
                (false, false) => {
                    self.detector.leave_out(*id);
                    continue;
                }
            }
            // The prediction is closer to the corner than cornerSubPix gets (which is biased
            // inward and, on an oblique marker, can be pulled a pixel aside): the edge lines
            // start from it.
            if let Some(m) = self.detector.finish(image, *id, quad)? {
                out.push(m);
            }
        }
        Ok(None)
    }
}

/// The homography taking marker cell coordinates (x across, y down; the marker's outer
/// corners at (0, 0), (side, 0), (side, side), (0, side)) to the image corners `quad`.
fn homography(quad: &[Vector2<f64>; 4], side: f64) -> Option<Matrix3<f64>> {
    let from = [(0.0, 0.0), (side, 0.0), (side, side), (0.0, side)];
    let mut a = SMatrix::<f64, 8, 8>::zeros();
    let mut b = SVector::<f64, 8>::zeros();
    for (k, (&(x, y), q)) in from.iter().zip(quad).enumerate() {
        let (u, v) = (q.x, q.y);
        a.set_row(2 * k, &[x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y].into());
        a.set_row(2 * k + 1, &[0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y].into());
        b[2 * k] = u;
        b[2 * k + 1] = v;
    }
    let h = a.lu().solve(&b)?;
    Some(Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0))
}

/// Whether the marker whose corners are `quad` reads as `pattern` (its cells, row-major, true
/// where white): every cell's mean over a 3 x 3 grid of its central half falls on its
/// pattern's side of the midpoint between the black and the white cells' means, and these
/// differ by at least `MIN_CONTRAST`.
fn reads_as(img: &Gray, quad: &[Vector2<f64>; 4], side: usize, pattern: &[bool]) -> bool {
    let Some(h) = homography(quad, side as f64) else { return false };
    let mut means = Vec::with_capacity(side * side);
    for row in 0..side {
        for col in 0..side {
            let mut sum = 0.0;
            for dy in SAMPLES {
                for dx in SAMPLES {
                    let p = h * Vector3::new(col as f64 + dx, row as f64 + dy, 1.0);
                    match img.at(&Vector2::new(p.x / p.z, p.y / p.z)) {
                        Some(v) => sum += v,
                        None => return false,
                    }
                }
            }
            means.push(sum / (SAMPLES.len() * SAMPLES.len()) as f64);
        }
    }
    let mean_of = |white: bool| {
        let v: Vec<f64> =
            means.iter().zip(pattern).filter(|(_, &p)| p == white).map(|(m, _)| *m).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let (Some(black), Some(white)) = (mean_of(false), mean_of(true)) else { return false };
    let mid = 0.5 * (black + white);
    white - black >= MIN_CONTRAST && means.iter().zip(pattern).all(|(&m, &p)| (m > mid) == p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_homography_maps_the_cell_corners_to_the_quad() {
        let quad = [
            Vector2::new(10.0, 12.0),
            Vector2::new(52.0, 9.0),
            Vector2::new(55.0, 50.0),
            Vector2::new(8.0, 47.0),
        ];
        let h = homography(&quad, 6.0).unwrap();
        for (q, (x, y)) in quad.iter().zip([(0.0, 0.0), (6.0, 0.0), (6.0, 6.0), (0.0, 6.0)]) {
            let p = h * Vector3::new(x, y, 1.0);
            assert!((Vector2::new(p.x / p.z, p.y / p.z) - q).norm() < 1e-9);
        }
    }

    /// A 6 x 6 cell pattern drawn at 8 px a cell: it reads as itself, not as itself turned a
    /// quarter or with one cell flipped.
    #[test]
    fn a_marker_reads_as_its_own_pattern_only() {
        let side = 6;
        let pattern: Vec<bool> = (0..side * side)
            .map(|i| {
                let (r, c) = (i / side, i % side);
                r > 0 && c > 0 && r < side - 1 && c < side - 1 && (r * 3 + c * 5) % 7 < 3
            })
            .collect();
        let (cell, origin) = (8usize, 10usize);
        let size = 2 * origin + side * cell;
        let mut img = vec![200u8; size * size];
        for y in 0..side * cell {
            for x in 0..side * cell {
                let white = pattern[(y / cell) * side + x / cell];
                img[(origin + y) * size + origin + x] = if white { 200 } else { 30 };
            }
        }
        let gray = Gray { bytes: &img, width: size, height: size };
        // Pixel centres at integers: the marker's outer edge is half a pixel before the first.
        let (a, b) = (origin as f64 - 0.5, (origin + side * cell) as f64 - 0.5);
        let quad = [Vector2::new(a, a), Vector2::new(b, a), Vector2::new(b, b), Vector2::new(a, b)];
        assert!(reads_as(&gray, &quad, side, &pattern));
        let turned = [quad[1], quad[2], quad[3], quad[0]];
        assert!(!reads_as(&gray, &turned, side, &pattern));
        let mut flipped = pattern.clone();
        flipped[2 * side + 2] = !flipped[2 * side + 2];
        assert!(!reads_as(&gray, &quad, side, &flipped));
    }
}
