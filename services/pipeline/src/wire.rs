//! Conversions between the wire's plain `#[repr(C)]` messages and core's types, in one place:
//! poses, the row-major covariance, the frame metadata the filter steps on, and stamps.

use nalgebra::Vector3;
use testbed_config::Light;
use testbed_estimator::estimator::{Belief, Estimate, FrameMeta};
use testbed_estimator::mekf::{Mat9, State};
use testbed_ipc_types::{DetectionStats, FrameHeader, PoseEstimate, StageState, WirePose};
use testbed_scene::geometry::Pose;

pub fn to_wire(p: &Pose) -> WirePose {
    let (p, q) = p.to_arrays();
    WirePose { p, q }
}

pub fn from_wire(w: &WirePose) -> Pose {
    Pose::from_arrays(w.p, w.q)
}

/// The light a stage state reports.
pub fn light_of_state(s: &StageState) -> Light {
    Light { level: s.light_level, arm_rad: s.light_arm_rad, elevation_rad: s.light_elevation_rad }
}

/// The light a frame was taken under.
pub fn light_of_frame(h: &FrameHeader) -> Light {
    Light { level: h.light_level, arm_rad: h.light_arm_rad, elevation_rad: h.light_elevation_rad }
}

/// The 9 x 9 covariance as the wire carries it: row-major.
pub fn covariance_to_wire(c: &Mat9) -> [f64; 81] {
    let mut out = [0.0; 81];
    // nalgebra stores column-major: the transpose's storage is the row-major order.
    out.copy_from_slice(c.transpose().as_slice());
    out
}

pub fn covariance_from_wire(c: &[f64; 81]) -> Mat9 {
    Mat9::from_row_slice(c)
}

/// What the filter needs of a frame: its clock is the capture stamp.
pub fn frame_meta(h: &FrameHeader) -> FrameMeta {
    FrameMeta {
        seq: h.seq,
        station: h.station,
        t_s: h.stamps.captured_ns as f64 * 1e-9,
        stage_pose: from_wire(&h.truth),
        light: light_of_frame(h),
        turntable_rad: h.turntable_rad,
    }
}

/// The filter's belief a published estimate carries.
pub fn belief(e: &PoseEstimate) -> Belief {
    let pose = from_wire(&e.estimate);
    Belief {
        state: State { p: pose.p, v: Vector3::from(e.velocity), q: pose.q },
        cov: covariance_from_wire(&e.covariance),
    }
}

/// The wire message of an estimate for the frame of `header`.
pub fn pose_estimate(
    header: FrameHeader,
    e: &Estimate,
    detection: DetectionStats,
    index: u64,
) -> PoseEstimate {
    let (s, r) = (&e.belief.state, &e.report);
    PoseEstimate {
        header,
        estimate: to_wire(&s.pose()),
        velocity: [s.v.x, s.v.y, s.v.z],
        covariance: covariance_to_wire(&e.belief.cov),
        nis: r.nis,
        residual_rms_px: r.residual_rms_px,
        residual_rms_sigma: r.residual_rms_sigma,
        nis_dof: r.nis_dof,
        n_obs: r.n_obs,
        n_accepted: r.n_accepted,
        n_gated: r.n_gated,
        iterations: r.iterations,
        starvation: r.starvation,
        detection,
        coasted: r.coasted as u32,
        index,
    }
}

/// The wire stamps as the record's (same fields, CSV names).
pub fn row_stamps(s: &testbed_ipc_types::Stamps) -> testbed_estimator::record::Stamps {
    testbed_estimator::record::Stamps {
        t_captured_ns: s.captured_ns,
        t_published_ns: s.published_ns,
        t_detect_in_ns: s.detect_in_ns,
        t_detect_out_ns: s.detect_out_ns,
        t_estimate_in_ns: s.estimate_in_ns,
        t_estimate_out_ns: s.estimate_out_ns,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_covariance_travels_row_major_and_back() {
        let c = Mat9::from_fn(|i, j| (10 * i + j) as f64);
        let w = covariance_to_wire(&c);
        assert_eq!(w[1], 1.0); // row 0, column 1
        assert_eq!(w[9], 10.0); // row 1, column 0
        assert_eq!(covariance_from_wire(&w), c);
    }
}
