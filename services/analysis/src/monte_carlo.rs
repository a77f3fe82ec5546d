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
