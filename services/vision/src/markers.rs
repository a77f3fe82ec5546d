//! Marker bit patterns from OpenCV's predefined dictionaries, for the renderer and the prints.

use opencv::aruco;
use opencv::core::{Mat, Ptr};
use opencv::prelude::*;

use testbed_core::body::{dictionary_bits, MarkerBitmap};

use crate::VisionError;

const NAMES: [&str; 17] = [
    "DICT_4X4_50",
    "DICT_4X4_100",
    "DICT_4X4_250",
    "DICT_4X4_1000",
    "DICT_5X5_50",
    "DICT_5X5_100",
    "DICT_5X5_250",
    "DICT_5X5_1000",
    "DICT_6X6_50",
    "DICT_6X6_100",
    "DICT_6X6_250",
    "DICT_6X6_1000",
    "DICT_7X7_50",
    "DICT_7X7_100",
    "DICT_7X7_250",
    "DICT_7X7_1000",
    "DICT_ARUCO_ORIGINAL",
];

/// The OpenCV dictionary for a config name (cv::aruco::PREDEFINED_DICTIONARY_NAME order).
pub fn dictionary(name: &str) -> Result<Ptr<aruco::Dictionary>, VisionError> {
    let index = NAMES
        .iter()
        .position(|n| *n == name)
        .ok_or_else(|| VisionError::Dictionary(name.into()))?;
    Ok(aruco::get_predefined_dictionary_i32(index as i32)?)
}

/// Bitmaps of markers 0..count: one pixel per cell, border included.
pub fn marker_bitmaps(name: &str, count: usize) -> Result<Vec<MarkerBitmap>, VisionError> {
    let dict = dictionary(name)?;
    let side =
        dictionary_bits(name).ok_or_else(|| VisionError::Dictionary(name.into()))? as usize + 2;
    (0..count)
        .map(|id| {
            let mut img = Mat::default();
            aruco::draw_marker(&dict, id as i32, side as i32, &mut img, 1)?;
            let bytes = img.data_bytes()?;
            Ok(MarkerBitmap { side, cells: bytes.iter().map(|&b| b > 127).collect() })
        })
        .collect()
}
