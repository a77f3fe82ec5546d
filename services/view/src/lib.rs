//! What Foxglove shows of the testbed: the camera image, the landmarks drawn on it by what
//! became of each, the estimated and the true camera pose, the rig as a 3D scene with the
//! position covariance's 3-sigma ellipsoid, and time series of error, NIS, landmark counts
//! and per-stage latency. One set of channels ([`topics::Topics`]) for both sinks: the live
//! WebSocket view (`testbed view`) and MCAP recordings (`testbed export --mcap`,
//! `testbed run --record-mcap`). docs/viewer.md is the user's page.

pub mod messages;
pub mod scene;
pub mod topics;

pub use foxglove;
