//! Camera calibration with a ChArUco board (OpenCV 4.6 contrib): the board's image for
//! printing and rendering, corner detection in a view, and the intrinsics from a set of views.

use opencv::aruco;
use opencv::core::{Mat, Point2f, Ptr, Size, Vector};
use opencv::prelude::*;
use testbed_config::CharucoBoardConfig;

use crate::markers::dictionary;
use crate::VisionError;

pub struct Charuco {
    board: Ptr<aruco::CharucoBoard>,
    dictionary: Ptr<aruco::Dictionary>,
    params: Ptr<aruco::DetectorParameters>,
    pub spec: CharucoBoardConfig,
}

/// The ChArUco corners found in one view (sub-pixel, OpenCV's interpolation and refinement).
#[derive(Debug, Clone, Default)]
pub struct View {
    pub corners: Vector<Point2f>,
    pub ids: Vector<i32>,
}

/// Intrinsics as `calibrateCameraCharuco` gives them, in the config's terms.
#[derive(Debug, Clone, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// k1, k2, p1, p2, k3.
    pub dist: [f64; 5],
    /// Reprojection RMS over every corner of every view (px).
    pub rms_px: f64,
}

impl Charuco {
    pub fn new(spec: &CharucoBoardConfig) -> Result<Self, VisionError> {
        let dict = dictionary(spec.dictionary)?;
        let board = aruco::CharucoBoard::create(
            spec.squares_x as i32,
            spec.squares_y as i32,
            spec.square_m as f32,
            spec.marker_m as f32,
            &dict,
        )?;
        Ok(Charuco {
            board,
            dictionary: dict,
            params: aruco::DetectorParameters::create()?,
            spec: spec.clone(),
        })
    }

    /// The board's image at `px_per_square`, no margin: texel (0, 0) is the board's corner.
    pub fn image(&mut self, px_per_square: usize) -> Result<(Vec<u8>, usize, usize), VisionError> {
        let (w, h) = (
            self.spec.squares_x as usize * px_per_square,
            self.spec.squares_y as usize * px_per_square,
        );
        let mut img = Mat::default();
        self.board.draw(Size::new(w as i32, h as i32), &mut img, 0, 1)?;
        Ok((img.data_bytes()?.to_vec(), w, h))
    }

    /// ChArUco corners in a Mono8 image (`None` for no marker found).
    pub fn detect(
        &self,
        image: &(impl opencv::core::ToInputArray + MatTraitConst),
    ) -> Result<View, VisionError> {
        let (mut corners, mut ids, mut rejected) = (
            Vector::<Vector<Point2f>>::new(),
            Vector::<i32>::new(),
            Vector::<Vector<Point2f>>::new(),
        );
        aruco::detect_markers(
            image,
            &self.dictionary,
            &mut corners,
            &mut ids,
            &self.params,
            &mut rejected,
        )?;
        let mut view = View::default();
        if !ids.is_empty() {
            aruco::interpolate_corners_charuco_def(
                &corners,
                &ids,
                image,
                &self.board,
                &mut view.corners,
                &mut view.ids,
            )?;
        }
        Ok(view)
    }

    /// Intrinsics and distortion from views (each with enough corners).
    pub fn calibrate(
        &self,
        views: &[View],
        width: u32,
        height: u32,
    ) -> Result<Intrinsics, VisionError> {
        let corners: Vector<Vector<Point2f>> = views.iter().map(|v| v.corners.clone()).collect();
        let ids: Vector<Vector<i32>> = views.iter().map(|v| v.ids.clone()).collect();
        let (mut k, mut d) = (Mat::default(), Mat::default());
        let rms = aruco::calibrate_camera_charuco_def(
            &corners,
            &ids,
            &self.board,
            Size::new(width as i32, height as i32),
            &mut k,
            &mut d,
        )?;
        let at =
            |m: &Mat, r: i32, c: i32| -> Result<f64, VisionError> { Ok(*m.at_2d::<f64>(r, c)?) };
        let dv = |i: i32| -> Result<f64, VisionError> {
            if (d.total() as i32) > i {
                Ok(*d.at::<f64>(i)?)
            } else {
                Ok(0.0)
            }
        };
        Ok(Intrinsics {
            fx: at(&k, 0, 0)?,
            fy: at(&k, 1, 1)?,
            cx: at(&k, 0, 2)?,
            cy: at(&k, 1, 2)?,
            dist: [dv(0)?, dv(1)?, dv(2)?, dv(3)?, dv(4)?],
            rms_px: rms,
        })
    }
}

/// Which cells of a 4 x 4 grid over the image hold a detected corner.
fn cells(corners: &[(f32, f32)], width: u32, height: u32) -> [bool; 16] {
    let mut cells = [false; 16];
    for (x, y) in corners {
        let (i, j) = (((x / width as f32) * 4.0) as usize, ((y / height as f32) * 4.0) as usize);
        cells[j.min(3) * 4 + i.min(3)] = true;
    }
    cells
}

/// Coverage feedback for a set of views: the fraction of a 4 x 4 grid over the image that
/// holds corners, and the image corners still bare (where distortion is largest and a
/// calibration most needs corners).
pub fn coverage(corners: &[(f32, f32)], width: u32, height: u32) -> String {
    let c = cells(corners, width, height);
    let missing: Vec<&str> =
        [(0, "top-left"), (3, "top-right"), (12, "bottom-left"), (15, "bottom-right")]
            .iter()
            .filter(|(k, _)| !c[*k])
            .map(|(_, n)| *n)
            .collect();
    let covered = c.iter().filter(|x| **x).count() as f64 / 16.0 * 100.0;
    if missing.is_empty() {
        format!("image coverage {covered:.0}%")
    } else {
        format!(
            "image coverage {covered:.0}%; no corners yet at the {} of the image",
            missing.join(", ")
        )
    }
}
