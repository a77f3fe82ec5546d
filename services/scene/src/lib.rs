//! The scene as the software models it, pure Rust (no IPC, no OpenCV):
//!
//! - `geometry`: rotations, the exponential map, poses.
//! - `camera`: the pinhole camera with OpenCV's distortion, and its projection's Jacobian.
//! - `ellipsoid`, `pads`, `relief`, `surface`, `body`: the tri-axial ellipsoid, the marker pads
//!   on it, the craters and boulders of its relief, its surface maps, and the body they make.
//! - `landmarks`, `natural_map`, `map_coverage`, `patch_views`: the fiducial landmark map, the
//!   natural map, what its survey covered and which of its survey views a frame aligns against.
//! - `lighting`: the light's geometry in the body frame, and what a frame's truth sees lit.
//! - `rig`, `truth`, `rig_fit`: the camera pose from the stage state, the truth's own
//!   uncertainty, and the rig calibration's fit.
//!
//! Modules depend on each other in one direction only: geometry and camera first, the rig
//! and the fit last.

pub mod body;
pub mod camera;
pub mod ellipsoid;
pub mod geometry;
pub mod landmarks;
pub mod lighting;
pub mod map_coverage;
pub mod natural_map;
pub mod pads;
pub mod patch_views;
pub mod relief;
pub mod rig;
pub mod rig_fit;
pub mod surface;
pub mod truth;
