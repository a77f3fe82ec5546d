//! What a run exists to produce: the characterization of the estimate against truth.
//! Everything here is computed from `run.csv` rows alone, so any figure can be reproduced
//! from the CSV.

pub mod calibration_figures;
pub mod characterization;
pub mod chi2;
pub mod compare;
pub mod errors;
pub mod figures;
pub mod latency_figures;
pub mod monte_carlo;
pub mod noise;
pub mod read;
pub mod report;
pub mod summary;
