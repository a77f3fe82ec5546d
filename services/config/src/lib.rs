//! `config.yaml`: one typed struct, parsed once and validated once.
//!
//! Every error names the file, the YAML path of the offending field, its value and why it is
//! rejected, before any process starts or any pin moves. Unknown keys are errors (a typo must
//! not silently fall back to a default).

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use crate::dictionary::MarkerDictionary;
pub use crate::light::Light;
use check::Validator;

pub use check::MAX_STEP_RATE_HZ;

mod check;
mod dictionary;
pub mod edit;
mod light;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub camera: CameraConfig,
    pub body: BodyConfig,
    pub stage: StageConfig,
    pub light: LightConfig,
    pub estimator: EstimatorConfig,
    pub run: RunConfig,
    pub simulator: SimulatorConfig,
    pub detector: DetectorConfig,
    pub natural: NaturalConfig,
    pub capture: CaptureConfig,
    pub calibration: CalibrationConfig,
    pub ipc: IpcConfig,
}

/// Camera calibration (calibration step 1): the ChArUco board and what a usable set of views is.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CalibrationConfig {
    pub board: CharucoBoardConfig,
    /// A view counts only with at least this many ChArUco corners found.
    pub min_corners: u32,
    pub min_views: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CharucoBoardConfig {
    pub squares_x: u32,
    pub squares_y: u32,
    /// Side of a chessboard square and of the marker inside a white square (m), as printed.
    pub square_m: f64,
    pub marker_m: f64,
    pub dictionary: MarkerDictionary,
}

/// The rig's camera sources.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CaptureConfig {
    pub rpicam: RpicamConfig,
    pub v4l2: V4l2Config,
}

/// Any V4L2 camera (a webcam) through OpenCV, at `camera.width_px` x `camera.height_px`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct V4l2Config {
    /// N of /dev/videoN.
    pub device: u32,
    pub framerate: f64,
    /// Frames thrown away after each capture request (the driver queues a few).
    pub discard_frames: u32,
}

/// `rpicam-vid` in raw YUV420 mode at `camera.width_px` x `camera.height_px`, exposure, gain
/// and white balance fixed (repeatable frames: no auto exposure between stations).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RpicamConfig {
    /// The program (a stand-in in tests).
    pub command: String,
    /// Appended to the generated arguments.
    pub extra_args: Vec<String>,
    pub framerate: f64,
    pub shutter_us: u32,
    pub analogue_gain: f64,
    /// Frames thrown away after each capture request: the camera streams continuously, so the
    /// first frames out of the pipe may have been exposed while the stage was moving.
    pub discard_frames: u32,
    /// The lens and sensor mode, locked: the Camera Module 3 focuses by itself otherwise, and
    /// a lens that moves changes the focal length the intrinsics hold (a 1% focal length
    /// error is a 1% range bias). Optional (older configs get the shipped values).
    #[serde(default)]
    pub lock: LensLock,
}

/// What the intrinsics hold at: the lens position (dioptres, 1 / focus distance in m;
/// rpicam-vid `--lens-position` with `--autofocus-mode manual`) and the sensor mode (rpicam-vid
/// `--mode`, width:height:bit-depth:packing).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LensLock {
    pub lens_position: f64,
    pub mode: String,
}

impl Default for LensLock {
    /// Focused at 0.4 m, the sweep's middle; the 1536 x 864 mode of the camera block.
    fn default() -> Self {
        LensLock { lens_position: 2.5, mode: "1536:864:10:P".into() }
    }
}

impl std::fmt::Display for LensLock {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "lens position {} dioptres, mode {}", self.lens_position, self.mode)
    }
}

/// OpenCV ArUco detector parameters (cv::aruco::DetectorParameters in 4.6).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DetectorConfig {
    /// ArUco3 detection: faster candidate search, tuned for markers that are not tiny.
    pub aruco3: bool,
    /// Sub-pixel corner refinement (cornerSubPix): window half-size as a fraction of the
    /// marker's cell size in the image (under 1, or the window reaches the next edge), its cap
    /// in pixels, iterations and accuracy (px).
    pub refine_win_cells: f64,
    pub refine_win_max_px: i32,
    /// Then refine corners as intersections of sub-pixel edge lines (removes cornerSubPix's
    /// inward bias at convex corners).
    pub edge_refinement: bool,
    pub refine_max_iterations: i32,
    pub refine_min_accuracy: f64,
    pub adaptive_thresh_win_min: i32,
    pub adaptive_thresh_win_max: i32,
    pub adaptive_thresh_win_step: i32,
    /// Smallest marker perimeter, as a fraction of the image's larger side.
    pub min_marker_perimeter_rate: f64,
    /// Prior-guided detection (testbed_vision::guided): between whole-frame searches the
    /// markers found are tracked from the filter's prior. The whole frame is searched at a
    /// station's first frame, when a tracked marker is lost, and at least every
    /// `search_every` frames, within the body's predicted image (1: the whole image at every
    /// frame, no guidance).
    #[serde(default = "default_search_every")]
    pub search_every: u32,
    /// A prior whose predicted corners are more uncertain than this (px, 3 sigma) does not
    /// guide: cornerSubPix converges from within about half its window.
    #[serde(default = "default_guide_max_px")]
    pub guide_max_px: f64,
}

fn default_min_accepted_wide_prior() -> u32 {
    8
}

fn default_wide_prior_attitude_deg() -> f64 {
    1.0
}

fn default_search_every() -> u32 {
    20
}

fn default_guide_max_px() -> f64 {
    1.0
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub distortion: DistortionConfig,
    /// For reference only (fx sets the field of view); checked against fx within 1 degree.
    pub hfov_deg: f64,
    /// The lens and mode these intrinsics were calibrated at (`calibrate solve --write`
    /// records `capture.rpicam.lock`); absent or null for placeholder or simulated ones.
    #[serde(default)]
    pub calibrated_at: Option<LensLock>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DistortionConfig {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BodyConfig {
    /// Ellipsoid semi-axes along body x, y, z (m). Body z is the turntable axis.
    pub semi_axes_m: [f64; 3],
    /// OpenCV predefined dictionary name, e.g. DICT_4X4_50.
    pub marker_dictionary: MarkerDictionary,
    /// Side of the black marker square (m), border included, quiet zone excluded.
    pub marker_size_m: f64,
    /// White margin around each marker, in marker cells (OpenCV 4.6 needs at least 1).
    pub quiet_zone_cells: u32,
    pub placement: PlacementConfig,
}

impl BodyConfig {
    /// Side of a pad: the marker (data bits plus a one-cell black border) and its white quiet
    /// zone.
    pub fn pad_side(&self) -> f64 {
        let cell = self.marker_size_m / (self.marker_dictionary.bits() as f64 + 2.0);
        self.marker_size_m + 2.0 * self.quiet_zone_cells as f64 * cell
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlacementConfig {
    pub count: u32,
    pub seed: u64,
    /// Minimum distance between pad centres (m); pads must not overlap.
    pub min_separation_m: f64,
    /// 0 places markers uniformly over the surface; toward 1 they crowd the side that
    /// `dense_direction` points to, so feature density is deliberately uneven.
    pub density_bias: f64,
    pub dense_direction: [f64; 3],
    pub bald_patch: BaldPatchConfig,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BaldPatchConfig {
    /// Direction from the body centre to the patch centre (body frame, any length).
    pub direction: [f64; 3],
    /// Angular radius of the patch about that direction.
    pub half_angle_deg: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    pub rail: AxisConfig,
    pub turntable: AxisConfig,
    pub geometry: StageGeometry,
    /// Time after the last step before the stage reports settled.
    pub settle_s: f64,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Driver {
    A4988,
    Drv8825,
    Tmc2209,
}

/// How every commanded position is reached. `positive` / `negative`: the last leg always runs
/// that way, long enough (the overshoot) to take the backlash up on the same side, so backlash
/// drops out of the ground truth. `direct`: straight there, for measuring the backlash itself.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Approach {
    Positive,
    Negative,
    Direct,
}

/// One stepper axis. Linear axes (the rail) use metres; the turntable uses the same fields in
/// radians of table rotation (`unit_per_rev` is the table rotation per motor revolution).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AxisConfig {
    pub driver: Driver,
    pub steps_per_rev: u32,
    pub microsteps: u32,
    /// Rail: lead of the screw (or belt travel) per motor revolution (m). Turntable: table
    /// rotation per motor revolution (rad), i.e. 2 pi / gear ratio.
    pub unit_per_rev: f64,
    /// Soft limits: commanded positions in [0, travel]. Position 0 lies `homing.backoff` beyond
    /// the home switch's trip point (where homing leaves the axis).
    pub travel: f64,
    pub max_speed: f64,
    pub acceleration: f64,
    /// Expected (or measured) backlash; the approach overshoot must exceed it.
    pub backlash: f64,
    /// Expected repeatable errors of the drive (the truth's budget); measured on the rig.
    #[serde(default)]
    pub drive_error: DriveErrorConfig,
    pub homing: HomingConfig,
    pub approach: ApproachConfig,
    pub pins: AxisPins,
    /// The TMC2209's single-wire UART, from which the rig reads the driver's microstep
    /// counter for stepper-phase homing (`homing.trigger_phase`).
    #[serde(default)]
    pub uart: Option<UartConfig>,
}

/// What the drive repeats wherever it goes, as amplitudes (the truth's budget): the motor's
/// microstep positions are off their nominal angles by a fraction of a full step, repeating
/// every full step, and the reduction (screw, worm) by an error that repeats every motor
/// revolution. Neither depends on homing, so neither is removed by it; measure both on the
/// rig (README, "The stage and its truth").
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct DriveErrorConfig {
    /// Amplitude of the microstep position error, as a fraction of a full step.
    pub microstep: f64,
    /// Amplitude of the error repeating once per motor revolution (axis units).
    pub per_motor_rev: f64,
}

/// A TMC2209's UART: the device the Pi reaches it on and its address (MS1/MS2).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct UartConfig {
    pub device: PathBuf,
    pub address: u8,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct HomingConfig {
    /// Fast seek toward the switch, then back off by `backoff`, then re-approach slowly: the
    /// switch's trip point moves with approach speed, so only the slow trip defines zero.
    pub seek_speed: f64,
    pub slow_speed: f64,
    pub backoff: f64,
    pub timeout_s: f64,
    /// Give up (switch never tripped) after this much travel toward the switch.
    pub max_travel: f64,
    /// Limit input debounce (rppal interrupt debounce).
    pub debounce_s: f64,
    /// Stepper-phase homing (Klipper's endstop phase): the driver's microstep phase, in
    /// [0, 4 x microsteps), at which the slow pass stops on the switch (`testbed stage phase`
    /// measures it). Set, zero is the position of that phase nearest the stop: the motor's
    /// phases are fixed to its stator, so the switch's scatter, which is far less than the
    /// four full steps of a phase cycle, no longer moves zero. Null: zero is where the switch
    /// stops the axis, to within a microstep and the switch's scatter.
    #[serde(default)]
    pub trigger_phase: Option<u32>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ApproachConfig {
    pub direction: Approach,
    /// Length of the last leg when the move runs against the approach direction.
    pub overshoot: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AxisPins {
    pub step: u8,
    pub dir: u8,
    pub enable: u8,
    pub limit: u8,
}

/// Where the camera sits relative to the body; see `rig.rs` for the derivation that uses it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StageGeometry {
    /// Unit vector (rig frame) from the body toward the camera along the rail.
    pub rail_axis: [f64; 3],
    /// Stand-off of the optical centre along `rail_axis` when the rail is homed (m).
    pub rail_zero_m: f64,
    /// Optical centre's offset from the rail line through the body origin (rig frame, m).
    pub mount_offset_m: [f64; 3],
    /// 1-sigma uncertainty of each mount_offset component as measured (the error budget).
    pub mount_offset_sigma_m: f64,
    /// Small rotation of the camera from its nominal mounting (rotation vector, degrees).
    pub mount_rotation_deg: [f64; 3],
    /// Rig "up": the camera's image rows run down along -up.
    pub up_axis: [f64; 3],
    /// Turntable rotation axis (rig frame) and a point on it (m).
    pub turntable_axis: [f64; 3],
    pub turntable_pivot_m: [f64; 3],
    /// The table's angle error that repeats once per table revolution (the reduction's wheel
    /// off its bearing's centre), `[a, b]` in deg: at a reading `theta` the table stands at
    /// `theta + a (cos theta - 1) + b sin theta` (zero at the homed angle, which the zero
    /// already holds). `calibrate rig` fits it.
    #[serde(default)]
    pub turntable_error_deg: [f64; 2],
    /// How large that error may be before it is calibrated (deg, amplitude): the budget's.
    #[serde(default)]
    pub turntable_error_sigma_deg: f64,
    /// How well the rig's angles are known by hand, per axis (deg): the camera's mounting and
    /// the rail's and the table's axes. The budget's until `calibrate rig` measures them.
    #[serde(default)]
    pub angle_sigma_deg: f64,
    /// What `testbed calibrate rig --write` fitted these values from; absent: measured by
    /// hand (the budget then uses `mount_offset_sigma_m` and `turntable_error_sigma_deg`).
    #[serde(default)]
    pub calibrated: Option<RigCalibration>,
}

/// The record a rig calibration leaves beside the geometry it wrote.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RigCalibration {
    /// When (UTC, RFC 3339) and from which views (the calibration's directory).
    pub at: String,
    pub views: String,
    /// The largest 1-sigma camera position the fitted geometry leaves at any view of the
    /// calibration sweep (m): the truth's geometry term in `stage budget`.
    pub position_sigma_m: f64,
    /// The same for the camera's attitude (deg).
    pub attitude_sigma_deg: f64,
    /// Reprojection RMS of the fit (px).
    pub rms_px: f64,
    /// The camera position's 1-sigma at the run's nearest and farthest stations (m), and the
    /// attitude's largest there (deg): the truth's geometry term per station. Absent (a
    /// record written before them): the largest values stand in.
    #[serde(default)]
    pub station_position_sigma_m: Option<[f64; 2]>,
    #[serde(default)]
    pub station_attitude_sigma_deg: Option<f64>,
}

/// The simulated rig as it was really built: the renderer and the direct simulator put the
/// camera where this geometry says, while the stage's truth uses `stage.geometry` (what the
/// rig believes), so a run shows what an uncalibrated rig does. Absent or null: the rig is
/// exactly as believed. Up is shared with `stage.geometry` (a convention, not a part).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AsBuilt {
    pub rail_axis: [f64; 3],
    pub rail_zero_m: f64,
    pub mount_offset_m: [f64; 3],
    pub mount_rotation_deg: [f64; 3],
    pub turntable_axis: [f64; 3],
    pub turntable_pivot_m: [f64; 3],
    /// The table's once-per-revolution angle error as built (`stage.geometry.turntable_error_deg`).
    #[serde(default)]
    pub turntable_error_deg: [f64; 2],
    /// The drives as built: what the simulated stage's motors and reductions repeat.
    #[serde(default)]
    pub drive: BuiltDrives,
}

/// Both axes' drives as built.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct BuiltDrives {
    #[serde(default)]
    pub rail: BuiltDrive,
    #[serde(default)]
    pub turntable: BuiltDrive,
}

/// One drive's repeatable errors as built, each a harmonic `[a, b]`: `a cos phi + b sin phi`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct BuiltDrive {
    /// The microstep position error, in full steps, over the phase of each full step.
    #[serde(default)]
    pub microstep: [f64; 2],
    /// The reduction's error in axis units, over the motor's turn.
    #[serde(default)]
    pub per_motor_rev: [f64; 2],
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LightConfig {
    /// Moved to `run.light_arm_deg` (a sweep axis): read only to say so.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arm_angle_deg: Option<f64>,
    /// Moved to `run.light_elevation_deg` (a sweep axis): read only to say so.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub elevation_deg: Option<f64>,
    /// Distance from the body centre to the LED panel (m).
    pub distance_m: f64,
    pub pwm_frequency_hz: f64,
    pub pwm_pin: u8,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EstimatorConfig {
    /// 1-sigma pixel noise per axis of a landmark seen face-on. Measure it (`calibrate
    /// noise`); a guess makes the reported covariance meaningless.
    pub sigma_pixel: f64,
    /// Scale each landmark's noise by 1 / cos(incidence) (capped at 10): a marker seen at
    /// angle theta is foreshortened by cos theta, and its corners are found to a fraction of
    /// its imaged cell, not to a fixed number of pixels.
    pub oblique_noise: bool,
    /// Errors that repeat across a station's frames (see `estimator::RepeatNoise`). Optional,
    /// off when absent, so configs written before it existed still load.
    #[serde(default)]
    pub repeat_noise: RepeatNoiseConfig,
    /// Frames of one station are taken at rest (see `mekf::at_rest`). Optional, off when
    /// absent, so configs written before it existed still load.
    #[serde(default)]
    pub at_rest: AtRestConfig,
    pub process_noise: ProcessNoiseConfig,
    pub iterations: IterationConfig,
    pub gate: GateConfig,
    pub starvation: StarvationConfig,
    pub covariance_floor: CovarianceFloorConfig,
    pub initial: InitialConfig,
    /// Feed the commanded stage motion between stations forward into the propagation.
    pub stage_feed_forward: bool,
    /// The variance scale on the last published covariance when an estimator restarts from
    /// it (a daemon restarted mid-sweep, a resumed run); see `estimator::Belief::restarted`.
    /// Optional (default 4: twice the sigma) so older configs load.
    #[serde(default = "default_restart_inflation")]
    pub restart_inflation: f64,
}

fn default_restart_inflation() -> f64 {
    4.0
}

/// A landmark's pixel error at rest as a bias that holds for the station plus white noise per
/// frame (`white_px`, face-on and scaled like `sigma_pixel`: incidence, map error). The bias,
/// per axis, is `bias_px_per_m` times the landmark's distance, in pixels at any incidence: a
/// corner's repeated error is where its marker's edges fall on the pixel grid, which grows
/// with the distance (the marker is imaged smaller) but not with its obliquity (measured by
/// incidence: `corner_repeat_probe`; at the pose: `pose_repeat_probe`, BENCHMARKS.md,
/// "Consistency"). With `enabled`, these replace `sigma_pixel`: the k-th frame of a landmark at a station
/// gets the variance that makes the k frames together carry the information of their
/// correlated model, no more.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RepeatNoiseConfig {
    pub enabled: bool,
    pub white_px: f64,
    pub bias_px_per_m: f64,
    /// The part of a corner's held bias that its marker's four corners share (the marker
    /// shifted), as a ratio of RMS values: 0.5 if the four erred independently, less when
    /// their errors partly cancel (the marker shrunk or sheared), which barely moves a pose.
    #[serde(default = "independent_corners")]
    pub marker_shared: f64,
}

fn independent_corners() -> f64 {
    0.5
}

impl Default for RepeatNoiseConfig {
    /// Off; the values measured on the rendered camera (BENCHMARKS.md).
    fn default() -> Self {
        RepeatNoiseConfig {
            enabled: false,
            white_px: 0.027,
            bias_px_per_m: 0.088,
            marker_shared: 0.24,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ProcessNoiseConfig {
    /// White-acceleration power spectral density of the constant-velocity model (m^2/s^3).
    pub accel_psd: f64,
    /// Attitude random-walk power spectral density (rad^2/s).
    pub attitude_psd: f64,
    /// 1-sigma error of a fed-forward stage move, as a fraction of its size.
    pub feed_forward_fraction: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IterationConfig {
    pub max: u32,
    /// The iterated update stops when a step moves less than both of these.
    pub tol_position_m: f64,
    pub tol_attitude_rad: f64,
}

/// A zero-velocity update between two frames of one station: the capture publishes frames
/// only with the stage settled, so the camera has not moved relative to the body, to within
/// `velocity_sigma_mps` (what a settled stage's vibration could leave).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AtRestConfig {
    pub enabled: bool,
    pub velocity_sigma_mps: f64,
}

impl Default for AtRestConfig {
    fn default() -> Self {
        AtRestConfig { enabled: false, velocity_sigma_mps: 1.0e-5 }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GateConfig {
    /// Per-landmark chi-square gate (2 dof) as the probability an inlier passes.
    pub probability: f64,
    pub enabled: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StarvationConfig {
    pub enabled: bool,
    /// An update accepting fewer landmarks than this counts as empty (3 points fix a pose).
    /// Fiducials: 4, one marker, whose four coplanar corners also admit a flipped pose that a
    /// wide prior does not rule out (a run's first update on one marker under a light at the
    /// limb converged 456 mm and 52 deg off at a 3.5 mm 1-sigma); 8 refuses that but starves
    /// the fiducial survey across the bald patch (BENCHMARKS.md, "Consistency").
    pub min_accepted: u32,
    /// While the prior is wide (attitude 1-sigma above `wide_prior_attitude_deg`: a first
    /// update, a restart, a long starvation) an update needs this many (8: two markers, whose
    /// corners are not coplanar); once converged, `min_accepted`. (Absent from configs
    /// written before it: 8 and 1 deg.)
    #[serde(default = "default_min_accepted_wide_prior")]
    pub min_accepted_wide_prior: u32,
    #[serde(default = "default_wide_prior_attitude_deg")]
    pub wide_prior_attitude_deg: f64,
    /// Gate threshold multiplier per consecutive empty update, and its cap.
    pub gate_growth: f64,
    pub max_gate_factor: f64,
    /// Covariance multiplier per consecutive empty update.
    pub covariance_inflation: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CovarianceFloorConfig {
    /// Smallest 1-sigma the filter may report: a guard against a covariance collapsed by
    /// large batches, set below what the filter reaches at its nearest station (the truth's
    /// own uncertainty is the error budget's, not the estimate's).
    pub position_m: f64,
    pub attitude_deg: f64,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum InitialSource {
    /// The stage's nominal pose at the first station, offset as below.
    Config,
    /// A PnP solution on the first frame (image pipeline).
    Pnp,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct InitialConfig {
    pub source: InitialSource,
    /// Error of the initial guess against the first station's nominal pose.
    pub position_offset_m: [f64; 3],
    pub attitude_offset_axis: [f64; 3],
    pub attitude_offset_deg: f64,
    pub sigma_position_m: f64,
    pub sigma_velocity_mps: f64,
    pub sigma_attitude_deg: f64,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    Aruco,
    Natural,
}

impl Mode {
    /// As config.yaml spells it.
    pub fn as_str(&self) -> &'static str {
        match self {
            Mode::Aruco => "aruco",
            Mode::Natural => "natural",
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub mode: Mode,
    /// Stand-off distances of the stations (m), visited in this order.
    pub stations_m: Vec<f64>,
    pub turntable_deg: Vec<f64>,
    /// LED duty cycles in [0, 1].
    pub light_levels: Vec<f64>,
    /// Light arm settings, set by hand on the rig: the protractor's azimuth of the light from
    /// the rail axis about up (deg)... (Defaults to none, so that a config from before they
    /// were sweep axes loads and is told where its `light.arm_angle_deg` went.)
    #[serde(default)]
    pub light_arm_deg: Vec<f64>,
    /// ... and its elevation above the horizontal plane through the pivot (deg).
    #[serde(default)]
    pub light_elevation_deg: Vec<f64>,
    pub frames_per_station: u32,
    pub frame_interval_s: f64,
    /// Updates after which the summary calls the filter converged (its "steady state").
    pub steady_state_after: u32,
    /// Position error (m) under which an update counts as converged.
    pub converged_position_m: f64,
    /// How many times a run restarts daemons that died mid-sweep (all together; each restart
    /// redoes the station in progress). Optional (default 2) so older configs load.
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
}

impl RunConfig {
    /// Every light setting of the sweep, in visiting order: the arm's azimuth outermost, then
    /// its elevation (both moved by hand on the rig, so as rarely as possible), then the level.
    pub fn lights(&self) -> Vec<Light> {
        let mut out = Vec::new();
        for arm in &self.light_arm_deg {
            for elevation in &self.light_elevation_deg {
                for &level in &self.light_levels {
                    out.push(Light {
                        level,
                        arm_rad: arm.to_radians(),
                        elevation_rad: elevation.to_radians(),
                    });
                }
            }
        }
        out
    }

    /// The sweep's first light setting: what a single frame or a calibration is taken under
    /// (a validated config has one; else full level with the arm at 0, 0).
    pub fn first_light(&self) -> Light {
        let none = Light { level: 1.0, arm_rad: 0.0, elevation_rad: 0.0 };
        self.lights().first().copied().unwrap_or(none)
    }
}

fn default_max_restarts() -> u32 {
    2
}

/// The natural-feature path (`run.mode: natural`): ORB keypoints, KLT tracks, association to
/// the natural map (`testbed map build`), and how that map is built.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct NaturalConfig {
    /// The map `--mode natural` loads unless `--map` names another (relative to the working
    /// directory).
    pub map: String,
    pub orb: OrbConfig,
    pub klt: KltConfig,
    pub association: AssociationConfig,
    /// Tracks kept per frame (at most an observation batch, `MAX_OBSERVATIONS`).
    pub max_tracks: u32,
    /// Detect and associate afresh when fewer tracks than this survive tracking.
    pub redetect_below: u32,
    /// Keypoints on a marker pad, or this close to one (m), are not natural features.
    pub marker_margin_m: f64,
    /// Surface seen more obliquely than this (at the estimated pose) is not mapped or predicted.
    pub max_incidence_deg: f64,
    pub map_build: MapBuildConfig,
    /// 1-sigma pixel noise of a natural landmark per axis, face-on (the filter's R on this
    /// path, in place of `estimator.sigma_pixel`; `oblique_noise` applies as well).
    pub sigma_px: f64,
    /// Landmarks an update must accept on this path (in place of
    /// `estimator.starvation.min_accepted`), and the PnP inliers a frame without a prior must
    /// have: associations by appearance can be wrong, and a few wrong ones agree too easily.
    pub min_accepted: u32,
    /// What of a natural landmark's error repeats across a station's frames.
    #[serde(default)]
    pub repeat_noise: NaturalRepeatConfig,
    /// 1-sigma per axis (px) of an image shift all of a frame's landmarks share, on top of
    /// each one's own `sigma_px`: their errors move together (0: independent, as absent).
    #[serde(default)]
    pub shared_px: f64,
    /// Each associated landmark located by aligning its surveyed patch to the frame.
    #[serde(default)]
    pub direct: DirectAlignConfig,
}

/// Direct alignment of natural landmarks (`testbed_vision::patch`): each associated landmark's
/// surveyed patch, warped into the prior's view, is aligned to the frame, and the landmark is
/// observed where it aligns rather than at its keypoint. A landmark that does not align is not
/// observed. Off (and for a map without patches): the keypoints, as detected and tracked.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DirectAlignConfig {
    pub enabled: bool,
    /// The aligned window's side in the frame (px, odd).
    pub window_px: u32,
    /// An alignment that moves farther than this from the keypoint (px) is refused.
    pub max_shift_px: f64,
    /// And one whose window correlates worse than this with the warped patch.
    pub min_ncc: f64,
}

impl Default for DirectAlignConfig {
    /// Off.
    fn default() -> Self {
        DirectAlignConfig { enabled: false, window_px: 13, max_shift_px: 3.0, min_ncc: 0.8 }
    }
}

/// A natural landmark's error at rest: of `natural.sigma_px` (a first observation's noise,
/// face-on), `white_px` is new every frame and the rest is an offset from the map point held
/// for the station; a light off the survey's lights adds `light_px_per_deg` per degree (held
/// too: the features' apparent centroids moved), a view off the survey's views
/// `view_px_per_deg` per degree, each angle what an interpolation between the surveyed ones
/// leaves (`testbed_scene::patch_views`). What a frame's landmarks share off the survey is a
/// pose error, not a pixel one: `turn_mrad_per_deg` of apparent turn about the body's vertical
/// through the surface in view and `range_um_per_deg` of range, per degree of the frame's view
/// and light off the survey (`testbed_estimator::shared_off_survey`). Off: every frame counts
/// as independent.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct NaturalRepeatConfig {
    pub enabled: bool,
    pub white_px: f64,
    pub light_px_per_deg: f64,
    /// Per degree of a landmark's view off the survey's views, at 0.4 m depth and as 0.4 m /
    /// depth elsewhere (held too).
    #[serde(default)]
    pub view_px_per_deg: f64,
    /// At 0.4 m depth, as the square root of the depth elsewhere.
    #[serde(default)]
    pub turn_mrad_per_deg: f64,
    /// At 0.4 m depth, as the depth squared elsewhere.
    #[serde(default)]
    pub range_um_per_deg: f64,
}

impl Default for NaturalRepeatConfig {
    /// Off; the values measured on rendered frames (BENCHMARKS.md, `natural_repeat_probe`,
    /// `light_shift_probe`).
    fn default() -> Self {
        NaturalRepeatConfig {
            enabled: false,
            white_px: 0.01,
            light_px_per_deg: 0.07,
            view_px_per_deg: 0.0,
            turn_mrad_per_deg: 0.0,
            range_um_per_deg: 0.0,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OrbConfig {
    pub features: u32,
    pub scale_factor: f64,
    pub levels: u32,
    pub fast_threshold: u32,
    /// Border (px) where no keypoint is detected; also ORB's patch size.
    pub edge_px: u32,
    /// cornerSubPix half-window (px) for level-0 keypoints; 0 turns it off. A keypoint the
    /// refinement moves farther than this is dropped (it was not a corner).
    pub subpixel_win_px: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct KltConfig {
    pub window_px: u32,
    /// Pyramid levels above the full image.
    pub levels: u32,
    /// A track whose backward flow misses its start by more than this (px) is lost.
    pub max_forward_backward_px: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AssociationConfig {
    /// Lowe's ratio: best / second-best Hamming distance below this.
    pub ratio: f64,
    pub max_hamming: u32,
    /// Search window: this many sigma of the predicted innovation covariance, at least
    /// `min_window_px`, at most `max_window_px` (beyond it the prior is no prior: match globally
    /// and solve PnP).
    pub window_sigma: f64,
    pub min_window_px: f64,
    pub max_window_px: f64,
    /// 1-sigma position error of a map landmark (m): added to the pixel noise through the
    /// projection, and to the search window.
    pub map_sigma_m: f64,
    /// On the simulator (truth known): an association whose pixel, cast from the true pose onto
    /// the body, lands farther than this from its map landmark counts as a mis-association.
    pub truth_tolerance_m: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MapBuildConfig {
    /// Observations of one feature merge when their surface points are this close (m) and
    /// their descriptors within `max_hamming`.
    pub merge_radius_m: f64,
    pub max_hamming: u32,
    /// A feature enters the map seen in at least this many frames of at least `min_stations`
    /// stations.
    pub min_observations: u32,
    pub min_stations: u32,
    /// Frames whose estimated position sigma exceeds this (m) are not used.
    pub max_pose_sigma_m: f64,
    /// Refine each landmark by multi-view triangulation, with the ellipsoid as a prior of
    /// 1-sigma `surface_sigma_m` along the normal, when its rays span `min_parallax_deg`.
    pub triangulate: bool,
    pub surface_sigma_m: f64,
    pub min_parallax_deg: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SimulatorConfig {
    /// 1-sigma pixel noise per axis, face-on; with `oblique_noise`, divided by cos(incidence)
    /// (capped at 10), as `estimator.oblique_noise` assumes.
    pub pixel_noise_px: f64,
    pub oblique_noise: bool,
    /// Probability that a visible landmark is not reported.
    pub dropout: f64,
    /// Fraction of reported landmarks carrying another landmark's pixel (mis-association).
    pub outlier_fraction: f64,
    pub seed: u64,
    /// Landmarks seen more obliquely than this are not reported.
    pub max_incidence_deg: f64,
    /// Landmarks closer than this to an image edge are not reported (px).
    pub edge_margin_px: f64,
    pub render: RenderConfig,
    pub stage: SimStageConfig,
    #[serde(default)]
    pub as_built: Option<AsBuilt>,
}

/// The simulated stage's physics: what the simulated world is, not what the rig believes (the
/// `stage:` section). Backlash and switch behaviour follow BACKGROUND's budget.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SimStageConfig {
    /// Delay from the switch actuating to the input reading it (contact travel, debounce): the
    /// carriage moves on by speed x latency, hence a trip point that depends on speed.
    pub switch_latency_s: f64,
    /// 1-sigma of that delay, drawn at every actuation.
    pub switch_latency_jitter_s: f64,
    /// Probability that a STEP pulse does not move the motor.
    pub missed_step_probability: f64,
    pub seed: u64,
    pub rail: SimAxisConfig,
    pub turntable: SimAxisConfig,
}

/// One simulated axis, in the axis's units (m or rad).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SimAxisConfig {
    pub backlash: f64,
    /// 1-sigma of the switch's mechanical actuation point, drawn at every actuation.
    pub switch_repeatability: f64,
    /// Differential travel: the switch releases this far beyond where it actuated.
    pub switch_hysteresis: f64,
    /// Where the switch's nominal trip point lies among the motor's microstep positions, which
    /// are fixed to its stator: the driver's phase there, in microsteps in [0, 4 x
    /// microsteps). A property of how the rig was assembled; where each run's axis starts and
    /// its switch's scatter are drawn from the run's seed.
    pub microstep_phase: f64,
}

/// The simulated camera's image formation (the scene renderer).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RenderConfig {
    /// DN of a white (albedo 1) surface facing a level-1 light at `light.distance_m`, gain 1.
    pub exposure_dn: f64,
    pub gain: f64,
    /// Fill light, as a fraction of the key light.
    pub ambient: f64,
    /// Electrons at 255 DN (gain 1): sets the shot noise.
    pub full_well_e: f64,
    pub read_noise_dn: f64,
    /// Blinn-Phong weight (0: a matte print) and exponent: highlights that move with the camera.
    pub specular: f64,
    pub shininess: f64,
    /// Gaussian defocus blur (px); 0 is in focus.
    pub defocus_sigma_px: f64,
    /// Rays per pixel side (1: one ray through the pixel centre).
    pub supersample: u32,
    /// Supersample only where it changes the pixel: a pixel is refined when its centre ray
    /// differs from a neighbour's by more than this (DN before noise) or meets another
    /// object; elsewhere the shading is smooth at the pixel's scale and the centre ray is
    /// its mean. 0 (the default of a config without it) supersamples every pixel.
    #[serde(default)]
    pub supersample_contrast_dn: f64,
    /// Resolution of the surface maps (albedo, relief, shadows): texels around the equator
    /// (`surface::SphereMap`; the STL of `testbed cad` takes its meridians from it too).
    pub texture_px: u32,
    pub surface_seed: u64,
    pub crater_count: u32,
    pub boulder_count: u32,
    /// A post of the light arm in view: the high-contrast static clutter a tracker locks onto.
    pub post_in_view: bool,
    /// The craters and boulders as topography (shading and cast shadows), not only paint.
    /// A config without it renders painted features on the bare ellipsoid.
    #[serde(default)]
    pub relief: ReliefConfig,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ReliefConfig {
    pub enabled: bool,
    /// Bowl depth below the rim over rim diameter (fresh lunar craters: about 0.2).
    pub crater_depth_to_diameter: f64,
    /// Rim height above the surroundings as a fraction of the depth.
    pub rim_to_depth: f64,
    pub boulder_height_to_diameter: f64,
    /// Radius of the LED panel (m): the penumbra of every cast shadow.
    pub light_radius_m: f64,
}

impl Default for ReliefConfig {
    fn default() -> Self {
        ReliefConfig {
            enabled: false,
            crater_depth_to_diameter: 0.15,
            rim_to_depth: 0.3,
            boulder_height_to_diameter: 0.25,
            light_radius_m: 0.025,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IpcConfig {
    /// Services live under testbed/<domain>/; two pipelines with different domains never meet.
    pub domain: String,
    pub frame_buffers: u32,
    pub observation_buffers: u32,
    pub estimate_buffers: u32,
}

/// One rejected field.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    pub path: String,
    pub value: String,
    pub reason: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} = {}: {}", self.path, self.value, self.reason)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: cannot read: {err}")]
    Io { file: PathBuf, err: std::io::Error },
    #[error("{file}: {path}: {message}")]
    Parse { file: PathBuf, path: String, message: String },
    #[error("{file}: invalid configuration:\n{}", problems.iter().map(|p| format!("  {p}")).collect::<Vec<_>>().join("\n"))]
    Invalid { file: PathBuf, problems: Vec<Problem> },
}

/// The longest domain a person or the config names: it names the services
/// (`testbed/<domain>/...`) and a lock file, and the tools add suffixes of their own (a
/// Monte Carlo's `-mc7`, a calibration's `-calibrate-<pid>`), up to `MAX_DOMAIN_LEN * 2`.
pub const MAX_DOMAIN_LEN: usize = 48;

/// Why `domain` cannot name a pipeline, if it cannot: it becomes part of every service's name
/// and of a file name, so only ASCII letters, digits, '_' and '-', 1 to `max` of them.
pub fn domain_problem(domain: &str, max: usize) -> Option<String> {
    let fit = |ch: char| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-';
    if domain.is_empty() || domain.len() > max || !domain.chars().all(fit) {
        Some(format!(
            "use 1 to {max} ASCII letters, digits, '_' or '-' (it becomes part of a service name \
             and a file name)"
        ))
    } else {
        None
    }
}

/// A parser's message for a person: without the path it already names (the error prints it),
/// and short. A quote left open swallows the rest of the file into one value, which the
/// message would quote whole: it keeps the start and the end (where the line is), and says so.
fn parse_message(path: &str, message: &str) -> String {
    let message = message.strip_prefix(&format!("{path}: ")).unwrap_or(message);
    const KEEP: usize = 100;
    let chars: Vec<char> = message.chars().collect();
    if chars.len() <= 3 * KEEP {
        return message.to_string();
    }
    let head: String = chars[..KEEP].iter().collect();
    let tail: String = chars[chars.len() - KEEP..].iter().collect();
    format!(
        "{head} [... {} characters ...] {tail} (a value that long usually means a quote left \
         open: look at the line named)",
        chars.len() - 2 * KEEP
    )
}

impl ConfigError {
    pub fn problems(&self) -> &[Problem] {
        match self {
            ConfigError::Invalid { problems, .. } => problems,
            _ => &[],
        }
    }
}

impl Config {
    /// The pixel noise a face-on landmark is assumed to have in this config's `run.mode`: a
    /// corner's `estimator.sigma_pixel`, or a natural feature's `natural.sigma_px`.
    pub fn face_on_sigma_px(&self) -> f64 {
        match self.run.mode {
            Mode::Aruco => self.estimator.sigma_pixel,
            Mode::Natural => self.natural.sigma_px,
        }
    }

    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|err| ConfigError::Io { file: path.to_owned(), err })?;
        Config::parse(&text, path)
    }

    /// Parse and validate; `file` only names the source in errors.
    pub fn parse(text: &str, file: &Path) -> Result<Config, ConfigError> {
        let de = serde_yaml_ng::Deserializer::from_str(text);
        let config: Config = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let path = if path == "." { "(document)".into() } else { path };
            let message = parse_message(&path, &e.into_inner().to_string());
            ConfigError::Parse { file: file.to_owned(), path, message }
        })?;
        let mut v = Validator::default();
        config.check(&mut v);
        v.finish(file)?;
        Ok(config)
    }

    /// Every semantic problem in the file (empty when valid).
    pub fn problems(&self) -> Vec<Problem> {
        let mut v = Validator::default();
        self.check(&mut v);
        v.problems
    }

    /// The rig's real geometry: `simulator.as_built` where given, else what the rig believes.
    pub fn true_geometry(&self) -> StageGeometry {
        let mut g = self.stage.geometry.clone();
        if let Some(a) = &self.simulator.as_built {
            g.rail_axis = a.rail_axis;
            g.rail_zero_m = a.rail_zero_m;
            g.mount_offset_m = a.mount_offset_m;
            g.mount_rotation_deg = a.mount_rotation_deg;
            g.turntable_axis = a.turntable_axis;
            g.turntable_pivot_m = a.turntable_pivot_m;
            g.turntable_error_deg = a.turntable_error_deg;
        }
        g
    }

    /// The simulated drives' repeatable errors: `simulator.as_built.drive`, none on a rig
    /// built exactly as believed.
    pub fn built_drives(&self) -> BuiltDrives {
        self.simulator.as_built.as_ref().map(|a| a.drive.clone()).unwrap_or_default()
    }

    /// Whether the Camera Module's locked lens and mode (`capture.rpicam.lock`) are those the
    /// intrinsics were calibrated at (`camera.calibrated_at`): `Err` naming both when they
    /// differ, `Ok(Some(warning))` when the intrinsics record none (placeholders, or measured
    /// before the record existed), `Ok(None)` when they agree.
    pub fn check_lens_lock(&self) -> Result<Option<String>, String> {
        let lock = &self.capture.rpicam.lock;
        match &self.camera.calibrated_at {
            Some(at) if at == lock => Ok(None),
            Some(at) => Err(format!(
                "capture.rpicam.lock ({lock}) is not what the intrinsics were calibrated at \
                 (camera.calibrated_at: {at}): a lens or mode that moved changes the focal \
                 length; set the lock back, or calibrate again (`testbed calibrate capture`, \
                 `calibrate solve --write`)"
            )),
            None => Ok(Some(format!(
                "camera.calibrated_at is not set: the intrinsics record no lens position or \
                 mode (placeholders?); the camera runs locked at {lock}, calibrate it there \
                 (`testbed calibrate capture`, `calibrate solve --write`)"
            ))),
        }
    }

    /// The problems with a batch of at most `capacity` observations (the wire's
    /// `MAX_OBSERVATIONS`, which this crate cannot see): every detector's output must fit.
    pub fn check_observation_capacity(
        &self,
        file: &Path,
        capacity: usize,
    ) -> Result<(), ConfigError> {
        let mut v = Validator::default();
        let landmarks = self.body.placement.count as usize * 4;
        if landmarks > capacity {
            v.push_at(
                "body.placement.count",
                self.body.placement.count,
                &format!("{landmarks} corners exceed an observation batch ({capacity}): a batch would overflow"),
            );
        }
        if self.natural.max_tracks as usize > capacity {
            v.push_at(
                "natural.max_tracks",
                self.natural.max_tracks,
                &format!("must be at most {capacity}, an observation batch's capacity"),
            );
        }
        v.finish(file)
    }
}
