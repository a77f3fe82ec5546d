//! `config.yaml`: one typed struct, parsed once and validated once.
//!
//! Every error names the file, the YAML path of the offending field, its value and why it is
//! rejected, before any process starts or any pin moves. Unknown keys are errors (a typo must
//! not silently fall back to a default).

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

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
    pub dictionary: String,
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
    pub marker_dictionary: String,
    /// Side of the black marker square (m), border included, quiet zone excluded.
    pub marker_size_m: f64,
    /// White margin around each marker, in marker cells (OpenCV 4.6 needs at least 1).
    pub quiet_zone_cells: u32,
    pub placement: PlacementConfig,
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
    pub homing: HomingConfig,
    pub approach: ApproachConfig,
    pub pins: AxisPins,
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
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LightConfig {
    /// Protractor angle of the arm: azimuth of the light from the rail axis about up.
    pub arm_angle_deg: f64,
    /// Elevation of the light above the horizontal plane through the body centre.
    pub elevation_deg: f64,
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
    /// Scale each landmark's noise by 1 / cos(incidence) (capped at 4): a marker seen at
    /// angle theta is foreshortened by cos theta, and its corners are found to a fraction of
    /// its imaged cell, not to a fixed number of pixels.
    pub oblique_noise: bool,
    pub process_noise: ProcessNoiseConfig,
    pub iterations: IterationConfig,
    pub gate: GateConfig,
    pub starvation: StarvationConfig,
    pub covariance_floor: CovarianceFloorConfig,
    pub initial: InitialConfig,
    /// Feed the commanded stage motion between stations forward into the propagation.
    pub stage_feed_forward: bool,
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
    pub min_accepted: u32,
    /// Gate threshold multiplier per consecutive empty update, and its cap.
    pub gate_growth: f64,
    pub max_gate_factor: f64,
    /// Covariance multiplier per consecutive empty update.
    pub covariance_inflation: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CovarianceFloorConfig {
    /// Smallest 1-sigma the filter may report: what the hardware can resolve.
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

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub mode: Mode,
    /// Stand-off distances of the stations (m), visited in this order.
    pub stations_m: Vec<f64>,
    pub turntable_deg: Vec<f64>,
    /// LED duty cycles in [0, 1].
    pub light_levels: Vec<f64>,
    pub frames_per_station: u32,
    pub frame_interval_s: f64,
    /// Updates after which the summary calls the filter converged (its "steady state").
    pub steady_state_after: u32,
    /// Position error (m) under which an update counts as converged.
    pub converged_position_m: f64,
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
    /// Tracks kept per frame (at most `ipc.max_observations`).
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
    /// (capped at 4), as `estimator.oblique_noise` assumes.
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
    /// Where the carriage starts before the first homing, from the switch.
    pub start: f64,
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
    /// Width (longitude texels) of the surface albedo map; its height is half.
    pub texture_px: u32,
    pub surface_seed: u64,
    pub crater_count: u32,
    pub boulder_count: u32,
    /// A post of the light arm in view: the high-contrast static clutter a tracker locks onto.
    pub post_in_view: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IpcConfig {
    /// Services live under testbed/<domain>/; two pipelines with different domains never meet.
    pub domain: String,
    pub frame_buffers: u32,
    pub observation_buffers: u32,
    pub estimate_buffers: u32,
    /// Capacity of one ObservationBatch.
    pub max_observations: u32,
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
    #[error("{file}: cannot read: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: {path}: {message}")]
    Parse { file: PathBuf, path: String, message: String },
    #[error("{file}: invalid configuration:\n{}", problems.iter().map(|p| format!("  {p}")).collect::<Vec<_>>().join("\n"))]
    Invalid { file: PathBuf, problems: Vec<Problem> },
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
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigError::Io { file: path.to_owned(), source })?;
        Config::parse(&text, path)
    }

    /// Parse and validate; `file` only names the source in errors.
    pub fn parse(text: &str, file: &Path) -> Result<Config, ConfigError> {
        let de = serde_yaml_ng::Deserializer::from_str(text);
        let config: Config = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            ConfigError::Parse {
                file: file.to_owned(),
                path: if path == "." { "(document)".into() } else { path },
                message: e.into_inner().to_string(),
            }
        })?;
        let problems = config.problems();
        if problems.is_empty() {
            Ok(config)
        } else {
            Err(ConfigError::Invalid { file: file.to_owned(), problems })
        }
    }

    /// Every semantic problem in the file (empty when valid).
    pub fn problems(&self) -> Vec<Problem> {
        let mut v = Validator::default();
        self.check(&mut v);
        v.problems
    }

    fn check(&self, v: &mut Validator) {
        let c = &self.camera;
        v.range("camera.width_px", c.width_px as f64, 16.0, 16384.0);
        v.range("camera.height_px", c.height_px as f64, 16.0, 16384.0);
        v.positive("camera.fx_px", c.fx_px);
        v.positive("camera.fy_px", c.fy_px);
        v.range("camera.cx_px", c.cx_px, 0.0, c.width_px as f64);
        v.range("camera.cy_px", c.cy_px, 0.0, c.height_px as f64);
        let d = &c.distortion;
        for (name, k) in [("k1", d.k1), ("k2", d.k2), ("p1", d.p1), ("p2", d.p2), ("k3", d.k3)] {
            v.range(&format!("camera.distortion.{name}"), k, -2.0, 2.0);
        }
        if c.fx_px > 0.0 {
            let hfov = 2.0 * (c.width_px as f64 / 2.0 / c.fx_px).atan().to_degrees();
            if (hfov - c.hfov_deg).abs() > 1.0 || !c.hfov_deg.is_finite() {
                v.push(
                    "camera.hfov_deg",
                    c.hfov_deg,
                    &format!("fx_px and width_px give {hfov:.2} deg; update one of them"),
                );
            }
        }

        let b = &self.body;
        for (i, a) in b.semi_axes_m.iter().enumerate() {
            v.range(&format!("body.semi_axes_m[{i}]"), *a, 0.005, 1.0);
        }
        if crate::body::dictionary_size(&b.marker_dictionary).is_none() {
            v.push(
                "body.marker_dictionary",
                &b.marker_dictionary,
                "not an OpenCV predefined dictionary (e.g. DICT_4X4_50)",
            );
        }
        v.range("body.marker_size_m", b.marker_size_m, 0.002, 0.2);
        v.range("body.quiet_zone_cells", b.quiet_zone_cells as f64, 1.0, 8.0);
        let p = &b.placement;
        v.range("body.placement.count", p.count as f64, 1.0, 1024.0);
        if let Some(n) = crate::body::dictionary_size(&b.marker_dictionary) {
            if p.count as usize > n {
                v.push(
                    "body.placement.count",
                    p.count,
                    &format!("{} holds only {n} markers", b.marker_dictionary),
                );
            }
        }
        let pad = crate::body::pad_side(b);
        if p.min_separation_m < pad * std::f64::consts::SQRT_2 {
            v.push("body.placement.min_separation_m", p.min_separation_m,
                &format!("pads of {:.1} mm (marker plus quiet zone) would overlap: need at least {:.4} m", pad * 1e3, pad * std::f64::consts::SQRT_2));
        }
        v.range("body.placement.density_bias", p.density_bias, 0.0, 0.95);
        v.unit_vector("body.placement.dense_direction", p.dense_direction);
        v.unit_vector("body.placement.bald_patch.direction", p.bald_patch.direction);
        v.range("body.placement.bald_patch.half_angle_deg", p.bald_patch.half_angle_deg, 0.0, 90.0);

        let s = &self.stage;
        check_axis(v, "stage.rail", &s.rail);
        check_axis(v, "stage.turntable", &s.turntable);
        v.nonnegative("stage.settle_s", s.settle_s);
        let g = &s.geometry;
        v.unit_vector("stage.geometry.rail_axis", g.rail_axis);
        v.unit_vector("stage.geometry.up_axis", g.up_axis);
        v.unit_vector("stage.geometry.turntable_axis", g.turntable_axis);
        v.positive("stage.geometry.rail_zero_m", g.rail_zero_m);
        let dot: f64 = g.rail_axis.iter().zip(&g.up_axis).map(|(a, b)| a * b).sum();
        if dot.abs() > 0.99 * norm3(g.rail_axis) * norm3(g.up_axis) {
            v.push(
                "stage.geometry.up_axis",
                format!("{:?}", g.up_axis),
                "parallel to rail_axis: the camera's roll is undefined",
            );
        }
        v.nonnegative("stage.geometry.mount_offset_sigma_m", g.mount_offset_sigma_m);
        for (i, r) in g.mount_rotation_deg.iter().enumerate() {
            v.range(&format!("stage.geometry.mount_rotation_deg[{i}]"), *r, -30.0, 30.0);
        }

        // GPIO: BCM 0..=27, every pin used once.
        let mut pins: BTreeMap<u8, Vec<String>> = BTreeMap::new();
        for (axis, a) in [("rail", &s.rail), ("turntable", &s.turntable)] {
            for (name, pin) in [
                ("step", a.pins.step),
                ("dir", a.pins.dir),
                ("enable", a.pins.enable),
                ("limit", a.pins.limit),
            ] {
                pins.entry(pin).or_default().push(format!("stage.{axis}.pins.{name}"));
            }
        }
        pins.entry(self.light.pwm_pin).or_default().push("light.pwm_pin".into());
        for (pin, users) in &pins {
            if *pin > 27 {
                for u in users {
                    v.push(u, pin, "not a BCM GPIO of the 40-pin header (0..=27)");
                }
            }
            if users.len() > 1 {
                v.push(&users[1], pin, &format!("GPIO {pin} is already used by {}", users[0]));
            }
        }
        if ![12u8, 13, 18, 19].contains(&self.light.pwm_pin) {
            v.push(
                "light.pwm_pin",
                self.light.pwm_pin,
                "no hardware PWM on this pin (use 12, 13, 18 or 19)",
            );
        }

        let l = &self.light;
        v.range("light.arm_angle_deg", l.arm_angle_deg, -180.0, 180.0);
        v.range("light.elevation_deg", l.elevation_deg, -89.0, 89.0);
        v.positive("light.distance_m", l.distance_m);
        v.range("light.pwm_frequency_hz", l.pwm_frequency_hz, 50.0, 1.0e6);

        let e = &self.estimator;
        v.positive("estimator.sigma_pixel", e.sigma_pixel);
        v.nonnegative("estimator.process_noise.accel_psd", e.process_noise.accel_psd);
        v.nonnegative("estimator.process_noise.attitude_psd", e.process_noise.attitude_psd);
        v.range(
            "estimator.process_noise.feed_forward_fraction",
            e.process_noise.feed_forward_fraction,
            0.0,
            1.0,
        );
        v.range("estimator.iterations.max", e.iterations.max as f64, 1.0, 100.0);
        v.positive("estimator.iterations.tol_position_m", e.iterations.tol_position_m);
        v.positive("estimator.iterations.tol_attitude_rad", e.iterations.tol_attitude_rad);
        if !(e.gate.probability > 0.5 && e.gate.probability < 1.0) {
            v.push("estimator.gate.probability", e.gate.probability, "must lie in (0.5, 1)");
        }
        let st = &e.starvation;
        v.range("estimator.starvation.min_accepted", st.min_accepted as f64, 3.0, 1000.0);
        v.range("estimator.starvation.gate_growth", st.gate_growth, 1.0, 100.0);
        v.range("estimator.starvation.max_gate_factor", st.max_gate_factor, 1.0, 1.0e6);
        v.range("estimator.starvation.covariance_inflation", st.covariance_inflation, 1.0, 100.0);
        v.positive("estimator.covariance_floor.position_m", e.covariance_floor.position_m);
        v.positive("estimator.covariance_floor.attitude_deg", e.covariance_floor.attitude_deg);
        let i = &e.initial;
        v.positive("estimator.initial.sigma_position_m", i.sigma_position_m);
        v.positive("estimator.initial.sigma_velocity_mps", i.sigma_velocity_mps);
        v.positive("estimator.initial.sigma_attitude_deg", i.sigma_attitude_deg);
        v.range("estimator.initial.attitude_offset_deg", i.attitude_offset_deg, -90.0, 90.0);
        if i.attitude_offset_deg != 0.0 {
            v.unit_vector("estimator.initial.attitude_offset_axis", i.attitude_offset_axis);
        }

        let r = &self.run;
        if r.stations_m.is_empty() {
            v.push("run.stations_m", "[]", "at least one station is needed");
        }
        let travel = s.rail.travel;
        for (k, d) in r.stations_m.iter().enumerate() {
            let rail = g.rail_zero_m - d;
            if !(0.0..=travel).contains(&rail) || !d.is_finite() {
                v.push(&format!("run.stations_m[{k}]"), d, &format!(
                    "rail position {rail:.4} m is outside the travel [0, {travel}] (stand-off range {:.3}..{:.3} m)",
                    g.rail_zero_m - travel, g.rail_zero_m));
            } else if *d <= b.semi_axes_m.iter().cloned().fold(0.0, f64::max) {
                v.push(&format!("run.stations_m[{k}]"), d, "the camera would be inside the body");
            }
        }
        if r.turntable_deg.is_empty() {
            v.push("run.turntable_deg", "[]", "at least one angle is needed");
        }
        let tt_travel = s.turntable.travel.to_degrees();
        for (k, a) in r.turntable_deg.iter().enumerate() {
            if !(0.0..=tt_travel).contains(a) {
                v.push(
                    &format!("run.turntable_deg[{k}]"),
                    a,
                    &format!("outside the turntable travel [0, {tt_travel:.1}] deg"),
                );
            }
        }
        if r.light_levels.is_empty() {
            v.push("run.light_levels", "[]", "at least one level is needed");
        }
        for (k, l) in r.light_levels.iter().enumerate() {
            v.range(&format!("run.light_levels[{k}]"), *l, 0.0, 1.0);
        }
        v.range("run.frames_per_station", r.frames_per_station as f64, 1.0, 100000.0);
        v.positive("run.frame_interval_s", r.frame_interval_s);
        v.positive("run.converged_position_m", r.converged_position_m);

        let sim = &self.simulator;
        v.nonnegative("simulator.pixel_noise_px", sim.pixel_noise_px);
        v.range("simulator.dropout", sim.dropout, 0.0, 0.99);
        v.range("simulator.outlier_fraction", sim.outlier_fraction, 0.0, 0.5);
        v.range("simulator.max_incidence_deg", sim.max_incidence_deg, 1.0, 89.0);
        v.nonnegative("simulator.edge_margin_px", sim.edge_margin_px);
        let rc = &sim.render;
        v.range("simulator.render.exposure_dn", rc.exposure_dn, 1.0, 10000.0);
        v.range("simulator.render.gain", rc.gain, 0.1, 64.0);
        v.range("simulator.render.ambient", rc.ambient, 0.0, 1.0);
        v.positive("simulator.render.full_well_e", rc.full_well_e);
        v.nonnegative("simulator.render.read_noise_dn", rc.read_noise_dn);
        v.nonnegative("simulator.render.specular", rc.specular);
        v.range("simulator.render.shininess", rc.shininess, 1.0, 10000.0);
        v.range("simulator.render.defocus_sigma_px", rc.defocus_sigma_px, 0.0, 20.0);
        v.range("simulator.render.supersample", rc.supersample as f64, 1.0, 8.0);
        v.range("simulator.render.texture_px", rc.texture_px as f64, 64.0, 16384.0);
        v.range("simulator.render.crater_count", rc.crater_count as f64, 0.0, 100000.0);
        v.range("simulator.render.boulder_count", rc.boulder_count as f64, 0.0, 100000.0);
        let ss = &sim.stage;
        v.nonnegative("simulator.stage.switch_latency_s", ss.switch_latency_s);
        v.nonnegative("simulator.stage.switch_latency_jitter_s", ss.switch_latency_jitter_s);
        v.range("simulator.stage.missed_step_probability", ss.missed_step_probability, 0.0, 0.5);
        check_sim_axis(v, "simulator.stage.rail", &ss.rail, &self.stage.rail);
        check_sim_axis(v, "simulator.stage.turntable", &ss.turntable, &self.stage.turntable);

        let cb = &self.calibration.board;
        v.range("calibration.board.squares_x", cb.squares_x as f64, 3.0, 100.0);
        v.range("calibration.board.squares_y", cb.squares_y as f64, 3.0, 100.0);
        v.positive("calibration.board.square_m", cb.square_m);
        if !(cb.marker_m > 0.0 && cb.marker_m < cb.square_m) {
            v.push(
                "calibration.board.marker_m",
                cb.marker_m,
                "must be positive and smaller than square_m",
            );
        }
        let markers = (cb.squares_x * cb.squares_y / 2) as usize;
        match crate::body::dictionary_size(&cb.dictionary) {
            None => v.push(
                "calibration.board.dictionary",
                &cb.dictionary,
                "not an OpenCV predefined dictionary (e.g. DICT_5X5_100)",
            ),
            Some(n) if n < markers => v.push(
                "calibration.board.dictionary",
                &cb.dictionary,
                &format!("holds {n} markers; the board needs {markers}"),
            ),
            Some(_) => {}
        }
        v.range("calibration.min_corners", self.calibration.min_corners as f64, 6.0, 10000.0);
        v.range("calibration.min_views", self.calibration.min_views as f64, 3.0, 1000.0);

        let rp = &self.capture.rpicam;
        if rp.command.trim().is_empty() {
            v.push("capture.rpicam.command", "\"\"", "empty: name the program (rpicam-vid)");
        }
        v.range("capture.rpicam.framerate", rp.framerate, 0.1, 120.0);
        v.range("capture.rpicam.shutter_us", rp.shutter_us as f64, 10.0, 1.0e7);
        if (rp.shutter_us as f64) * 1e-6 > 1.0 / rp.framerate {
            v.push(
                "capture.rpicam.shutter_us",
                rp.shutter_us,
                &format!("longer than a frame at {} fps", rp.framerate),
            );
        }
        v.range("capture.rpicam.analogue_gain", rp.analogue_gain, 1.0, 16.0);
        v.range("capture.rpicam.discard_frames", rp.discard_frames as f64, 0.0, 100.0);
        let vc = &self.capture.v4l2;
        v.range("capture.v4l2.device", vc.device as f64, 0.0, 63.0);
        v.range("capture.v4l2.framerate", vc.framerate, 0.1, 240.0);
        v.range("capture.v4l2.discard_frames", vc.discard_frames as f64, 0.0, 100.0);
        if self.camera.width_px % 2 != 0 || self.camera.height_px % 2 != 0 {
            v.push(
                "camera.width_px",
                self.camera.width_px,
                "YUV420 needs an even width and height",
            );
        }

        let d = &self.detector;
        v.range("detector.refine_win_cells", d.refine_win_cells, 0.05, 0.9);
        v.range("detector.refine_win_max_px", d.refine_win_max_px as f64, 1.0, 31.0);
        v.range("detector.refine_max_iterations", d.refine_max_iterations as f64, 1.0, 1000.0);
        v.positive("detector.refine_min_accuracy", d.refine_min_accuracy);
        v.range("detector.adaptive_thresh_win_min", d.adaptive_thresh_win_min as f64, 3.0, 255.0);
        if d.adaptive_thresh_win_max < d.adaptive_thresh_win_min {
            v.push(
                "detector.adaptive_thresh_win_max",
                d.adaptive_thresh_win_max,
                "smaller than adaptive_thresh_win_min",
            );
        }
        v.range("detector.adaptive_thresh_win_step", d.adaptive_thresh_win_step as f64, 1.0, 255.0);
        v.range("detector.min_marker_perimeter_rate", d.min_marker_perimeter_rate, 0.001, 4.0);

        let n = &self.natural;
        if n.map.is_empty() {
            v.push("natural.map", &n.map, "empty: name the natural map file");
        }
        v.range("natural.orb.features", n.orb.features as f64, 10.0, 100000.0);
        v.range("natural.orb.scale_factor", n.orb.scale_factor, 1.01, 2.0);
        v.range("natural.orb.levels", n.orb.levels as f64, 1.0, 16.0);
        v.range("natural.orb.fast_threshold", n.orb.fast_threshold as f64, 1.0, 255.0);
        v.range("natural.orb.edge_px", n.orb.edge_px as f64, 3.0, 255.0);
        v.range("natural.orb.subpixel_win_px", n.orb.subpixel_win_px as f64, 0.0, 15.0);
        v.range("natural.klt.window_px", n.klt.window_px as f64, 5.0, 101.0);
        v.range("natural.klt.levels", n.klt.levels as f64, 0.0, 8.0);
        v.positive("natural.klt.max_forward_backward_px", n.klt.max_forward_backward_px);
        let a = &n.association;
        v.range("natural.association.ratio", a.ratio, 0.1, 1.0);
        v.range("natural.association.max_hamming", a.max_hamming as f64, 1.0, 256.0);
        v.positive("natural.association.window_sigma", a.window_sigma);
        v.positive("natural.association.min_window_px", a.min_window_px);
        if a.max_window_px <= a.min_window_px {
            v.push(
                "natural.association.max_window_px",
                a.max_window_px,
                "must exceed min_window_px",
            );
        }
        v.range("natural.association.map_sigma_m", a.map_sigma_m, 0.0, 0.01);
        v.positive("natural.association.truth_tolerance_m", a.truth_tolerance_m);
        if n.max_tracks == 0 || n.max_tracks > self.ipc.max_observations {
            v.push(
                "natural.max_tracks",
                n.max_tracks,
                &format!("must be 1 to ipc.max_observations ({})", self.ipc.max_observations),
            );
        }
        if n.redetect_below > n.max_tracks {
            v.push(
                "natural.redetect_below",
                n.redetect_below,
                "larger than max_tracks: it would re-detect on every frame",
            );
        }
        v.positive("natural.sigma_px", n.sigma_px);
        v.range("natural.min_accepted", n.min_accepted as f64, 6.0, 1000.0);
        v.range("natural.marker_margin_m", n.marker_margin_m, 0.0, 0.02);
        v.range("natural.max_incidence_deg", n.max_incidence_deg, 1.0, 89.0);
        let mb = &n.map_build;
        v.positive("natural.map_build.merge_radius_m", mb.merge_radius_m);
        v.range("natural.map_build.max_hamming", mb.max_hamming as f64, 1.0, 256.0);
        v.range("natural.map_build.min_observations", mb.min_observations as f64, 1.0, 1e6);
        v.range("natural.map_build.min_stations", mb.min_stations as f64, 1.0, 1e6);
        v.positive("natural.map_build.max_pose_sigma_m", mb.max_pose_sigma_m);
        v.positive("natural.map_build.surface_sigma_m", mb.surface_sigma_m);
        v.range("natural.map_build.min_parallax_deg", mb.min_parallax_deg, 0.0, 90.0);

        let ipc = &self.ipc;
        if ipc.domain.is_empty()
            || !ipc.domain.chars().all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-')
        {
            v.push(
                "ipc.domain",
                &ipc.domain,
                "use letters, digits, '_' or '-' (it becomes part of a service name)",
            );
        }
        v.range("ipc.frame_buffers", ipc.frame_buffers as f64, 1.0, 64.0);
        v.range("ipc.observation_buffers", ipc.observation_buffers as f64, 1.0, 1024.0);
        v.range("ipc.estimate_buffers", ipc.estimate_buffers as f64, 1.0, 4096.0);
        let landmarks = b.placement.count as f64 * 4.0;
        if (ipc.max_observations as f64) < landmarks {
            v.push(
                "ipc.max_observations",
                ipc.max_observations,
                &format!(
                    "smaller than the {landmarks} landmarks of the map: a batch could be truncated"
                ),
            );
        }
    }
}

fn check_axis(v: &mut Validator, at: &str, a: &AxisConfig) {
    v.range(&format!("{at}.steps_per_rev"), a.steps_per_rev as f64, 1.0, 100000.0);
    if ![1, 2, 4, 8, 16, 32, 64, 128, 256].contains(&a.microsteps) {
        v.push(&format!("{at}.microsteps"), a.microsteps, "must be a power of two from 1 to 256");
    }
    let max_micro = match a.driver {
        Driver::A4988 => 16,
        Driver::Drv8825 => 32,
        Driver::Tmc2209 => 256,
    };
    if a.microsteps > max_micro {
        v.push(
            &format!("{at}.microsteps"),
            a.microsteps,
            &format!("the {:?} driver supports at most {max_micro}", a.driver),
        );
    }
    v.positive(&format!("{at}.unit_per_rev"), a.unit_per_rev);
    v.positive(&format!("{at}.travel"), a.travel);
    v.positive(&format!("{at}.max_speed"), a.max_speed);
    v.positive(&format!("{at}.acceleration"), a.acceleration);
    let h = &a.homing;
    v.positive(&format!("{at}.homing.seek_speed"), h.seek_speed);
    v.positive(&format!("{at}.homing.slow_speed"), h.slow_speed);
    if h.slow_speed >= h.seek_speed {
        v.push(
            &format!("{at}.homing.slow_speed"),
            h.slow_speed,
            "must be slower than seek_speed (two-speed homing)",
        );
    }
    if h.seek_speed > a.max_speed {
        v.push(&format!("{at}.homing.seek_speed"), h.seek_speed, "faster than max_speed");
    }
    v.positive(&format!("{at}.homing.backoff"), h.backoff);
    v.positive(&format!("{at}.homing.timeout_s"), h.timeout_s);
    if h.max_travel < a.travel {
        v.push(
            &format!("{at}.homing.max_travel"),
            h.max_travel,
            "shorter than the travel: homing could give up before reaching the switch",
        );
    }
    v.positive(&format!("{at}.homing.debounce_s"), h.debounce_s);
    v.nonnegative(&format!("{at}.backlash"), a.backlash);
    if a.approach.direction != Approach::Direct {
        if a.approach.overshoot <= a.backlash {
            v.push(
                &format!("{at}.approach.overshoot"),
                a.approach.overshoot,
                &format!(
                    "must exceed the backlash ({}) for the last leg to take it up",
                    a.backlash
                ),
            );
        }
        if a.approach.overshoot >= h.backoff {
            v.push(&format!("{at}.approach.overshoot"), a.approach.overshoot,
                &format!("must be shorter than homing.backoff ({}): the overshoot below position 0 must stay clear of the switch", h.backoff));
        }
    }
    // Software step generation: one thread, a sleep-then-spin wait per step.
    let step = a.unit_per_rev / (a.steps_per_rev as f64 * a.microsteps as f64);
    let rate = a.max_speed / step;
    if rate > MAX_STEP_RATE_HZ {
        v.push(&format!("{at}.max_speed"), a.max_speed,
            &format!("needs {rate:.0} steps/s at {} microsteps; software step generation is limited to {MAX_STEP_RATE_HZ:.0}", a.microsteps));
    }
}

/// Highest step rate the step thread is asked for (a 25 us period still leaves the spin wait
/// room on a Pi 5).
pub const MAX_STEP_RATE_HZ: f64 = 40_000.0;

fn check_sim_axis(v: &mut Validator, at: &str, a: &SimAxisConfig, axis: &AxisConfig) {
    v.nonnegative(&format!("{at}.backlash"), a.backlash);
    v.nonnegative(&format!("{at}.switch_repeatability"), a.switch_repeatability);
    v.positive(&format!("{at}.switch_hysteresis"), a.switch_hysteresis);
    if a.switch_hysteresis >= axis.homing.backoff {
        v.push(
            &format!("{at}.switch_hysteresis"),
            a.switch_hysteresis,
            "must be shorter than the homing backoff, or the switch never releases while homing",
        );
    }
    v.range(&format!("{at}.start"), a.start, 0.0, axis.homing.max_travel);
}

fn norm3(a: [f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

#[derive(Default)]
struct Validator {
    problems: Vec<Problem>,
}

impl Validator {
    fn push(&mut self, path: &str, value: impl fmt::Display, reason: &str) {
        self.problems.push(Problem {
            path: path.into(),
            value: value.to_string(),
            reason: reason.into(),
        });
    }
    fn positive(&mut self, path: &str, x: f64) {
        if !(x > 0.0 && x.is_finite()) {
            self.push(path, x, "must be positive and finite");
        }
    }
    fn nonnegative(&mut self, path: &str, x: f64) {
        if !(x >= 0.0 && x.is_finite()) {
            self.push(path, x, "must be zero or positive and finite");
        }
    }
    fn range(&mut self, path: &str, x: f64, lo: f64, hi: f64) {
        if !(x >= lo && x <= hi) {
            self.push(path, x, &format!("must lie in [{lo}, {hi}]"));
        }
    }
    fn unit_vector(&mut self, path: &str, a: [f64; 3]) {
        let n = norm3(a);
        if !(n > 1e-9 && n.is_finite()) {
            self.push(path, format!("{a:?}"), "must be a non-zero direction");
        } else if (n - 1.0).abs() > 1e-3 {
            self.push(
                path,
                format!("{a:?}"),
                &format!("must be a unit vector (its norm is {n:.4})"),
            );
        }
    }
}
