//! The wire between the pipeline's processes: `#[repr(C)]`, `ZeroCopySend` messages that live
//! in iceoryx2 shared memory, and the service names. No logic: layouts are pinned by the tests
//! below (size, alignment, field offsets), so a change that would silently break a running
//! peer of another build fails here first.
//!
//! Conventions are docs/ARCHITECTURE.md's: SI units, positions in the body frame, quaternions Hamilton
//! (w, x, y, z) body -> camera, stamps CLOCK_MONOTONIC nanoseconds (system-wide, so any
//! subscriber can compute per-stage latency from one message).

use iceoryx2::prelude::ZeroCopySend;

/// Capacity of one observation batch (validated against the map size in config).
pub const MAX_OBSERVATIONS: usize = 1024;

/// CLOCK_MONOTONIC nanoseconds at each stage a frame passes; 0 where a stage did not run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::Stamps")]
pub struct Stamps {
    pub captured_ns: u64,
    pub published_ns: u64,
    pub detect_in_ns: u64,
    pub detect_out_ns: u64,
    pub estimate_in_ns: u64,
    pub estimate_out_ns: u64,
}

/// A pose on the wire: position (m) and Hamilton quaternion (w, x, y, z).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::WirePose")]
pub struct WirePose {
    pub p: [f64; 3],
    pub q: [f64; 4],
}

/// The user header of a frame on `frames` (the payload is the Mono8 pixels, row-major).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::FrameHeader")]
pub struct FrameHeader {
    pub seq: u64,
    pub station: u32,
    pub width: u32,
    pub height: u32,
    /// 1 when the stage reported settled at capture (frames are taken at rest).
    pub settled: u32,
    pub stamps: Stamps,
    /// The stage's ground truth at capture, carried so every downstream row has it.
    pub truth: WirePose,
    pub rail_m: f64,
    pub turntable_rad: f64,
    pub light_level: f64,
    /// Which attempt at its station the frame belongs to (1 first; a station redone after a
    /// daemon was restarted, or by a resumed run, takes the next).
    pub attempt: u32,
    /// The light arm's setting at capture (see `StageState`).
    pub light_arm_rad: f64,
    pub light_elevation_rad: f64,
}

/// One detected landmark: id (marker_id * 4 + corner on the fiducial path) and pixel.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::Observation")]
pub struct Observation {
    pub id: u32,
    pub u: f64,
    pub v: f64,
}

/// What the front end did on a frame. On the fiducial path, where association is by marker
/// id, only `unrefined` and the truth's `lit_in_view` / `shadowed_in_view` are counted. The
/// visibility prediction keeps two kinds of absence apart: `missed` landmarks were predicted
/// in view and looked for but not found; `not_predicted` ones were back-facing, occluded, out
/// of the image or in the light's shadow, and nobody looked.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::DetectionStats")]
pub struct DetectionStats {
    /// Map landmarks predicted in view.
    pub predicted: u32,
    /// Of those, the ones looked for this frame (carried tracks and matching windows).
    pub searched: u32,
    /// Looked for and not found.
    pub missed: u32,
    pub not_predicted: u32,
    /// Tracks of the previous frame that KLT or the prediction dropped.
    pub tracks_lost: u32,
    /// Associations made afresh this frame (not carried by KLT).
    pub new_tracks: u32,
    /// Simulator: associations the truth says are wrong (see natural.association.truth_tolerance_m).
    pub truth_mismatches: u32,
    /// 1 when the frame was associated without a prior (whole-map matching and PnP).
    pub global: u32,
    /// Fiducial path: corners of markers found but left out because their edges could not
    /// be located to sub-pixel (their cornerSubPix corners are biased by up to a pixel).
    pub unrefined: u32,
    /// Fiducial path: 1 when the whole frame was searched, 0 when its markers were tracked
    /// from the prior (`testbed_vision::guided`).
    pub searched_whole: u32,
    /// Landmarks of the map in view from the stage's truth pose (facing, inside the image,
    /// not hidden) and lit by the light...
    pub lit_in_view: u32,
    /// ... and in view but in shadow: cast by the relief or the pads, or past the terminator.
    pub shadowed_in_view: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::ObservationBatch")]
pub struct ObservationBatch {
    pub header: FrameHeader,
    pub count: u32,
    pub detection: DetectionStats,
    pub obs: [Observation; MAX_OBSERVATIONS],
}

impl Default for ObservationBatch {
    fn default() -> Self {
        ObservationBatch {
            header: FrameHeader::default(),
            count: 0,
            detection: DetectionStats::default(),
            obs: [Observation::default(); MAX_OBSERVATIONS],
        }
    }
}

impl ObservationBatch {
    pub fn observations(&self) -> &[Observation] {
        &self.obs[..(self.count as usize).min(MAX_OBSERVATIONS)]
    }

    /// Append one observation. A full batch refuses it: config validation keeps every
    /// detector's output within `MAX_OBSERVATIONS`, so reaching it is a fault to report,
    /// never a landmark to lose silently.
    pub fn push(&mut self, o: Observation) -> Result<(), BatchFull> {
        let slot = self.obs.get_mut(self.count as usize).ok_or(BatchFull)?;
        *slot = o;
        self.count += 1;
        Ok(())
    }
}

/// An observation that did not fit its batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchFull;

impl core::fmt::Display for BatchFull {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "an observation batch holds at most {MAX_OBSERVATIONS} landmarks")
    }
}

impl std::error::Error for BatchFull {}

/// The filter's output for one frame.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::PoseEstimate")]
pub struct PoseEstimate {
    pub header: FrameHeader,
    pub estimate: WirePose,
    pub velocity: [f64; 3],
    /// The 9 x 9 error-state covariance [dp, dv, dtheta], row-major.
    pub covariance: [f64; 81],
    pub nis: f64,
    pub residual_rms_px: f64,
    /// The same in units of each measurement's own sigma.
    pub residual_rms_sigma: f64,
    pub nis_dof: u32,
    pub n_obs: u32,
    pub n_accepted: u32,
    pub n_gated: u32,
    pub iterations: u32,
    /// Consecutive empty updates (0 after a good one).
    pub starvation: u32,
    /// The detector's account of the frame, passed through.
    pub detection: DetectionStats,
    /// 1 when the update was skipped because too few landmarks were predicted in view (a bald
    /// patch): the filter propagated without starvation inflation, nothing was wrong.
    pub coasted: u32,
    /// Estimates the estimator has published before this one: consecutive on the lossless
    /// channel, so an observer that fell behind counts what it lost from the gaps.
    pub index: u64,
}

impl Default for PoseEstimate {
    fn default() -> Self {
        PoseEstimate {
            header: FrameHeader::default(),
            estimate: WirePose::default(),
            velocity: [0.0; 3],
            covariance: [0.0; 81],
            nis: 0.0,
            residual_rms_px: 0.0,
            residual_rms_sigma: 0.0,
            nis_dof: 0,
            n_obs: 0,
            n_accepted: 0,
            n_gated: 0,
            iterations: 0,
            starvation: 0,
            detection: DetectionStats::default(),
            coasted: 0,
            index: 0,
        }
    }
}

/// What became of one landmark on one frame, for a viewer (`ViewedLandmark::status`).
pub mod landmark_status {
    /// Observed and used by the update.
    pub const ACCEPTED: u32 = 0;
    /// Observed, and left out by the gate (or the whole update starved).
    pub const GATED: u32 = 1;
    /// Predicted in view from the prior, and not observed (`u`, `v` are the prediction).
    pub const MISSED: u32 = 2;
}

/// One landmark of a frame as the filter saw it: where it was observed (or, `MISSED`,
/// predicted), where the prior predicted it (NaN where it did not project), and where it is
/// on the body, so a viewer needs no map.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::ViewedLandmark")]
pub struct ViewedLandmark {
    pub id: u32,
    pub status: u32,
    pub u: f64,
    pub v: f64,
    pub predicted_u: f64,
    pub predicted_v: f64,
    /// Body frame (m).
    pub position: [f64; 3],
}

/// The estimate daemon's account of a frame's landmarks, on `landmarks/observed` (drop
/// oldest, published only while something subscribes): observed ones first, in the batch's
/// order, then the missed ones.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::LandmarkView")]
pub struct LandmarkView {
    pub seq: u64,
    pub count: u32,
    /// Missed landmarks left out because the view was full.
    pub truncated: u32,
    pub landmarks: [ViewedLandmark; MAX_OBSERVATIONS],
}

impl Default for LandmarkView {
    fn default() -> Self {
        LandmarkView {
            seq: 0,
            count: 0,
            truncated: 0,
            landmarks: [ViewedLandmark::default(); MAX_OBSERVATIONS],
        }
    }
}

impl LandmarkView {
    /// Add one; false (and counted in `truncated`) when full.
    pub fn push(&mut self, l: ViewedLandmark) -> bool {
        match self.landmarks.get_mut(self.count as usize) {
            Some(slot) => {
                *slot = l;
                self.count += 1;
                true
            }
            None => {
                self.truncated += 1;
                false
            }
        }
    }

    pub fn landmarks(&self) -> &[ViewedLandmark] {
        &self.landmarks[..(self.count as usize).min(MAX_OBSERVATIONS)]
    }
}

/// Published by the stage daemon (history 1: a late subscriber gets the current state).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::StageState")]
pub struct StageState {
    pub station: u32,
    pub settled: u32,
    pub homed: u32,
    pub enabled: u32,
    pub rail_m: f64,
    pub turntable_rad: f64,
    pub light_level: f64,
    /// The camera pose from the homed step counts (what the rig knows; the CSV's truth).
    pub truth: WirePose,
    pub stamp_ns: u64,
    /// Simulated stage only: where the carriage and table really are, in the coordinates of
    /// `rail_m` and `turntable_rad` (they differ by homing, backlash and missed steps). The
    /// simulated camera renders from these; NaN on hardware.
    pub sim_rail_m: f64,
    pub sim_turntable_rad: f64,
    /// The light arm as last commanded: on the rig it has no motor, the operator set it when
    /// the supervisor asked (`StageCommand`).
    pub light_arm_rad: f64,
    pub light_elevation_rad: f64,
}

/// `stage/command` request. `kind` is one of the `STAGE_*` constants.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::StageCommand")]
pub struct StageCommand {
    pub kind: u32,
    pub station: u32,
    pub rail_m: f64,
    pub turntable_rad: f64,
    pub light_level: f64,
    /// Where the light arm is: the simulator moves it, the rig's daemon records it.
    pub light_arm_rad: f64,
    pub light_elevation_rad: f64,
}

pub const STAGE_HOME: u32 = 1;
/// Move rail and turntable, set the light, and report settled after the settle time.
pub const STAGE_GOTO: u32 = 2;
/// The station number of a move that serves no station: the stage parked, light off, while
/// the operator sets the light arm.
pub const STATION_PARKED: u32 = u32::MAX;
pub const STAGE_DISABLE: u32 = 3;

/// `capture/command` request: take `frames` frames at `station` (the stage is at rest there)
/// for `attempt` at the station (0 outside a sweep), numbered from `first_seq` or from the
/// daemon's own count, whichever is ahead: the supervisor numbers a sweep's frames, so a
/// restarted capture daemon never repeats a number, and a tool that sends 0 continues the
/// count.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::CaptureCommand")]
pub struct CaptureCommand {
    pub station: u32,
    pub frames: u32,
    pub attempt: u32,
    pub first_seq: u64,
}

/// The reply to either command: `REPLY_OK` or an error code (see `REPLY_*`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("testbed::Reply")]
pub struct Reply {
    pub code: u32,
    /// Frames published (capture), the station reached (stage), or for `STAGE_HOME` the
    /// drivers' phases where the slow passes stopped ([`HomePhases`]).
    pub value: u64,
}

/// The drivers' microstep phases where a homing's slow passes stopped, as a `STAGE_HOME`
/// reply carries them: what `testbed stage phase` collects to set `homing.trigger_phase`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HomePhases {
    pub rail: Option<u32>,
    pub turntable: Option<u32>,
}

impl HomePhases {
    /// Rail in the low 32 bits, turntable in the high; `u32::MAX` where a driver reports none.
    pub fn to_value(self) -> u64 {
        let bits = |p: Option<u32>| p.unwrap_or(u32::MAX) as u64;
        bits(self.rail) | bits(self.turntable) << 32
    }

    pub fn of_value(v: u64) -> Self {
        let phase = |bits: u32| (bits != u32::MAX).then_some(bits);
        HomePhases { rail: phase(v as u32), turntable: phase((v >> 32) as u32) }
    }
}

pub const REPLY_OK: u32 = 0;
pub const REPLY_OUT_OF_TRAVEL: u32 = 1;
pub const REPLY_NOT_HOMED: u32 = 2;
pub const REPLY_FAILED: u32 = 3;
pub const REPLY_HOMING_FAILED: u32 = 4;
/// A limit switch closed during a move: the axis stopped and lost its home.
pub const REPLY_LIMIT_TRIPPED: u32 = 5;

/// What a reply code means, for messages (the daemon's log has the details).
pub fn reply_meaning(code: u32) -> &'static str {
    match code {
        REPLY_OK => "ok",
        REPLY_OUT_OF_TRAVEL => "target outside the travel",
        REPLY_NOT_HOMED => "not homed",
        REPLY_FAILED => "failed",
        REPLY_HOMING_FAILED => "homing failed",
        REPLY_LIMIT_TRIPPED => "a limit switch closed during the move",
        _ => "unknown code",
    }
}

/// The service names of one pipeline: everything lives under `testbed/<domain>/`, so two
/// pipelines (or two tests) with different domains never share a service.
pub mod names {
    pub fn service(domain: &str, name: &str) -> String {
        format!("testbed/{domain}/{name}")
    }
    pub const FRAMES: &str = "frames";
    pub const OBSERVATIONS: &str = "observations";
    pub const ESTIMATES: &str = "estimates";
    /// The same estimates for observers attached by hand, bounded (drop oldest).
    pub const ESTIMATES_OBSERVED: &str = "estimates/observed";
    /// Each frame's landmarks as the filter saw them, for viewers (drop oldest).
    pub const LANDMARKS_OBSERVED: &str = "landmarks/observed";
    pub const STAGE_STATE: &str = "stage/state";
    pub const STAGE_COMMAND: &str = "stage/command";
    pub const CAPTURE_COMMAND: &str = "capture/command";
}

#[cfg(test)]
mod layout {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};

    #[test]
    fn home_phases_round_trip_with_and_without_a_phase() {
        for p in [
            HomePhases { rail: Some(0), turntable: Some(63) },
            HomePhases { rail: None, turntable: Some(5) },
            HomePhases { rail: Some(1023), turntable: None },
        ] {
            assert_eq!(HomePhases::of_value(p.to_value()), p);
        }
    }

    #[test]
    fn a_full_batch_refuses_what_it_cannot_hold() {
        let mut b = ObservationBatch::default();
        for id in 0..MAX_OBSERVATIONS as u32 {
            assert_eq!(b.push(Observation { id, u: 0.0, v: 0.0 }), Ok(()));
        }
        assert_eq!(b.push(Observation { id: 9999, u: 0.0, v: 0.0 }), Err(BatchFull));
        assert_eq!(b.observations().len(), MAX_OBSERVATIONS);
        assert_eq!(b.observations().last().map(|o| o.id), Some(MAX_OBSERVATIONS as u32 - 1));
    }

    #[test]
    fn a_full_landmark_view_counts_what_it_left_out() {
        let mut v = LandmarkView::default();
        for id in 0..MAX_OBSERVATIONS as u32 {
            assert!(v.push(ViewedLandmark { id, ..Default::default() }));
        }
        assert!(!v.push(ViewedLandmark::default()));
        assert_eq!((v.landmarks().len(), v.truncated), (MAX_OBSERVATIONS, 1));
        assert_eq!(size_of::<ViewedLandmark>(), 64);
        assert_eq!(offset_of!(ViewedLandmark, position), 40);
        assert_eq!(offset_of!(LandmarkView, landmarks), 16);
    }

    #[test]
    fn stamps_and_pose() {
        assert_eq!((size_of::<Stamps>(), align_of::<Stamps>()), (48, 8));
        assert_eq!(offset_of!(Stamps, estimate_out_ns), 40);
        assert_eq!((size_of::<WirePose>(), align_of::<WirePose>()), (56, 8));
        assert_eq!(offset_of!(WirePose, q), 24);
    }

    #[test]
    fn frame_header() {
        assert_eq!((size_of::<FrameHeader>(), align_of::<FrameHeader>()), (176, 8));
        assert_eq!(offset_of!(FrameHeader, station), 8);
        assert_eq!(offset_of!(FrameHeader, settled), 20);
        assert_eq!(offset_of!(FrameHeader, stamps), 24);
        assert_eq!(offset_of!(FrameHeader, truth), 72);
        assert_eq!(offset_of!(FrameHeader, rail_m), 128);
        assert_eq!(offset_of!(FrameHeader, light_level), 144);
        assert_eq!(offset_of!(FrameHeader, attempt), 152);
        assert_eq!(offset_of!(FrameHeader, light_arm_rad), 160);
    }

    #[test]
    fn observations() {
        assert_eq!((size_of::<Observation>(), align_of::<Observation>()), (24, 8));
        assert_eq!(offset_of!(Observation, u), 8);
        assert_eq!(offset_of!(ObservationBatch, count), 176);
        assert_eq!((size_of::<DetectionStats>(), align_of::<DetectionStats>()), (48, 4));
        assert_eq!(offset_of!(ObservationBatch, detection), 180);
        assert_eq!(offset_of!(ObservationBatch, obs), 232);
        assert_eq!(size_of::<ObservationBatch>(), 232 + 24 * MAX_OBSERVATIONS);
    }

    #[test]
    fn estimate_stage_and_commands() {
        assert_eq!(offset_of!(PoseEstimate, estimate), 176);
        assert_eq!(offset_of!(PoseEstimate, covariance), 256);
        assert_eq!(offset_of!(PoseEstimate, nis), 904);
        assert_eq!(
            (offset_of!(PoseEstimate, detection), offset_of!(PoseEstimate, coasted)),
            (952, 1000)
        );
        assert_eq!(offset_of!(PoseEstimate, index), 1008);
        assert_eq!(size_of::<PoseEstimate>(), 1016);
        assert_eq!(
            (
                size_of::<StageState>(),
                offset_of!(StageState, truth),
                offset_of!(StageState, stamp_ns),
                offset_of!(StageState, sim_turntable_rad),
                offset_of!(StageState, light_elevation_rad)
            ),
            (136, 40, 96, 112, 128)
        );
        assert_eq!((size_of::<StageCommand>(), offset_of!(StageCommand, rail_m)), (48, 8));
        assert_eq!(offset_of!(StageCommand, light_elevation_rad), 40);
        assert_eq!((size_of::<CaptureCommand>(), size_of::<Reply>()), (24, 16));
        assert_eq!(offset_of!(CaptureCommand, first_seq), 16);
    }

    #[test]
    fn service_names_live_under_the_domain() {
        assert_eq!(names::service("t42", names::STAGE_STATE), "testbed/t42/stage/state");
    }
}
