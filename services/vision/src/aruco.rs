//! ArUco detection (OpenCV 4.6 contrib) with sub-pixel corner refinement.

use nalgebra::Vector2;
use opencv::aruco;
use opencv::core::{Point2f, Ptr, Size, TermCriteria, TermCriteria_Type, ToInputArray, Vector};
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

pub struct ArucoDetector {
    dictionary: Ptr<aruco::Dictionary>,
    params: Ptr<aruco::DetectorParameters>,
    /// Cells across a marker, border included.
    cells: f64,
    win_cells: f64,
    win_max_px: i32,
    criteria: TermCriteria,
    edge_refinement: bool,
    unrefined: u32,
    quad: Vector<Point2f>,
    corners: Vector<Vector<Point2f>>,
    ids: Vector<i32>,
    rejected: Vector<Vector<Point2f>>,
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
            unrefined: 0,
            quad: Vector::new(),
            corners: Vector::new(),
            ids: Vector::new(),
            rejected: Vector::new(),
        })
    }

    /// Markers of the last `detect` left out because their edges could not be refined.
    pub fn unrefined(&self) -> u32 {
        self.unrefined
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
        let gray = Gray {
            bytes: image.data_bytes()?,
            width: image.cols() as usize,
            height: image.rows() as usize,
        };
        out.clear();
        self.unrefined = 0;
        aruco::detect_markers(
            image,
            &self.dictionary,
            &mut self.corners,
            &mut self.ids,
            &self.params,
            &mut self.rejected,
        )?;
        for (quad, id) in self.corners.iter().zip(self.ids.iter()) {
            if quad.len() != 4 || id < 0 {
                continue;
            }
            let sides = (0..4)
                .map(|k| -> Result<f64, VisionError> {
                    let (a, b) = (quad.get(k)?, quad.get((k + 1) % 4)?);
                    Ok(((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt() as f64)
                })
                .collect::<Result<Vec<f64>, VisionError>>()?;
            // cornerSubPix's window from the shortest side: a marker seen obliquely is
            // foreshortened across it, and a window wider than half a cell there is pulled by
            // pixels to a data cell's corner (BENCHMARKS.md, "Detection").
            let side = sides.iter().copied().fold(f64::INFINITY, f64::min);
            let win =
                ((self.win_cells * side / self.cells).round() as i32).clamp(2, self.win_max_px);
            self.quad.clear();
            for p in quad.iter() {
                self.quad.push(p);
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
            let corners = if self.edge_refinement {
                // A marker whose edges cannot all be located (a few pixels per cell, seen
                // obliquely, dimly lit) keeps cornerSubPix's corners, which on such markers are
                // off by up to a pixel, coherently over the marker and every frame at a
                // station: far away that is millimetres (BENCHMARKS.md, "Detection"). Not reported.
                match edges::refine(&gray, &corners, self.cells) {
                    Some(c) => c,
                    None => {
                        self.unrefined += 1;
                        continue;
                    }
                }
            } else {
                corners
            };
            out.push(DetectedMarker { id: id as u32, corners });
        }
        Ok(())
    }
}
