//! A run's report, written one way for every kind of run (through the processes, in process,
//! or `testbed analyze` later): summary.json, summary.md and the figures, all from run.csv.

use std::path::{Path, PathBuf};

use testbed_config::Config;
use testbed_estimator::record::RunRow;

use crate::errors::TruthUncertainty;
use crate::figures::{write_figures, FigureError};
use crate::read::{read_run_csv, ReadError, RunData};
use crate::summary::{summarize, Summary, SummaryError, SummaryParams};
use testbed_scene::truth::TruthModel;

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(transparent)]
    Read(#[from] ReadError),
    #[error("{file}: {err}")]
    Summary { file: String, err: SummaryError },
    #[error(transparent)]
    Figure(#[from] FigureError),
    #[error("writing {file}: {err}")]
    Write { file: String, err: std::io::Error },
}

impl SummaryParams {
    /// The run's parameters; `truth` the stage's budget for it (`testbed_stage::budget`).
    pub fn from_config(config: &Config, truth: Option<TruthModel>) -> Self {
        SummaryParams {
            steady_state_after: config.run.steady_state_after,
            converged_position_m: config.run.converged_position_m,
            sigma_pixel: config.face_on_sigma_px(),
            truth: truth.map(|m| TruthUncertainty::new(m, &config.stage.geometry)),
        }
    }
}

/// Read a run's CSV (its warnings to stderr: a truncated last row is reported and skipped)
/// and summarize it: every summary is computed from the CSV as written, so it can be
/// reproduced from it alone. Only each station's final attempt is summarized (see
/// [`crate::read::final_attempts`]); those rows are returned with the summary.
pub fn summarize_csv(
    csv: &Path,
    config: &Config,
    truth: Option<TruthModel>,
) -> Result<(Vec<RunRow>, Summary), ReportError> {
    summarize_run(csv, &read_run_csv(csv)?, config, truth)
}

/// The same for a run.csv already read (`data`, from the file `csv`).
pub fn summarize_run(
    csv: &Path,
    data: &RunData,
    config: &Config,
    truth: Option<TruthModel>,
) -> Result<(Vec<RunRow>, Summary), ReportError> {
    for w in &data.warnings {
        eprintln!("warning: {w}");
    }
    let rows = crate::read::final_attempts(&data.rows);
    if rows.len() < data.rows.len() {
        eprintln!(
            "note: {}: {} rows of earlier attempts at redone stations are kept in the file and \
             left out of the summary",
            csv.display(),
            data.rows.len() - rows.len()
        );
    }
    let summary = summarize(&rows, &SummaryParams::from_config(config, truth))
        .map_err(|err| ReportError::Summary { file: csv.display().to_string(), err })?;
    Ok((rows, summary))
}

fn write(path: PathBuf, text: &str) -> Result<(), ReportError> {
    std::fs::write(&path, text)
        .map_err(|err| ReportError::Write { file: path.display().to_string(), err })
}

/// Write summary.json and summary.md (a title, the summary's tables, then `extra`) into
/// `dir`; returns the markdown.
pub fn write_summary(
    dir: &Path,
    title: &str,
    summary: &Summary,
    extra: &str,
) -> Result<String, ReportError> {
    let json = serde_json::to_string_pretty(summary).unwrap_or_default() + "\n";
    write(dir.join("summary.json"), &json)?;
    let md = format!("# {title}\n\n{}{extra}", summary.to_markdown());
    write(dir.join("summary.md"), &md)?;
    Ok(md)
}

/// The whole report of a run: the summary files and the figures. Returns the markdown.
pub fn write_run_report(
    dir: &Path,
    title: &str,
    rows: &[RunRow],
    summary: &Summary,
    sigma_pixel: f64,
    extra: &str,
) -> Result<String, ReportError> {
    let md = write_summary(dir, title, summary, extra)?;
    write_figures(rows, summary, sigma_pixel, dir)?;
    crate::characterization::write(dir, title, rows, summary)?;
    Ok(md)
}

/// Write estimate.tum and truth.tum into `dir` (TUM trajectory format, as evo reads it):
/// `timestamp tx ty tz qx qy qz qw`, the pose of the camera in the world frame (here the body
/// frame): the camera's position `p` and the camera-to-body rotation, which is `q^-1` since
/// `q` maps body to camera. Returns the files written.
pub fn write_tum(rows: &[RunRow], dir: &Path) -> Result<Vec<PathBuf>, ReportError> {
    use std::fmt::Write;
    let mut files = Vec::new();
    for (name, pose) in
        [("estimate.tum", RunRow::estimate as fn(&RunRow) -> _), ("truth.tum", RunRow::truth)]
    {
        let mut text =
            String::from("# timestamp tx ty tz qx qy qz qw  (camera in the body frame; m, s)\n");
        for r in rows {
            let p = pose(r);
            let q = p.q.inverse();
            let q = q.quaternion();
            let _ = writeln!(
                text,
                "{:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
                r.t_s, p.p.x, p.p.y, p.p.z, q.i, q.j, q.k, q.w
            );
        }
        let path = dir.join(name);
        write(path.clone(), &text)?;
        files.push(path);
    }
    Ok(files)
}

/// The original Python testbed's published direct-simulation figures beside this run's.
/// The comparison with the original Python testbed's published results; `s` must be a run
/// under its conditions (`testbed_sim::direct_run::original_conditions`), in `dir`.
pub fn against_the_original(s: &Summary, dir: &str) -> String {
    let fu = s.first_update.as_ref();
    format!(
        "## Against the original Python testbed\n\n\
         Both under the original's simulated conditions: a rig exactly as believed, 140 \
         landmarks, isotropic 0.7 px noise (assumed by the filter too), 5% dropout, no \
         outliers, 0.6 to 0.2 m (this project's run of them: {dir}).\n\n\
         | figure | original | this filter |\n|---|---|---|\n\
         | steady-state position error | 0.31 +/- 0.19 mm | {:.3} +/- {:.3} mm |\n\
         | attitude error | 0.085 deg | {:.4} deg |\n\
         | convergence from 114 mm / 10 deg | first update | {:.2} mm, {:.3} deg after the first \
         update |\n\
         | residual RMS against assumed | 0.67 px against 0.7 px | {:.3} px against {:.3} px |\n",
        s.position_error_mm.mean,
        s.position_error_mm.std,
        s.attitude_error_deg.mean,
        fu.map_or(f64::NAN, |f| f.position_error_mm),
        fu.map_or(f64::NAN, |f| f.attitude_error_deg),
        s.residual_rms_px,
        s.sigma_pixel_assumed
    )
}
