//! One row of `run.csv`: estimate and truth side by side, never only the derived error
//! (when a run looks wrong you need to know whether the estimate moved or the truth did).
//!
//! Positions are in metres in the body frame, quaternions Hamilton (w, x, y, z) body ->
//! camera, sigmas are the 1-sigma of each error-state component, and `cov_p_*` / `cov_th_*`
//! the upper triangles of the position and attitude covariance blocks (NEES needs them).
//! Stamps are CLOCK_MONOTONIC nanoseconds; 0 where the stage did not run (no detector on the
//! direct path).

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use crate::mekf::{Mat9, UpdateReport, Vec9, P, TH};
use testbed_config::Light;
use testbed_scene::geometry::{sym3, Pose};
use testbed_scene::lighting::Illumination;

#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Stamps {
    pub t_captured_ns: u64,
    pub t_published_ns: u64,
    pub t_detect_in_ns: u64,
    pub t_detect_out_ns: u64,
    pub t_estimate_in_ns: u64,
    pub t_estimate_out_ns: u64,
}

/// The pipeline's stages as spans between consecutive stamps, then the total.
pub const STAGES: [&str; 6] = [
    "capture to publish",
    "frames transport",
    "detect",
    "observations transport",
    "estimate",
    "capture to estimate",
];

impl Stamps {
    /// The spans named by `STAGES` (ns; 0 where the stamps are out of order).
    pub fn spans(&self) -> [u64; 6] {
        let d = |a: u64, b: u64| b.saturating_sub(a);
        [
            d(self.t_captured_ns, self.t_published_ns),
            d(self.t_published_ns, self.t_detect_in_ns),
            d(self.t_detect_in_ns, self.t_detect_out_ns),
            d(self.t_detect_out_ns, self.t_estimate_in_ns),
            d(self.t_estimate_in_ns, self.t_estimate_out_ns),
            d(self.t_captured_ns, self.t_estimate_out_ns),
        ]
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunRow {
    pub frame_seq: u64,
    pub station: u32,
    /// The attempt at the station (1 first): a station redone after a daemon was restarted,
    /// or by a resumed run, keeps its earlier rows under their attempt (absent from run.csv
    /// files written before it existed: read as 1).
    #[serde(default = "first_attempt")]
    pub attempt: u32,
    /// Run time of the frame (s), on the sweep's clock.
    pub t_s: f64,
    pub range_m: f64,
    pub rail_m: f64,
    pub turntable_deg: f64,
    pub light_level: f64,
    /// The light arm's setting (absent from run.csv files written before it was a sweep axis:
    /// read as NaN).
    #[serde(default = "f64_nan")]
    pub light_arm_deg: f64,
    #[serde(default = "f64_nan")]
    pub light_elevation_deg: f64,
    /// Light - body centre - camera, from the truth (see `lighting::Illumination`).
    #[serde(default = "f64_nan")]
    pub phase_deg: f64,
    /// The light's incidence at the sub-camera point of the bare ellipsoid, from the truth.
    #[serde(default = "f64_nan")]
    pub incidence_deg: f64,
    pub true_px: f64,
    pub true_py: f64,
    pub true_pz: f64,
    pub true_qw: f64,
    pub true_qx: f64,
    pub true_qy: f64,
    pub true_qz: f64,
    pub est_px: f64,
    pub est_py: f64,
    pub est_pz: f64,
    pub est_qw: f64,
    pub est_qx: f64,
    pub est_qy: f64,
    pub est_qz: f64,
    pub sig_px: f64,
    pub sig_py: f64,
    pub sig_pz: f64,
    pub sig_vx: f64,
    pub sig_vy: f64,
    pub sig_vz: f64,
    pub sig_thx: f64,
    pub sig_thy: f64,
    pub sig_thz: f64,
    pub cov_p_xx: f64,
    pub cov_p_xy: f64,
    pub cov_p_xz: f64,
    pub cov_p_yy: f64,
    pub cov_p_yz: f64,
    pub cov_p_zz: f64,
    pub cov_th_xx: f64,
    pub cov_th_xy: f64,
    pub cov_th_xz: f64,
    pub cov_th_yy: f64,
    pub cov_th_yz: f64,
    pub cov_th_zz: f64,
    pub nis: f64,
    pub nis_dof: u32,
    pub n_obs: u32,
    pub n_accepted: u32,
    pub n_gated: u32,
    pub residual_rms_px: f64,
    /// In units of each measurement's own sigma (absent from run.csv files written before it
    /// existed: read as NaN).
    #[serde(default = "f64_nan")]
    pub residual_rms_sigma: f64,
    pub iterations: u32,
    pub starvation: u32,
    /// 1: too few landmarks predicted in view, the update was skipped (not starved).
    pub coasted: u32,
    // The natural front end's account (DetectionStats on the wire; 0 on the fiducial path).
    pub predicted: u32,
    pub searched: u32,
    pub missed: u32,
    pub not_predicted: u32,
    pub tracks_lost: u32,
    pub new_tracks: u32,
    pub truth_mismatches: u32,
    pub global_association: u32,
    /// Fiducial path: corners of markers found but left out, unrefined; natural path:
    /// associated landmarks whose patch did not align (`natural.direct`). Absent from run.csv
    /// files written before it existed: read as 0.
    #[serde(default)]
    pub unrefined: u32,
    /// Fiducial path: 1 when the whole frame was searched, 0 when tracked from the prior
    /// (absent from older run.csv files: read as 0).
    #[serde(default)]
    pub searched_whole: u32,
    /// Landmarks the stage's truth pose puts in view and lit, and in view but shadowed
    /// (`DetectionStats`; absent from older run.csv files: read as 0).
    #[serde(default)]
    pub lit_in_view: u32,
    #[serde(default)]
    pub shadowed_in_view: u32,
    // Stamps inline: the csv crate cannot serialize a flattened struct.
    pub t_captured_ns: u64,
    pub t_published_ns: u64,
    pub t_detect_in_ns: u64,
    pub t_detect_out_ns: u64,
    pub t_estimate_in_ns: u64,
    pub t_estimate_out_ns: u64,
}

fn f64_nan() -> f64 {
    f64::NAN
}

/// A protractor setting back in degrees as it was written (the wire carries radians):
/// 12 deg, not 12.000000000000002.
fn setting_deg(rad: f64) -> f64 {
    (rad.to_degrees() * 1e9).round() / 1e9
}

fn first_attempt() -> u32 {
    1
}

/// Where a row was taken: the sweep's bookkeeping for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameContext {
    pub frame_seq: u64,
    pub station: u32,
    pub attempt: u32,
    pub t_s: f64,
    pub range_m: f64,
    pub rail_m: f64,
    pub turntable_deg: f64,
    pub light: Light,
    pub illumination: Illumination,
}

impl RunRow {
    pub fn new(
        ctx: &FrameContext,
        truth: &Pose,
        est: &Pose,
        cov: &Mat9,
        report: &UpdateReport,
        stamps: Stamps,
    ) -> Self {
        let s: Vec9 = cov.diagonal().map(|x| x.max(0.0).sqrt());
        let c = |i: usize, j: usize| cov[(i, j)];
        let (tq, eq) = (truth.q.quaternion(), est.q.quaternion());
        RunRow {
            frame_seq: ctx.frame_seq,
            station: ctx.station,
            attempt: ctx.attempt,
            t_s: ctx.t_s,
            range_m: ctx.range_m,
            rail_m: ctx.rail_m,
            turntable_deg: ctx.turntable_deg,
            light_level: ctx.light.level,
            light_arm_deg: setting_deg(ctx.light.arm_rad),
            light_elevation_deg: setting_deg(ctx.light.elevation_rad),
            phase_deg: ctx.illumination.phase_rad.to_degrees(),
            incidence_deg: ctx.illumination.incidence_rad.to_degrees(),
            true_px: truth.p.x,
            true_py: truth.p.y,
            true_pz: truth.p.z,
            true_qw: tq.w,
            true_qx: tq.i,
            true_qy: tq.j,
            true_qz: tq.k,
            est_px: est.p.x,
            est_py: est.p.y,
            est_pz: est.p.z,
            est_qw: eq.w,
            est_qx: eq.i,
            est_qy: eq.j,
            est_qz: eq.k,
            sig_px: s[0],
            sig_py: s[1],
            sig_pz: s[2],
            sig_vx: s[3],
            sig_vy: s[4],
            sig_vz: s[5],
            sig_thx: s[6],
            sig_thy: s[7],
            sig_thz: s[8],
            cov_p_xx: c(P, P),
            cov_p_xy: c(P, P + 1),
            cov_p_xz: c(P, P + 2),
            cov_p_yy: c(P + 1, P + 1),
            cov_p_yz: c(P + 1, P + 2),
            cov_p_zz: c(P + 2, P + 2),
            cov_th_xx: c(TH, TH),
            cov_th_xy: c(TH, TH + 1),
            cov_th_xz: c(TH, TH + 2),
            cov_th_yy: c(TH + 1, TH + 1),
            cov_th_yz: c(TH + 1, TH + 2),
            cov_th_zz: c(TH + 2, TH + 2),
            nis: report.nis,
            nis_dof: report.nis_dof,
            n_obs: report.n_obs,
            n_accepted: report.n_accepted,
            n_gated: report.n_gated,
            residual_rms_px: report.residual_rms_px,
            residual_rms_sigma: report.residual_rms_sigma,
            iterations: report.iterations,
            starvation: report.starvation,
            coasted: report.coasted as u32,
            predicted: 0,
            searched: 0,
            missed: 0,
            not_predicted: 0,
            tracks_lost: 0,
            new_tracks: 0,
            truth_mismatches: 0,
            global_association: 0,
            unrefined: 0,
            searched_whole: 0,
            lit_in_view: 0,
            shadowed_in_view: 0,
            t_captured_ns: stamps.t_captured_ns,
            t_published_ns: stamps.t_published_ns,
            t_detect_in_ns: stamps.t_detect_in_ns,
            t_detect_out_ns: stamps.t_detect_out_ns,
            t_estimate_in_ns: stamps.t_estimate_in_ns,
            t_estimate_out_ns: stamps.t_estimate_out_ns,
        }
    }

    pub fn stamps(&self) -> Stamps {
        Stamps {
            t_captured_ns: self.t_captured_ns,
            t_published_ns: self.t_published_ns,
            t_detect_in_ns: self.t_detect_in_ns,
            t_detect_out_ns: self.t_detect_out_ns,
            t_estimate_in_ns: self.t_estimate_in_ns,
            t_estimate_out_ns: self.t_estimate_out_ns,
        }
    }

    pub fn truth(&self) -> Pose {
        Pose::from_arrays(
            [self.true_px, self.true_py, self.true_pz],
            [self.true_qw, self.true_qx, self.true_qy, self.true_qz],
        )
    }

    pub fn estimate(&self) -> Pose {
        Pose::from_arrays(
            [self.est_px, self.est_py, self.est_pz],
            [self.est_qw, self.est_qx, self.est_qy, self.est_qz],
        )
    }

    pub fn cov_position(&self) -> Matrix3<f64> {
        sym3([
            self.cov_p_xx,
            self.cov_p_xy,
            self.cov_p_xz,
            self.cov_p_yy,
            self.cov_p_yz,
            self.cov_p_zz,
        ])
    }

    pub fn cov_attitude(&self) -> Matrix3<f64> {
        sym3([
            self.cov_th_xx,
            self.cov_th_xy,
            self.cov_th_xz,
            self.cov_th_yy,
            self.cov_th_yz,
            self.cov_th_zz,
        ])
    }

    /// Whether the filter updated on this frame (it did not while starved).
    pub fn updated(&self) -> bool {
        self.starvation == 0
    }
}

/// CLOCK_MONOTONIC in nanoseconds: the clock every stamp uses, system-wide, so any process can
/// difference another's stamps.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the timespec we own; CLOCK_MONOTONIC always exists on
    // Linux, so the call cannot fail.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{0}: already exists; a run's CSV is never overwritten")]
    Exists(String),
    #[error("{file}: {err}")]
    Io { file: String, err: std::io::Error },
    #[error("{file}: {err}")]
    Csv { file: String, err: csv::Error },
}

/// Writes `run.csv`, one flushed row at a time, so a crash loses nothing already written.
/// Refuses to open an existing file.
pub struct RunWriter {
    file: String,
    w: csv::Writer<std::fs::File>,
}

impl RunWriter {
    pub fn create(path: &std::path::Path) -> Result<Self, RecordError> {
        let file = path.display().to_string();
        let f =
            std::fs::OpenOptions::new().write(true).create_new(true).open(path).map_err(|err| {
                if err.kind() == std::io::ErrorKind::AlreadyExists {
                    RecordError::Exists(file.clone())
                } else {
                    RecordError::Io { file: file.clone(), err }
                }
            })?;
        Ok(RunWriter { file, w: csv::Writer::from_writer(f) })
    }

    /// Continue a `run.csv` (a restarted logger, a resumed run): rows are appended without a
    /// second header; a file that is empty or missing (a run stopped before its first row)
    /// gets the header first. A last line a crash cut off (no newline) was never a row: it
    /// is cut away, and the number of bytes removed is returned so the caller can say so.
    pub fn append(path: &std::path::Path) -> Result<(Self, u64), RecordError> {
        use std::io::{Read, Seek, SeekFrom};
        let file = path.display().to_string();
        let io = |err| RecordError::Io { file: file.clone(), err };
        let mut f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(io)?;
        let mut text = Vec::new();
        f.read_to_end(&mut text).map_err(io)?;
        let complete = text.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
        f.set_len(complete as u64).map_err(io)?;
        f.seek(SeekFrom::End(0)).map_err(io)?;
        let w = csv::WriterBuilder::new().has_headers(complete == 0).from_writer(f);
        Ok((RunWriter { file, w }, (text.len() - complete) as u64))
    }

    pub fn write(&mut self, row: &RunRow) -> Result<(), RecordError> {
        self.w.serialize(row).map_err(|err| RecordError::Csv { file: self.file.clone(), err })?;
        self.w.flush().map_err(|err| RecordError::Io { file: self.file.clone(), err })
    }
}
