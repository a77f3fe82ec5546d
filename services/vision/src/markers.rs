//! Marker bit patterns from OpenCV's predefined dictionaries, for the renderer and the prints.

use opencv::aruco;
use opencv::core::{Mat, Ptr};
use opencv::prelude::*;

use testbed_config::MarkerDictionary;
use testbed_scene::body::MarkerBitmap;

use crate::VisionError;

/// The OpenCV dictionary.
pub fn dictionary(d: MarkerDictionary) -> Result<Ptr<aruco::Dictionary>, VisionError> {
    Ok(aruco::get_predefined_dictionary_i32(d.opencv_index())?)
}

/// Bitmaps of markers 0..count: one pixel per cell, border included.
pub fn marker_bitmaps(d: MarkerDictionary, count: usize) -> Result<Vec<MarkerBitmap>, VisionError> {
    let dict = dictionary(d)?;
    let side = d.bits() as usize + 2;
    (0..count)
        .map(|id| {
            let mut img = Mat::default();
            aruco::draw_marker(&dict, id as i32, side as i32, &mut img, 1)?;
            let bytes = img.data_bytes()?;
            Ok(MarkerBitmap { side, cells: bytes.iter().map(|&b| b > 127).collect() })
        })
        .collect()
}
