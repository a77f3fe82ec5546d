//! Chi-square bounds for consistency tests (statrs provides the quantiles).

use statrs::distribution::{ChiSquared, ContinuousCDF};

/// Two-sided interval holding a chi-square(dof) variable with probability `p`, divided by
/// `scale`: the bounds of an average of `scale` chi-square variables whose dof sum to `dof`.
pub fn interval(dof: f64, p: f64, scale: f64) -> (f64, f64) {
    match ChiSquared::new(dof) {
        Ok(c) => {
            let a = (1.0 - p) / 2.0;
            (c.inverse_cdf(a) / scale, c.inverse_cdf(1.0 - a) / scale)
        }
        Err(_) => (f64::NAN, f64::NAN),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn textbook_values() {
        // chi2(3): 2.5% 0.2158, 97.5% 9.3484 (Bar-Shalom, Table 1.5.4-1).
        let (lo, hi) = super::interval(3.0, 0.95, 1.0);
        assert!((lo - 0.2158).abs() < 1e-3 && (hi - 9.3484).abs() < 1e-3, "{lo} {hi}");
        // 50 runs of a 3-dof NEES: chi2(150) / 50 lies in [2.36, 3.72].
        let (lo, hi) = super::interval(150.0, 0.95, 50.0);
        assert!((lo - 2.36).abs() < 0.01 && (hi - 3.72).abs() < 0.01, "{lo} {hi}");
    }
}
