//! ArUco detection (OpenCV 4.6 contrib) with sub-pixel corner refinement.

use nalgebra::Vector2;
use opencv::aruco;
use opencv::core::{
    Mat, Point2f, Ptr, Rect, Size, TermCriteria, TermCriteria_Type, ToInputArray, Vector,
};
use opencv::imgproc;
use opencv::prelude::*;

use testbed_config::DetectorConfig;
use testbed_config::MarkerDictionary;

use crate::edges::{self, Gray};
use crate::markers::dictionary;
use crate::VisionError;

/// One detected marker: its id and its four corners in OpenCV's order (top-left, top-right,
/// bottom-right, bottom-left of the marker image), in the pixel convention of docs/ARCHITECTURE.md
/// (OpenCV's: (0, 0) is the centre of the top-left pixel).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectedMarker {
    pub id: u32,
    pub corners: [Vector2<f64>; 4],
}

/// Where one call's time went (ns): OpenCV's candidate search and decoding (`find`),
/// cornerSubPix, the edge-line refinement, and the guided path's id check.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Phases {
    pub find_ns: u64,
    pub subpix_ns: u64,
    pub edges_ns: u64,
    pub verify_ns: u64,
}

impl Phases {
    pub fn add(&mut self, o: &Phases) {
        self.find_ns += o.find_ns;
        self.subpix_ns += o.subpix_ns;
        self.edges_ns += o.edges_ns;
        self.verify_ns += o.verify_ns;
    }
}

/// Nanoseconds since `t`, for the phase counters.
pub(crate) fn since(t: std::time::Instant) -> u64 {
    t.elapsed().as_nanos() as u64
}

pub struct ArucoDetector {
    dictionary: Ptr<aruco::Dictionary>,
    params: Ptr<aruco::DetectorParameters>,
    /// Cells across a marker, border included.
    cells: f64,
    win_cells: f64,
    win_max_px: i32,
    criteria: TermCriteria,
    edge_refinement: bool,
    unrefined: Vec<u32>,
    phases: Phases,
    quad: Vector<Point2f>,
    corners: Vector<Vector<Point2f>>,
    ids: Vector<i32>,
    rejected: Vector<Vector<Point2f>>,
}

/// A frame's Mono8 pixels as `edges` reads them.
pub(crate) fn gray(image: &impl MatTraitConst) -> Result<Gray<'_>, VisionError> {
    Ok(Gray {
        bytes: image.data_bytes()?,
        width: image.cols() as usize,
        height: image.rows() as usize,
    })
}

impl ArucoDetector {
    /// Sub-pixel refinement is done here rather than by OpenCV: 4.6 takes one fixed window
    /// for every marker, and a window that reaches the next edge (the quiet zone's, or a data
    /// cell's, one cell away) drags the corner by pixels at far stations while a small one is
    /// needlessly noisy at near ones. The window here scales with each marker's cell size
    /// (what OpenCV 4.7 later added as a relative window size). Half a cell measured best on
    /// rendered frames from 0.2 to 0.6 m (BENCHMARKS.md). ArUco3 is off by default: in 4.6
    /// it returns integer corners.
    pub fn new(dict: MarkerDictionary, c: &DetectorConfig) -> Result<Self, VisionError> {
        let mut params = aruco::DetectorParameters::create()?;
        params.set_use_aruco3_detection(c.aruco3);
        params.set_corner_refinement_method(aruco::CORNER_REFINE_NONE);
        params.set_adaptive_thresh_win_size_min(c.adaptive_thresh_win_min);
        params.set_adaptive_thresh_win_size_max(c.adaptive_thresh_win_max);
        params.set_adaptive_thresh_win_size_step(c.adaptive_thresh_win_step);
        params.set_min_marker_perimeter_rate(c.min_marker_perimeter_rate);
        let bits = dict.bits();
        let criteria = TermCriteria::new(
            TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
            c.refine_max_iterations,
            c.refine_min_accuracy,
        )?;
        Ok(ArucoDetector {
            dictionary: dictionary(dict)?,
            params,
            cells: bits as f64 + 2.0,
            win_cells: c.refine_win_cells,
            win_max_px: c.refine_win_max_px,
            criteria,
            edge_refinement: c.edge_refinement,
            unrefined: Vec::new(),
            phases: Phases::default(),
            quad: Vector::new(),
            corners: Vector::new(),
            ids: Vector::new(),
            rejected: Vector::new(),
        })
    }

    /// Markers of the last call left out because their edges could not be refined.
    pub fn unrefined(&self) -> u32 {
        self.unrefined.len() as u32
    }

    /// Their ids.
    pub fn unrefined_ids(&self) -> &[u32] {
        &self.unrefined
    }

    /// Where the last call's time went.
    pub fn phases(&self) -> Phases {
        self.phases
    }

    /// Cells across a marker, border included.
    pub fn cells(&self) -> f64 {
        self.cells
    }

    /// Detect markers in a Mono8 image (typically a borrowed frame, see `frame::borrow_mono8`).
    ///
    /// Corners: cornerSubPix first (robust from the contour's pixel corners), then the
    /// edge-line intersection of `edges` (unbiased). With edge refinement on, a marker whose
    /// edges do not all fit is left out and counted (`unrefined`).
    pub fn detect(
        &mut self,
        image: &(impl ToInputArray + MatTraitConst),
        out: &mut Vec<DetectedMarker>,
    ) -> Result<(), VisionError> {
        self.detect_in(image, None, out)
    }

    /// `detect`, with the candidate search restricted to `region` of the image (a view of
    /// it: nothing is copied). The marker perimeter limits stay the same in pixels.
    pub fn detect_in(
        &mut self,
        image: &(impl ToInputArray + MatTraitConst),
        region: Option<Rect>,
        out: &mut Vec<DetectedMarker>,
    ) -> Result<(), VisionError> {
        out.clear();
        self.begin();
        let t = std::time::Instant::now();
        let offset = match region {
            None => {
                aruco::detect_markers(
                    image,
                    &self.dictionary,
                    &mut self.corners,
                    &mut self.ids,
                    &self.params,
                    &mut self.rejected,
                )?;
                Vector2::zeros()
            }
            Some(r) => {
                // OpenCV's perimeter limits are rates of the searched image's larger side.
                let scale = image.cols().max(image.rows()) as f64 / r.width.max(r.height) as f64;
                let (min, max) = (
                    self.params.min_marker_perimeter_rate(),
                    self.params.max_marker_perimeter_rate(),
                );
                self.params.set_min_marker_perimeter_rate(min * scale);
                self.params.set_max_marker_perimeter_rate(max * scale);
                let view = Mat::roi(image, r)?;
                let found = aruco::detect_markers(
                    &view,
                    &self.dictionary,
                    &mut self.corners,
                    &mut self.ids,
                    &self.params,
                    &mut self.rejected,
                );
                self.params.set_min_marker_perimeter_rate(min);
                self.params.set_max_marker_perimeter_rate(max);
                found?;
                Vector2::new(r.x as f64, r.y as f64)
            }
        };
        self.phases.find_ns += since(t);
        let found: Vec<(u32, [Vector2<f64>; 4])> = self
            .corners
            .iter()
            .zip(self.ids.iter())
            .filter(|(quad, id)| quad.len() == 4 && *id >= 0)
            .map(|(quad, id)| {
                let c =
                    |k: usize| quad.get(k).map(|p| Vector2::new(p.x as f64, p.y as f64) + offset);
                Ok((id as u32, [c(0)?, c(1)?, c(2)?, c(3)?]))
            })
            .collect::<Result<_, VisionError>>()?;
        for (id, quad) in found {
            let subpix = self.subpix(image, &quad)?;
            if let Some(m) = self.finish(image, id, &subpix)? {
                out.push(m);
            }
        }
        Ok(())
    }

    /// Start a call: nothing unrefined, no time spent.
    pub(crate) fn begin(&mut self) {
        self.unrefined.clear();
        self.phases = Phases::default();
    }

    /// Count marker `id` as found and left out unrefined.
    pub(crate) fn leave_out(&mut self, id: u32) {
        self.unrefined.push(id);
    }

    pub(crate) fn phases_mut(&mut self) -> &mut Phases {
        &mut self.phases
    }

    /// cornerSubPix from `quad` (a marker's four corners, OpenCV's order).
    fn subpix(
        &mut self,
        image: &(impl ToInputArray + MatTraitConst),
        quad: &[Vector2<f64>; 4],
    ) -> Result<[Vector2<f64>; 4], VisionError> {
        let t = std::time::Instant::now();
        // cornerSubPix's window from the shortest side: a marker seen obliquely is
        // foreshortened across it, and a window wider than half a cell there is pulled by
        // pixels to a data cell's corner (BENCHMARKS.md, "Detection").
        let side =
            (0..4).map(|k| (quad[k] - quad[(k + 1) % 4]).norm()).fold(f64::INFINITY, f64::min);
        let win = ((self.win_cells * side / self.cells).round() as i32).clamp(2, self.win_max_px);
        self.quad.clear();
        for p in quad {
            self.quad.push(Point2f::new(p.x as f32, p.y as f32));
        }
        imgproc::corner_sub_pix(
            image,
            &mut self.quad,
            Size::new(win, win),
            Size::new(-1, -1),
            self.criteria,
        )?;
        let c = |k: usize| self.quad.get(k).map(|p| Vector2::new(p.x as f64, p.y as f64));
        let corners = [c(0)?, c(1)?, c(2)?, c(3)?];
        self.phases.subpix_ns += since(t);
        Ok(corners)
    }

    /// The marker `id` from its cornerSubPix corners: with edge refinement, its edge lines'
    /// intersections, or `None` (counted as unrefined) when its edges cannot all be located.
    pub(crate) fn finish(
        &mut self,
        image: &impl MatTraitConst,
        id: u32,
        subpix: &[Vector2<f64>; 4],
    ) -> Result<Option<DetectedMarker>, VisionError> {
        if !self.edge_refinement {
            return Ok(Some(DetectedMarker { id, corners: *subpix }));
        }
        let t = std::time::Instant::now();
        // A marker whose edges cannot all be located (a few pixels per cell, seen obliquely,
        // dimly lit) keeps cornerSubPix's corners, which on such markers are off by up to a
        // pixel, coherently over the marker and every frame at a station: far away that is
        // millimetres (BENCHMARKS.md, "Detection"). Not reported.
        let refined = edges::refine(&gray(image)?, subpix, self.cells);
        self.phases.edges_ns += since(t);
        Ok(match refined {
            Some(corners) => Some(DetectedMarker { id, corners }),
            None => {
                self.unrefined.push(id);
                None
            }
        })
    }
}
