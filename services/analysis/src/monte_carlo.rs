//! Monte Carlo consistency: ANEES and ANIS across runs at each update, against the 95%
//! chi-square bounds for the number of runs (Bar-Shalom, Li, Kirubarajan, sec. 5.4).
//!
//! At update k with N runs, `N * ANEES_k ~ chi2(3N)` for a consistent filter (3 dof for
//! position, 3 for attitude), and `sum_i NIS_ik ~ chi2(sum_i dof_ik)`.

use serde::Serialize;
use testbed_core::record::RunRow;

use crate::chi2;
use crate::errors::RowError;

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
    /// Average NIS per degree of freedom.
    pub anis: Series,
}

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
/// contribute their NEES (the filter still claims its covariance) but no NIS.
pub fn consistency(runs: &[Vec<RunRow>]) -> Result<Consistency, ConsistencyError> {
    let want = runs.first().ok_or(ConsistencyError::Empty)?.len();
    for (i, r) in runs.iter().enumerate() {
        if r.len() != want {
            return Err(ConsistencyError::Length { run: i, got: r.len(), want });
        }
    }
    let n = runs.len() as f64;
    let mut out = Consistency {
        runs: runs.len(),
        anees_position: Series { value: vec![], lower: vec![], upper: vec![] },
        anees_attitude: Series { value: vec![], lower: vec![], upper: vec![] },
        anis: Series { value: vec![], lower: vec![], upper: vec![] },
    };
    let (lo, hi) = chi2::interval(3.0 * n, 0.95, n);
    for k in 0..want {
        let errs: Vec<RowError> = runs.iter().map(|r| RowError::of(&r[k])).collect();
        for (series, v) in [
            (&mut out.anees_position, errs.iter().map(|e| e.nees_position).sum::<f64>() / n),
            (&mut out.anees_attitude, errs.iter().map(|e| e.nees_attitude).sum::<f64>() / n),
        ] {
            series.value.push(v);
            series.lower.push(lo);
            series.upper.push(hi);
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
        Band {
            mean: s.mean(from),
            lower: s.lower[from],
            upper: s.upper[from],
            inside_fraction: s.inside_fraction(from),
        }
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
    pub runs: usize,
    pub seed_first: u64,
    pub steady_state_after: u32,
    /// Time averages over the steady state, with the fraction of updates inside the 95% bounds.
    pub anees_position: Band,
    pub anees_attitude: Band,
    pub anis: Band,
    /// The same at the first update (linearization from a large initial error).
    pub first_update: FirstBand,
    /// Steady-state position and attitude error over all runs.
    pub position_error_mm: crate::summary::MeanStd,
    pub attitude_error_deg: crate::summary::MeanStd,
}

impl Report {
    /// The report of `runs` (one schedule) whose consistency is `c`; the steady state starts
    /// at update `steady_state_after`.
    pub fn new(
        runs: &[Vec<RunRow>],
        c: &Consistency,
        seed_first: u64,
        steady_state_after: u32,
    ) -> Self {
        let from = (steady_state_after as usize).min(c.anis.value.len().saturating_sub(1));
        let steady = |f: fn(&RunRow) -> f64| {
            crate::summary::MeanStd::of(
                runs.iter().flat_map(|r| r.iter().skip(from).filter(|r| r.updated()).map(f)),
            )
        };
        Report {
            runs: runs.len(),
            seed_first,
            steady_state_after,
            anees_position: Band::of(&c.anees_position, from),
            anees_attitude: Band::of(&c.anees_attitude, from),
            anis: Band::of(&c.anis, from),
            first_update: FirstBand {
                anees_position: c.anees_position.value[0],
                anees_attitude: c.anees_attitude.value[0],
                anis: c.anis.value[0],
            },
            position_error_mm: steady(|r| (r.estimate().p - r.truth().p).norm() * 1e3),
            attitude_error_deg: steady(|r| r.estimate().q.angle_to(&r.truth().q).to_degrees()),
        }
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
            "# Monte Carlo consistency ({} runs)\n\n\
             Steady state (after update {}): position error {:.3} +/- {:.3} mm, attitude error \
             {:.4} +/- {:.4} deg.\n\n\
             | statistic | time average | 95% bounds per update | updates inside |\n\
             |---|---|---|---|\n{}{}{}\n\
             At the first update: ANEES position {:.2}, attitude {:.2}, ANIS per dof {:.3}.\n",
            self.runs,
            self.steady_state_after,
            self.position_error_mm.mean,
            self.position_error_mm.std,
            self.attitude_error_deg.mean,
            self.attitude_error_deg.std,
            row("ANEES position (3 dof)", &self.anees_position),
            row("ANEES attitude (3 dof)", &self.anees_attitude),
            row("ANIS per dof", &self.anis),
            self.first_update.anees_position,
            self.first_update.anees_attitude,
            self.first_update.anis,
        )
    }
}

/// The per-update series as CSV: update, ANEES position and attitude with their bounds, ANIS
/// per dof with its bounds.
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
    ])?;
    for k in 0..c.anis.value.len() {
        w.write_record([
            k.to_string(),
            c.anees_position.value[k].to_string(),
            c.anees_attitude.value[k].to_string(),
            c.anees_position.lower[k].to_string(),
            c.anees_position.upper[k].to_string(),
            c.anis.value[k].to_string(),
            c.anis.lower[k].to_string(),
            c.anis.upper[k].to_string(),
        ])?;
    }
    w.flush()?;
    Ok(())
}
