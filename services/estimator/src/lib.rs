//! The estimator, pure Rust (no IPC, no OpenCV):
//!
//! - `mekf`: the multiplicative EKF (iterated update, chi-square gating, starvation recovery,
//!   the covariance floor) and its noise models.
//! - `association`: natural features to map landmarks.
//! - `estimator`: the one filter step the estimate daemon, the natural detector's prior and
//!   the in-process direct run all call.
//! - `shared_off_survey`: what a frame's natural landmarks share off their map's survey, as
//!   a consider term on the pose.
//! - `record`: run.csv's rows, estimate and truth side by side.

pub mod association;
pub mod estimator;
pub mod mekf;
pub mod record;
pub mod shared_off_survey;
