//! ArUco detection (OpenCV 4.6 contrib) with sub-pixel corner refinement.

use nalgebra::Vector2;
use opencv::aruco;
use opencv::core::{Mat, Point2f, Ptr, Vector};
use opencv::prelude::*;

use testbed_core::config::DetectorConfig;

use crate::markers::dictionary;
use crate::VisionError;

/// One detected marker: its id and its four corners in OpenCV's order (top-left, top-right,
/// bottom-right, bottom-left of the marker image), in the pixel convention of DESIGN.md
/// (OpenCV's: (0, 0) is the centre of the top-left pixel).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectedMarker {
    pub id: u32,
    pub corners: [Vector2<f64>; 4],
}

pub struct ArucoDetector {
    dictionary: Ptr<aruco::Dictionary>,
    params: Ptr<aruco::DetectorParameters>,
    corners: Vector<Vector<Point2f>>,
    ids: Vector<i32>,
    rejected: Vector<Vector<Point2f>>,
}

impl ArucoDetector {
    pub fn new(dictionary_name: &str, c: &DetectorConfig) -> Result<Self, VisionError> {
        let mut params = aruco::DetectorParameters::create()?;
        params.set_use_aruco3_detection(c.aruco3);
        params.set_corner_refinement_method(aruco::CORNER_REFINE_SUBPIX);
        params.set_corner_refinement_win_size(c.refine_win_size);
        params.set_corner_refinement_max_iterations(c.refine_max_iterations);
        params.set_corner_refinement_min_accuracy(c.refine_min_accuracy);
        params.set_adaptive_thresh_win_size_min(c.adaptive_thresh_win_min);
        params.set_adaptive_thresh_win_size_max(c.adaptive_thresh_win_max);
        params.set_adaptive_thresh_win_size_step(c.adaptive_thresh_win_step);
        params.set_min_marker_perimeter_rate(c.min_marker_perimeter_rate);
        Ok(ArucoDetector {
            dictionary: dictionary(dictionary_name)?,
            params,
            corners: Vector::new(),
            ids: Vector::new(),
            rejected: Vector::new(),
        })
    }

    /// Detect markers in a Mono8 image (typically a borrowed frame, see `frame::borrow_mono8`).
    pub fn detect(&mut self, image: &Mat, out: &mut Vec<DetectedMarker>) -> Result<(), VisionError> {
        out.clear();
        aruco::detect_markers(image, &self.dictionary, &mut self.corners, &mut self.ids, &self.params, &mut self.rejected)?;
        for (quad, id) in self.corners.iter().zip(self.ids.iter()) {
            if quad.len() != 4 || id < 0 {
                continue;
            }
            let c = |k: usize| quad.get(k).map(|p| Vector2::new(p.x as f64, p.y as f64));
            out.push(DetectedMarker { id: id as u32, corners: [c(0)?, c(1)?, c(2)?, c(3)?] });
        }
        Ok(())
    }
}
