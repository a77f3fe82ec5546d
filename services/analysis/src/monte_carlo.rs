//! Monte Carlo consistency: ANEES and ANIS across runs at each update, against the 95%
//! chi-square bounds for the number of runs (Bar-Shalom, Li, Kirubarajan, sec. 5.4).
//!
//! At update k with N runs, `N * ANEES_k ~ chi2(3N)` for a consistent filter (3 dof for
//! position, 3 for attitude), and `sum_i NIS_ik ~ chi2(sum_i dof_ik)`. Per axis of the camera
//! the same with 1 dof: `N * ANEES_k ~ chi2(N)`.

use serde::Serialize;
use testbed_estimator::record::RunRow;

use crate::chi2;
use crate::errors::{RowError, TruthUncertainty};

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Series {
    /// Per update index: the average over runs and its bounds.
    pub value: Vec<f64>,
    pub lower: Vec<f64>,
    pub upper: Vec<f64>,
}

impl Series {
    /// Fraction of updates from `from` on that lie inside the bounds.
    pub fn inside_fraction(&self, from: usize) -> f64 {
        let idx: Vec<usize> = (from..self.value.len()).collect();
        idx.iter()
            .filter(|&&k| self.value[k] >= self.lower[k] && self.value[k] <= self.upper[k])
            .count() as f64
            / idx.len() as f64
    }

    /// Mean over updates from `from` on.
    pub fn mean(&self, from: usize) -> f64 {
        let v = &self.value[from.min(self.value.len())..];
        v.iter().sum::<f64>() / v.len() as f64
    }
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Consistency {
    pub runs: usize,
    pub anees_position: Series,
    pub anees_attitude: Series,
    /// The same against each estimate's covariance plus the truth's, when it is known.
    pub anees_position_truth: Option<Series>,
    pub anees_attitude_truth: Option<Series>,
    /// Average NIS per degree of freedom.
    pub anis: Series,
    /// Per camera axis ([`CAMERA_AXES`]), the 1-dof ANEES of position then attitude.
    pub anees_camera_axes: Vec<Series>,
}

/// The camera's axes the per-axis ANEES is taken along, position then attitude (OpenCV's
/// camera frame: x right, y down, z along the line of sight; a rotation about y turns the
/// view across, about z rolls it).
pub const CAMERA_AXES: [&str; 6] = [
    "position x (across)",
    "position y (down)",
    "position z (range)",
    "attitude x (tilt)",
    "attitude y (pan)",
    "attitude z (roll)",
];

#[derive(Debug, thiserror::Error)]
pub enum ConsistencyError {
    #[error(
        "run {run} has {got} frames, run 0 has {want}: Monte Carlo runs must share one schedule"
    )]
    Length { run: usize, got: usize, want: usize },
    #[error("no runs")]
    Empty,
}

/// Consistency over runs that share one schedule (the same frame count). Starved frames
/// contribute their NEES (the filter still claims its covariance) but no NIS. With `truth`,
/// the ANEES against `P + P_truth` too.
pub fn consistency(
    runs: &[Vec<RunRow>],
    truth: Option<&TruthUncertainty>,
) -> Result<Consistency, ConsistencyError> {
    let want = runs.first().ok_or(ConsistencyError::Empty)?.len();
    for (i, r) in runs.iter().enumerate() {
        if r.len() != want {
            return Err(ConsistencyError::Length { run: i, got: r.len(), want });
        }
    }
    let n = runs.len() as f64;
    let empty = || Series { value: vec![], lower: vec![], upper: vec![] };
    let mut out = Consistency {
        runs: runs.len(),
        anees_position: empty(),
        anees_attitude: empty(),
        anees_position_truth: truth.map(|_| empty()),
        anees_attitude_truth: truth.map(|_| empty()),
        anis: empty(),
        anees_camera_axes: vec![empty(); CAMERA_AXES.len()],
    };
    let (lo, hi) = chi2::interval(3.0 * n, 0.95, n);
    let (lo1, hi1) = chi2::interval(n, 0.95, n);
    for k in 0..want {
        let errs: Vec<RowError> = runs.iter().map(|r| RowError::of(&r[k], truth)).collect();
        let mean = |f: fn(&RowError) -> f64| errs.iter().map(f).sum::<f64>() / n;
        for (series, v) in [
            (Some(&mut out.anees_position), mean(|e| e.nees_position)),
            (Some(&mut out.anees_attitude), mean(|e| e.nees_attitude)),
            (out.anees_position_truth.as_mut(), mean(|e| e.nees_position_truth)),
            (out.anees_attitude_truth.as_mut(), mean(|e| e.nees_attitude_truth)),
        ] {
            if let Some(series) = series {
                series.value.push(v);
                series.lower.push(lo);
                series.upper.push(hi);
            }
        }
        for (i, series) in out.anees_camera_axes.iter_mut().enumerate() {
            series.value.push(errs.iter().map(|e| e.nees_camera_axes[i]).sum::<f64>() / n);
            series.lower.push(lo1);
            series.upper.push(hi1);
        }
        let nis: f64 = runs.iter().map(|r| r[k].nis).sum();
        let dof: f64 = runs.iter().map(|r| r[k].nis_dof as f64).sum();
        let (l, h) = chi2::interval(dof, 0.95, dof);
        out.anis.value.push(nis / dof);
        out.anis.lower.push(l);
        out.anis.upper.push(h);
    }
    Ok(out)
}

/// A statistic's time average over the steady state, with its per-update 95% bounds and the
/// fraction of updates inside them.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Band {
    pub mean: f64,
    pub lower: f64,
    pub upper: f64,
    pub inside_fraction: f64,
}

impl Band {
    fn of(s: &Series, from: usize) -> Self {
        Band::over(s, &(from..s.value.len()).collect::<Vec<_>>())
    }

    /// Over the updates `idx`: the mean statistic, the mean of its per-update bounds, and the
    /// fraction of those updates inside their own bounds.
    fn over(s: &Series, idx: &[usize]) -> Self {
        let n = idx.len().max(1) as f64;
        let mean = |v: &[f64]| idx.iter().map(|&k| v[k]).sum::<f64>() / n;
        let inside =
            idx.iter().filter(|&&k| s.value[k] >= s.lower[k] && s.value[k] <= s.upper[k]).count();
        Band {
            mean: mean(&s.value),
            lower: mean(&s.lower),
            upper: mean(&s.upper),
            inside_fraction: inside as f64 / n,
        }
    }

    fn verdict(&self) -> &'static str {
        if self.mean < self.lower {
            "below"
        } else if self.mean > self.upper {
            "above"
        } else {
            "inside"
        }
    }
}

/// The Monte Carlo's statistics at one station: its steady-state updates only, so a far end
/// that is too pessimistic cannot average with a near end that is too optimistic.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StationBand {
    pub station: u32,
    pub range_m: f64,
    /// Run 0's; `turntable_varies` when the runs turned the body differently here
    /// (`--vary-turntable-deg`).
    pub turntable_deg: f64,
    pub turntable_varies: bool,
    pub light_level: f64,
    pub light_arm_deg: f64,
    pub light_elevation_deg: f64,
    pub updates: usize,
    pub anees_position: Band,
    pub anees_attitude: Band,
    /// Against `P + P_truth`, when the truth's uncertainty is known.
    pub anees_position_truth: Option<Band>,
    pub anees_attitude_truth: Option<Band>,
    pub anis: Band,
    /// ANIS per dof at the station's first update, pooled over the runs: the one update whose
    /// innovation covariance is the innovations' own when the filter models errors that repeat
    /// at rest (`estimator.repeat_noise`). Frame k after it carries the information the k-th
    /// repetition adds (`estimator::repeat_sigma`): the same posterior as the station's mean
    /// measurement, but a noise its innovation does not have, so `anis` there falls below its
    /// band by construction. Without the repeat model both read alike.
    pub anis_first: Band,
    pub position_error_mm: crate::summary::MeanStd,
    /// Per camera axis ([`CAMERA_AXES`]), 1 dof each.
    pub anees_camera_axes: Vec<Band>,
}

impl StationBand {
    /// The camera axes ([`CAMERA_AXES`]) whose ANEES is outside its bounds, with the verdict.
    pub fn axes_outside(&self) -> Vec<(&'static str, &'static str)> {
        CAMERA_AXES
            .iter()
            .zip(&self.anees_camera_axes)
            .filter(|(_, b)| b.verdict() != "inside")
            .map(|(name, b)| (*name, b.verdict()))
            .collect()
    }
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FirstBand {
    pub anees_position: f64,
    pub anees_attitude: f64,
    pub anis: f64,
}

/// What a Monte Carlo run reports (monte_carlo.json, summary.md).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Report {
    /// What was repeated: "direct" (no images) or "rendered" (the processes, on images).
    pub kind: String,
    pub runs: usize,
    pub seed_first: u64,
    pub steady_state_after: u32,
    /// Time averages over the steady state, with the fraction of updates inside the 95% bounds.
    pub anees_position: Band,
    pub anees_attitude: Band,
    pub anees_position_truth: Option<Band>,
    pub anees_attitude_truth: Option<Band>,
    pub anis: Band,
    /// The same at the first update (linearization from a large initial error).
    pub first_update: FirstBand,
    /// Steady-state position and attitude error over all runs.
    pub position_error_mm: crate::summary::MeanStd,
    pub attitude_error_deg: crate::summary::MeanStd,
    /// The same per station (steady-state updates), in schedule order.
    pub stations: Vec<StationBand>,
}

impl Report {
    /// The report of `runs` (one schedule) whose consistency is `c`; the steady state starts
    /// at update `steady_state_after`.
    pub fn new(
        runs: &[Vec<RunRow>],
        c: &Consistency,
        seed_first: u64,
        steady_state_after: u32,
        kind: &str,
    ) -> Self {
        let from = (steady_state_after as usize).min(c.anis.value.len().saturating_sub(1));
        let steady = |f: fn(&RunRow) -> f64| {
            crate::summary::MeanStd::of(
                runs.iter().flat_map(|r| r.iter().skip(from).filter(|r| r.updated()).map(f)),
            )
        };
        Report {
            kind: kind.into(),
            runs: runs.len(),
            seed_first,
            steady_state_after,
            anees_position: Band::of(&c.anees_position, from),
            anees_attitude: Band::of(&c.anees_attitude, from),
            anees_position_truth: c.anees_position_truth.as_ref().map(|s| Band::of(s, from)),
            anees_attitude_truth: c.anees_attitude_truth.as_ref().map(|s| Band::of(s, from)),
            anis: Band::of(&c.anis, from),
            first_update: FirstBand {
                anees_position: c.anees_position.value[0],
                anees_attitude: c.anees_attitude.value[0],
                anis: c.anis.value[0],
            },
            position_error_mm: steady(|r| (r.estimate().p - r.truth().p).norm() * 1e3),
            attitude_error_deg: steady(|r| r.estimate().q.angle_to(&r.truth().q).to_degrees()),
            stations: stations(runs, c, from),
        }
    }

    /// Whether every station's ANEES (position and attitude) lies inside its bounds.
    pub fn consistent_at_every_station(&self) -> bool {
        self.stations.iter().all(|s| {
            s.anees_position.verdict() == "inside" && s.anees_attitude.verdict() == "inside"
        })
    }

    /// Whether every station's ANEES along each camera axis lies inside its bounds.
    pub fn consistent_per_axis_at_every_station(&self) -> bool {
        self.stations.iter().all(|s| s.axes_outside().is_empty())
    }

    /// The same against `P + P_truth`; `None` without a truth model.
    pub fn consistent_with_truth_at_every_station(&self) -> Option<bool> {
        let inside = |b: &Option<Band>| b.as_ref().map(|b| b.verdict() == "inside");
        self.stations
            .iter()
            .map(|s| Some(inside(&s.anees_position_truth)? && inside(&s.anees_attitude_truth)?))
            .collect::<Option<Vec<bool>>>()
            .map(|v| v.iter().all(|x| *x))
    }

    pub fn to_markdown(&self) -> String {
        let row = |name: &str, b: &Band| {
            format!(
                "| {name} | {:.3} | [{:.3}, {:.3}] | {:.0}% |\n",
                b.mean,
                b.lower,
                b.upper,
                100.0 * b.inside_fraction
            )
        };
        format!(
            "# Monte Carlo consistency ({} {} runs)\n\n\
             Steady state (after update {}): position error {:.3} +/- {:.3} mm, attitude error \
             {:.4} +/- {:.4} deg.\n\n\
             | statistic | time average | 95% bounds per update | updates inside |\n\
             |---|---|---|---|\n{}{}{}{}\n\
             At the first update: ANEES position {:.2}, attitude {:.2}, ANIS per dof {:.3}.\n",
            self.runs,
            self.kind,
            self.steady_state_after,
            self.position_error_mm.mean,
            self.position_error_mm.std,
            self.attitude_error_deg.mean,
            self.attitude_error_deg.std,
            row("ANEES position (3 dof)", &self.anees_position),
            row("ANEES attitude (3 dof)", &self.anees_attitude),
            match (&self.anees_position_truth, &self.anees_attitude_truth) {
                (Some(p), Some(a)) =>
                    row("ANEES position, against P + P_truth", p)
                        + &row("ANEES attitude, against P + P_truth", a),
                _ => String::new(),
            },
            row("ANIS per dof", &self.anis),
            self.first_update.anees_position,
            self.first_update.anees_attitude,
            self.first_update.anis,
        ) + &self.stations_markdown()
    }

    fn stations_markdown(&self) -> String {
        let truth = self.anees_position_truth.is_some();
        let mut s = String::from(
            "\n## Per station (steady-state updates)\n\n\
             | station | range (m) | turntable (deg) | light | arm / elevation (deg) | updates | \
             position error (mm) | ANEES position | ANEES attitude | 95% bounds | ANIS per dof | \
             ANIS per dof, first update | its 95% bounds |",
        );
        s += if truth { " with P_truth: position | attitude |\n" } else { "\n" };
        s += "|---|---|---|---|---|---|---|---|---|---|---|---|---|";
        s += if truth { "---|---|\n" } else { "\n" };
        for st in &self.stations {
            let b = |x: &Band| format!("{:.2} ({})", x.mean, x.verdict());
            let with_truth = match (&st.anees_position_truth, &st.anees_attitude_truth) {
                (Some(p), Some(a)) => format!(" {} | {} |", b(p), b(a)),
                _ => String::new(),
            };
            let turntable = match st.turntable_varies {
                true => "per run".to_string(),
                false => format!("{:.1}", st.turntable_deg),
            };
            s.push_str(&format!(
                "| {} | {:.3} | {} | {:.2} | {:.0} / {:.0} | {} | {:.3} +/- {:.3} | {} | {} | [{:.2}, {:.2}] | {} | {:.3} ({}) | [{:.3}, {:.3}] |{with_truth}\n",
                st.station,
                st.range_m,
                turntable,
                st.light_level,
                st.light_arm_deg,
                st.light_elevation_deg,
                st.updates,
                st.position_error_mm.mean,
                st.position_error_mm.std,
                b(&st.anees_position),
                b(&st.anees_attitude),
                st.anees_position.lower,
                st.anees_position.upper,
                b(&st.anis),
                st.anis_first.mean,
                st.anis_first.verdict(),
                st.anis_first.lower,
                st.anis_first.upper,
            ));
        }
        let yes = |b: bool| if b { "yes" } else { "no" };
        s.push_str(&format!(
            "\nEvery station inside its bounds (position and attitude): {}.\n",
            yes(self.consistent_at_every_station())
        ));
        if let Some(b) = self.consistent_with_truth_at_every_station() {
            s.push_str(&format!(
                "Every station inside its bounds against P + P_truth (the stage's budget and the \
                 rig calibration's record): {}.\n",
                yes(b)
            ));
        }
        s += &self.axes_markdown();
        s.push_str(
            "\nWhere the filter models errors that repeat at rest, a station's first update is the \
             one whose innovations its NIS tests; each later frame is given the information its \
             repetition adds, not its innovation's noise, so the steady-state ANIS falls below \
             its band by design.\n",
        );
        s
    }

    /// The per-station ANEES along each camera axis, and which lie outside.
    fn axes_markdown(&self) -> String {
        let Some(first) = self.stations.first() else { return String::new() };
        let bounds =
            first.anees_camera_axes.first().map_or((f64::NAN, f64::NAN), |b| (b.lower, b.upper));
        let mut s = format!(
            "\n## Per station and camera axis (1 dof each, 95% bounds [{:.2}, {:.2}])\n\n\
             A 3-dof ANEES inside its band can hide one direction optimistic and the others \
             cautious (the weakest direction of a pose from a surface far off: across the view \
             against pan).\n\n| station | range (m) |",
            bounds.0, bounds.1
        );
        for name in CAMERA_AXES {
            s += &format!(" {name} |");
        }
        s += "\n|---|---|";
        s += &"---|".repeat(CAMERA_AXES.len());
        s += "\n";
        for st in &self.stations {
            s += &format!("| {} | {:.3} |", st.station, st.range_m);
            for b in &st.anees_camera_axes {
                s += &match b.verdict() {
                    "inside" => format!(" {:.2} |", b.mean),
                    v => format!(" **{:.2}** ({v}) |", b.mean),
                };
            }
            s += "\n";
        }
        let yes = if self.consistent_per_axis_at_every_station() { "yes" } else { "no" };
        s + &format!("\nEvery station inside its bounds along every camera axis: {yes}.\n")
    }
}

/// Per station of the shared schedule (the station of each update is run 0's): the bands
/// over its updates from `from` on.
fn stations(runs: &[Vec<RunRow>], c: &Consistency, from: usize) -> Vec<StationBand> {
    let Some(schedule) = runs.first() else { return Vec::new() };
    let mut order: Vec<u32> = Vec::new();
    for r in schedule {
        if !order.contains(&r.station) {
            order.push(r.station);
        }
    }
    order
        .into_iter()
        .filter_map(|station| {
            let idx: Vec<usize> =
                (from..schedule.len()).filter(|&k| schedule[k].station == station).collect();
            let k0 = schedule.iter().position(|r| r.station == station)?;
            let first = &schedule[k0];
            (!idx.is_empty()).then(|| StationBand {
                station,
                range_m: first.range_m,
                turntable_deg: first.turntable_deg,
                turntable_varies: runs.iter().any(|r| {
                    r.iter().any(|x| {
                        x.station == station && (x.turntable_deg - first.turntable_deg).abs() > 0.05
                    })
                }),
                light_level: first.light_level,
                light_arm_deg: first.light_arm_deg,
                light_elevation_deg: first.light_elevation_deg,
                updates: idx.len(),
                anees_position: Band::over(&c.anees_position, &idx),
                anees_attitude: Band::over(&c.anees_attitude, &idx),
                anees_position_truth: c.anees_position_truth.as_ref().map(|s| Band::over(s, &idx)),
                anees_attitude_truth: c.anees_attitude_truth.as_ref().map(|s| Band::over(s, &idx)),
                anis: Band::over(&c.anis, &idx),
                anis_first: Band::over(&c.anis, &[k0]),
                position_error_mm: crate::summary::MeanStd::of(runs.iter().flat_map(|r| {
                    idx.iter()
                        .filter(|&&k| r[k].updated())
                        .map(|&k| (r[k].estimate().p - r[k].truth().p).norm() * 1e3)
                })),
                anees_camera_axes: c
                    .anees_camera_axes
                    .iter()
                    .map(|s| Band::over(s, &idx))
                    .collect(),
            })
        })
        .collect()
}

/// The per-update series as CSV: update, ANEES position and attitude with their bounds, ANIS
/// per dof with its bounds, then the 1-dof ANEES per camera axis with its bounds.
pub fn write_consistency_csv(path: &std::path::Path, c: &Consistency) -> Result<(), csv::Error> {
    let mut w = csv::Writer::from_path(path)?;
    w.write_record([
        "update",
        "anees_position",
        "anees_attitude",
        "nees_lower",
        "nees_upper",
        "anis_per_dof",
        "anis_lower",
        "anis_upper",
        "anees_position_cam_x",
        "anees_position_cam_y",
        "anees_position_cam_z",
        "anees_attitude_cam_x",
        "anees_attitude_cam_y",
        "anees_attitude_cam_z",
        "axis_lower",
        "axis_upper",
    ])?;
    for k in 0..c.anis.value.len() {
        let axes = &c.anees_camera_axes;
        let mut record = vec![
            k.to_string(),
            c.anees_position.value[k].to_string(),
            c.anees_attitude.value[k].to_string(),
            c.anees_position.lower[k].to_string(),
            c.anees_position.upper[k].to_string(),
            c.anis.value[k].to_string(),
            c.anis.lower[k].to_string(),
            c.anis.upper[k].to_string(),
        ];
        record.extend(axes.iter().map(|s| s.value[k].to_string()));
        record.extend([axes[0].lower[k].to_string(), axes[0].upper[k].to_string()]);
        w.write_record(record)?;
    }
    w.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame at `station` with the given NIS, truth and estimate at the identity.
    fn row(station: u32, nis: f64, nis_dof: u32) -> RunRow {
        RunRow {
            station,
            nis,
            nis_dof,
            n_accepted: nis_dof / 2,
            true_qw: 1.0,
            est_qw: 1.0,
            cov_p_xx: 1e-6,
            cov_p_yy: 1e-6,
            cov_p_zz: 1e-6,
            cov_th_xx: 1e-6,
            cov_th_yy: 1e-6,
            cov_th_zz: 1e-6,
            ..RunRow::default()
        }
    }

    #[test]
    fn a_station_s_first_update_is_tested_apart_from_its_repetitions() {
        // Three runs, two stations of two frames: each station's first update as predicted
        // (NIS = dof), the repetition a tenth of it.
        let run = || vec![row(0, 40.0, 40), row(0, 4.0, 40), row(1, 38.0, 40), row(1, 4.0, 40)];
        let runs = vec![run(), run(), run()];
        let c = consistency(&runs, None).unwrap();
        let report = Report::new(&runs, &c, 1, 0, "rendered");
        let st = &report.stations[1];
        assert!((st.anis_first.mean - 0.95).abs() < 1e-12, "{}", st.anis_first.mean);
        // chi2(120) / 120 at 95%: [0.763, 1.268].
        assert!(
            (st.anis_first.lower - 0.763).abs() < 0.01
                && (st.anis_first.upper - 1.268).abs() < 0.01
        );
        assert_eq!(st.anis_first.verdict(), "inside");
        assert!((st.anis.mean - 0.525).abs() < 1e-12);
        assert_eq!(st.anis.verdict(), "below");
        let md = report.to_markdown();
        assert!(md.contains("| 0.950 (inside) | [0.763, 1.268] |"), "{md}");
    }

    #[test]
    fn an_error_along_one_camera_axis_is_found_where_the_3_dof_anees_passes() {
        // 20 runs, 1 mm 1-sigma on every axis, each 1.73 mm off along one body axis: NEES 3
        // (inside the 3-dof band), all of it along one axis.
        let off = 3f64.sqrt() * 1e-3;
        let runs_with = |q: nalgebra::UnitQuaternion<f64>| -> Vec<Vec<RunRow>> {
            let (w, x, y, z) = (q.w, q.i, q.j, q.k);
            let r = RunRow {
                est_px: off,
                est_qw: w,
                est_qx: x,
                est_qy: y,
                est_qz: z,
                true_qw: w,
                true_qx: x,
                true_qy: y,
                true_qz: z,
                ..row(0, 40.0, 40)
            };
            vec![vec![r.clone(), r]; 20]
        };
        let axes = |q| {
            let runs = runs_with(q);
            let c = consistency(&runs, None).unwrap();
            Report::new(&runs, &c, 1, 0, "rendered")
        };
        let report = axes(nalgebra::UnitQuaternion::identity());
        let st = &report.stations[0];
        assert!((st.anees_position.mean - 3.0).abs() < 1e-9);
        assert_eq!(st.anees_position.verdict(), "inside");
        let outside = st.axes_outside();
        assert!(outside.contains(&("position x (across)", "above")), "{outside:?}");
        assert!(outside.contains(&("position y (down)", "below")), "{outside:?}");
        assert!(!report.consistent_per_axis_at_every_station());
        assert!(report.to_markdown().contains("| **3.00** (above) |"));
        // The camera turned a quarter about the body's z: that body x error lies along its y.
        let turned = axes(nalgebra::UnitQuaternion::from_axis_angle(
            &nalgebra::Vector3::z_axis(),
            std::f64::consts::FRAC_PI_2,
        ));
        let c = &turned.stations[0].anees_camera_axes;
        assert!((c[1].mean - 3.0).abs() < 1e-9 && c[0].mean < 1e-9, "{c:?}");
    }
}
