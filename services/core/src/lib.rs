//! The testbed's pure core: config schema and validation, rotation helpers, the camera
//! model, the body and its landmark maps (fiducial and natural), ground-truth geometry of the rig, and the MEKF.
//! No IPC and no OpenCV, so it builds and tests in seconds.

pub mod association;
pub mod body;
pub mod camera;
pub mod config;
pub mod dictionary;
pub mod estimator;
pub mod geometry;
pub mod landmarks;
pub mod lighting;
pub mod map_coverage;
pub mod mekf;
pub mod natural_map;
pub mod record;
pub mod relief;
pub mod rig;
pub mod rig_fit;
pub mod surface;
pub mod truth;

pub use config::Config;
