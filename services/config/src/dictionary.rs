//! OpenCV's predefined ArUco dictionaries, as one enum: config parses a name into it once,
//! and the body model, the renderer's bitmaps and the detector all read the same value.

use std::fmt;

use serde::{Deserialize, Serialize};

/// Declares the enum and the list of its variants from one list of names.
macro_rules! dictionaries {
    ($($v:ident),* $(,)?) => {
        /// A predefined dictionary, in `cv::aruco::PREDEFINED_DICTIONARY_NAME` order (the
        /// discriminant is OpenCV's index).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
        #[serde(try_from = "String", into = "String")]
        pub enum MarkerDictionary {
            $($v),*
        }

        const ALL: &[MarkerDictionary] = &[$(MarkerDictionary::$v),*];
    };
}

dictionaries!(
    Dict4x4_50,
    Dict4x4_100,
    Dict4x4_250,
    Dict4x4_1000,
    Dict5x5_50,
    Dict5x5_100,
    Dict5x5_250,
    Dict5x5_1000,
    Dict6x6_50,
    Dict6x6_100,
    Dict6x6_250,
    Dict6x6_1000,
    Dict7x7_50,
    Dict7x7_100,
    Dict7x7_250,
    Dict7x7_1000,
    ArucoOriginal,
);

impl MarkerDictionary {
    /// OpenCV's index of the dictionary (`getPredefinedDictionary`).
    pub fn opencv_index(self) -> i32 {
        self as i32
    }

    /// Data bits per side of a marker (4 for DICT_4X4_*); the border adds one cell each side.
    pub fn bits(self) -> u32 {
        match self as usize {
            i @ 0..=15 => 4 + i as u32 / 4,
            _ => 5,
        }
    }

    /// Markers in the dictionary.
    pub fn size(self) -> usize {
        match self as usize {
            i @ 0..=15 => [50, 100, 250, 1000][i % 4],
            _ => 1024,
        }
    }

    /// The name OpenCV and config.yaml use, e.g. `DICT_4X4_50`.
    pub fn name(self) -> String {
        match self {
            MarkerDictionary::ArucoOriginal => "DICT_ARUCO_ORIGINAL".into(),
            d => format!("DICT_{0}X{0}_{1}", d.bits(), d.size()),
        }
    }
}

impl fmt::Display for MarkerDictionary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

impl TryFrom<String> for MarkerDictionary {
    type Error = String;

    fn try_from(name: String) -> Result<Self, String> {
        ALL.iter().copied().find(|d| d.name() == name).ok_or_else(|| {
            format!("{name} is not an OpenCV predefined dictionary (e.g. DICT_4X4_50)")
        })
    }
}

impl From<MarkerDictionary> for String {
    fn from(d: MarkerDictionary) -> String {
        d.name()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_parses_back_to_its_dictionary_in_opencvs_order() {
        for (i, &d) in ALL.iter().enumerate() {
            assert_eq!(d.opencv_index(), i as i32);
            assert_eq!(MarkerDictionary::try_from(d.name()), Ok(d));
        }
        let d = MarkerDictionary::Dict6x6_250;
        assert_eq!((d.name().as_str(), d.bits(), d.size()), ("DICT_6X6_250", 6, 250));
        assert_eq!(MarkerDictionary::ArucoOriginal.bits(), 5);
        assert!(MarkerDictionary::try_from("DICT_9X9_50".to_string()).is_err());
    }
}
