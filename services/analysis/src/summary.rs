//! The run summary: steady-state errors, convergence, residuals against the assumed pixel
//! noise, 3-sigma containment, NEES and NIS with their chi-square bounds, and a per-station
//! table. Computed from rows alone.

use serde::Serialize;
use testbed_estimator::record::RunRow;

use crate::chi2;
use crate::errors::{RowError, TruthUncertainty};

/// What the summary needs beyond the rows (all from the run's copy of config.yaml).
#[derive(Debug, Clone)]
pub struct SummaryParams {
    /// Updates excluded from the steady state (the convergence transient).
    pub steady_state_after: u32,
    pub converged_position_m: f64,
    pub sigma_pixel: f64,
    /// The truth's own uncertainty, for the NEES against `P + P_truth` beside the plain one.
    pub truth: Option<TruthUncertainty>,
}

#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
    pub n: usize,
}

impl MeanStd {
    /// Mean and sample standard deviation (n - 1).
    pub fn of(xs: impl IntoIterator<Item = f64>) -> Self {
        let xs: Vec<f64> = xs.into_iter().collect();
        let n = xs.len();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = if n > 1 {
            xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64
        } else {
            f64::NAN
        };
        MeanStd { mean, std: var.sqrt(), n }
    }
}

/// A time-averaged consistency statistic with its 95% chi-square interval.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Bounded {
    pub mean: f64,
    pub lower: f64,
    pub upper: f64,
    pub inside: bool,
}

impl Bounded {
    fn new(mean: f64, (lower, upper): (f64, f64)) -> Self {
        Bounded { mean, lower, upper, inside: mean >= lower && mean <= upper }
    }
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FirstUpdate {
    pub position_error_mm: f64,
    pub attitude_error_deg: f64,
    pub iterations: u32,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StationSummary {
    pub station: u32,
    pub range_m: f64,
    pub turntable_deg: f64,
    pub light_level: f64,
    pub light_arm_deg: f64,
    pub light_elevation_deg: f64,
    /// Means over the station's frames (see `RunRow`): the phase angle, the light's incidence
    /// at the sub-camera point, and the landmarks in view lit and shadowed by the truth.
    pub phase_deg: f64,
    pub incidence_deg: f64,
    pub lit_in_view: f64,
    pub shadowed_in_view: f64,
    pub frames: usize,
    /// Steady-state updates at this station.
    pub updates: usize,
    pub position_error_mm: MeanStd,
    pub attitude_error_deg: MeanStd,
    /// Mean reported 1-sigma along the camera-to-body axis components (mm): sqrt(trace/3).
    pub position_sigma_mm: f64,
    pub accepted_mean: f64,
    pub gated_mean: f64,
    pub nis_per_dof: f64,
    /// Mean NEES at this station (3 dof each) against the 95% interval for its updates taken
    /// as independent. They are not (a station's frames at rest repeat the same pixel
    /// errors), so for one run the interval is indicative; a Monte Carlo's per-station ANEES
    /// is the test.
    pub nees_position: Bounded,
    pub nees_attitude: Bounded,
    /// The same against the estimate's covariance plus the truth's (`SummaryParams::truth`).
    pub nees_position_truth: Option<Bounded>,
    pub nees_attitude_truth: Option<Bounded>,
}

impl StationSummary {
    /// Where the station stood and how it was lit, `[stand-off, turntable, arm, elevation,
    /// level]` in thousandths (a setting not recorded: `i64::MIN`), so that settings of one
    /// run or of several compare and sort exactly.
    pub fn setting(&self) -> [i64; 5] {
        [
            self.range_m,
            self.turntable_deg,
            self.light_arm_deg,
            self.light_elevation_deg,
            self.light_level,
        ]
        .map(|x| if x.is_finite() { (x * 1000.0).round() as i64 } else { i64::MIN })
    }
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    pub frames: usize,
    pub starved_frames: usize,
    /// Frames the filter coasted through: too few landmarks predicted in view (natural path).
    pub coasted_frames: usize,
    /// Fiducial path: corners of markers found but left out, their edges unrefined, and their
    /// fraction of every corner found.
    pub unrefined_corners: u64,
    pub unrefined_fraction: f64,
    /// Fiducial path: frames whose whole image was searched (the rest were tracked from the
    /// prior).
    pub searched_whole_frames: usize,
    /// The natural front end's account, when the run went through it.
    pub association: Option<Association>,
    pub steady_state_after: u32,
    pub steady_state_updates: usize,
    pub position_error_mm: MeanStd,
    pub attitude_error_deg: MeanStd,
    pub first_update: Option<FirstUpdate>,
    /// Updates until the position error stays below `converged_position_m` for good.
    pub updates_to_converge: Option<usize>,
    pub converged_position_mm: f64,
    /// Pooled RMS per pixel axis of the post-fit residuals, and the sigma the filter assumed.
    pub residual_rms_px: f64,
    pub sigma_pixel_assumed: f64,
    /// Pooled RMS of the residuals in units of each measurement's own sigma: about 1 when the
    /// noise model holds (NaN for a run.csv written before the column existed).
    pub residual_rms_sigma: f64,
    /// Fraction of steady-state updates with every one of the 6 pose components inside 3 sigma,
    /// and the fraction per component (px, py, pz, thx, thy, thz).
    pub inside_3sigma: f64,
    pub inside_3sigma_per_axis: [f64; 6],
    /// Mean NEES (3 dof each) and NIS per degree of freedom over the steady state. The
    /// intervals assume independent samples; successive frames are correlated, so read them as
    /// indicative for one run (the Monte Carlo ANEES is the real test).
    pub nees_position: Bounded,
    pub nees_attitude: Bounded,
    /// The same against `P + P_truth`, when the truth's uncertainty is known.
    pub nees_position_truth: Option<Bounded>,
    pub nees_attitude_truth: Option<Bounded>,
    pub nis_per_dof: Bounded,
    pub stations: Vec<StationSummary>,
    /// Per-stage latency from the stamps, when the run went through the pipeline.
    pub latency: Option<Latency>,
}

/// What association did over a natural-feature run (sums over every frame).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Association {
    /// Associations reported to the filter, and those the truth calls wrong (simulator).
    pub associations: u64,
    pub wrong: u64,
    pub wrong_fraction: f64,
    pub searched: u64,
    pub missed: u64,
    pub tracks_lost: u64,
    pub new_tracks: u64,
    /// Frames associated without a prior (whole map and PnP).
    pub global_frames: usize,
}

impl Association {
    fn of(rows: &[RunRow]) -> Option<Self> {
        if !rows.iter().any(|r| r.predicted > 0 || r.global_association > 0) {
            return None;
        }
        let sum = |f: fn(&RunRow) -> u32| rows.iter().map(|r| f(r) as u64).sum::<u64>();
        let (associations, wrong) = (sum(|r| r.n_obs), sum(|r| r.truth_mismatches));
        Some(Association {
            associations,
            wrong,
            wrong_fraction: wrong as f64 / associations.max(1) as f64,
            searched: sum(|r| r.searched),
            missed: sum(|r| r.missed),
            tracks_lost: sum(|r| r.tracks_lost),
            new_tracks: sum(|r| r.new_tracks),
            global_frames: rows.iter().filter(|r| r.global_association > 0).count(),
        })
    }
}

/// Latency percentiles (ms) from the CLOCK_MONOTONIC stamps every row carries.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Latency {
    pub frames: usize,
    /// Capture to estimate out.
    pub end_to_end_ms: Percentiles,
    pub detect_ms: Percentiles,
    pub estimate_ms: Percentiles,
    /// Everything else: transport and queueing between the stages (capture is stamped when
    /// the frame is complete).
    pub other_ms: Percentiles,
}

#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

impl Percentiles {
    /// Nearest-rank percentiles (no interpolation: every value reported was observed).
    fn of(mut xs: Vec<f64>) -> Self {
        xs.sort_by(f64::total_cmp);
        let rank =
            |p: f64| xs[(((p * xs.len() as f64).ceil() as usize).max(1) - 1).min(xs.len() - 1)];
        Percentiles { p50: rank(0.5), p99: rank(0.99), max: xs[xs.len() - 1] }
    }
}

fn latency(rows: &[RunRow]) -> Option<Latency> {
    let piped: Vec<&RunRow> = rows
        .iter()
        .filter(|r| r.t_detect_out_ns > r.t_detect_in_ns && r.t_estimate_out_ns > r.t_captured_ns)
        .collect();
    if piped.is_empty() {
        return None;
    }
    let ms = |f: &dyn Fn(&RunRow) -> u64| {
        Percentiles::of(piped.iter().map(|r| f(r) as f64 * 1e-6).collect())
    };
    Some(Latency {
        frames: piped.len(),
        end_to_end_ms: ms(&|r| r.t_estimate_out_ns - r.t_captured_ns),
        detect_ms: ms(&|r| r.t_detect_out_ns - r.t_detect_in_ns),
        estimate_ms: ms(&|r| r.t_estimate_out_ns - r.t_estimate_in_ns),
        other_ms: ms(&|r| {
            (r.t_estimate_out_ns - r.t_captured_ns)
                - (r.t_detect_out_ns - r.t_detect_in_ns)
                - (r.t_estimate_out_ns - r.t_estimate_in_ns)
        }),
    })
}

#[derive(Debug, thiserror::Error)]
pub enum SummaryError {
    #[error(
        "no steady-state updates: {frames} frames, the first {after} excluded, {starved} starved"
    )]
    NoSteadyState { frames: usize, after: u32, starved: usize },
}

pub fn summarize(rows: &[RunRow], p: &SummaryParams) -> Result<Summary, SummaryError> {
    let errs: Vec<RowError> = rows.iter().map(|r| RowError::of(r, p.truth.as_ref())).collect();
    let with_truth = p.truth.is_some();
    let steady: Vec<usize> = (0..rows.len())
        .filter(|&i| i >= p.steady_state_after as usize && rows[i].updated())
        .collect();
    let starved = rows.iter().filter(|r| !r.updated()).count();
    if steady.is_empty() {
        return Err(SummaryError::NoSteadyState {
            frames: rows.len(),
            after: p.steady_state_after,
            starved,
        });
    }
    let mm = |i: &usize| errs[*i].position.norm() * 1e3;
    let deg = |i: &usize| errs[*i].attitude.norm().to_degrees();

    let first_update = rows.iter().position(RunRow::updated).map(|i| FirstUpdate {
        position_error_mm: mm(&i),
        attitude_error_deg: deg(&i),
        iterations: rows[i].iterations,
    });
    // The last update above the threshold; convergence is the update after it.
    let updates: Vec<usize> = (0..rows.len()).filter(|&i| rows[i].updated()).collect();
    let updates_to_converge =
        match updates.iter().rposition(|i| errs[*i].position.norm() >= p.converged_position_m) {
            None => Some(1).filter(|_| !updates.is_empty()),
            Some(k) if k + 1 < updates.len() => Some(k + 2),
            Some(_) => None,
        };

    let (sq, sq_sigma, n): (f64, f64, f64) =
        steady.iter().fold((0.0, 0.0, 0.0), |(s, z, n), &i| {
            let m = rows[i].n_accepted as f64;
            (
                s + rows[i].residual_rms_px.powi(2) * m,
                z + rows[i].residual_rms_sigma.powi(2) * m,
                n + m,
            )
        });
    let inside: Vec<[bool; 6]> = steady.iter().map(|&i| errs[i].inside_3sigma(&rows[i])).collect();
    let frac = |f: &dyn Fn(&[bool; 6]) -> bool| {
        inside.iter().filter(|b| f(b)).count() as f64 / inside.len() as f64
    };
    let per_axis: [f64; 6] = std::array::from_fn(|k| frac(&|b: &[bool; 6]| b[k]));

    let n_steady = steady.len() as f64;
    let over_steady = |f: fn(&RowError) -> f64| {
        Bounded::new(
            steady.iter().map(|&i| f(&errs[i])).sum::<f64>() / n_steady,
            chi2::interval(3.0 * n_steady, 0.95, n_steady),
        )
    };
    let nis_sum: f64 = steady.iter().map(|&i| rows[i].nis).sum();
    let unrefined: u64 = rows.iter().map(|r| r.unrefined as u64).sum();
    let observed: u64 = rows.iter().map(|r| r.n_obs as u64).sum();
    let dof_sum: f64 = steady.iter().map(|&i| rows[i].nis_dof as f64).sum();

    Ok(Summary {
        frames: rows.len(),
        starved_frames: starved,
        coasted_frames: rows.iter().filter(|r| r.coasted > 0).count(),
        unrefined_corners: unrefined,
        unrefined_fraction: unrefined as f64 / (unrefined + observed).max(1) as f64,
        searched_whole_frames: rows.iter().filter(|r| r.searched_whole > 0).count(),
        association: Association::of(rows),
        steady_state_after: p.steady_state_after,
        steady_state_updates: steady.len(),
        position_error_mm: MeanStd::of(steady.iter().map(mm)),
        attitude_error_deg: MeanStd::of(steady.iter().map(deg)),
        first_update,
        updates_to_converge,
        converged_position_mm: p.converged_position_m * 1e3,
        residual_rms_px: (sq / n).sqrt(),
        sigma_pixel_assumed: p.sigma_pixel,
        residual_rms_sigma: (sq_sigma / n).sqrt(),
        inside_3sigma: frac(&|b: &[bool; 6]| b.iter().all(|&x| x)),
        inside_3sigma_per_axis: per_axis,
        nees_position: over_steady(|e| e.nees_position),
        nees_attitude: over_steady(|e| e.nees_attitude),
        nees_position_truth: with_truth.then(|| over_steady(|e| e.nees_position_truth)),
        nees_attitude_truth: with_truth.then(|| over_steady(|e| e.nees_attitude_truth)),
        nis_per_dof: Bounded::new(nis_sum / dof_sum, chi2::interval(dof_sum, 0.95, dof_sum)),
        stations: stations(rows, &errs, &steady, with_truth),
        latency: latency(rows),
    })
}

/// The 95% interval of the mean of `n` NEES values of 3 dof each, taken as independent.
fn band(n: usize) -> (f64, f64) {
    let n = n.max(1) as f64;
    chi2::interval(3.0 * n, 0.95, n)
}

fn stations(
    rows: &[RunRow],
    errs: &[RowError],
    steady: &[usize],
    with_truth: bool,
) -> Vec<StationSummary> {
    let mut ids: Vec<u32> = rows.iter().map(|r| r.station).collect();
    ids.dedup();
    ids.sort_unstable();
    ids.dedup();
    ids.into_iter()
        .map(|s| {
            let all: Vec<&RunRow> = rows.iter().filter(|r| r.station == s).collect();
            let st: Vec<usize> = steady.iter().copied().filter(|&i| rows[i].station == s).collect();
            let mean =
                |f: &dyn Fn(usize) -> f64| st.iter().map(|&i| f(i)).sum::<f64>() / st.len() as f64;
            let over_all = |f: &dyn Fn(&RunRow) -> f64| {
                all.iter().map(|r| f(r)).sum::<f64>() / all.len() as f64
            };
            let dof: f64 = st.iter().map(|&i| rows[i].nis_dof as f64).sum();
            StationSummary {
                station: s,
                range_m: all[0].range_m,
                turntable_deg: all[0].turntable_deg,
                light_level: all[0].light_level,
                light_arm_deg: all[0].light_arm_deg,
                light_elevation_deg: all[0].light_elevation_deg,
                phase_deg: over_all(&|r| r.phase_deg),
                incidence_deg: over_all(&|r| r.incidence_deg),
                lit_in_view: over_all(&|r| r.lit_in_view as f64),
                shadowed_in_view: over_all(&|r| r.shadowed_in_view as f64),
                frames: all.len(),
                updates: st.len(),
                position_error_mm: MeanStd::of(st.iter().map(|&i| errs[i].position.norm() * 1e3)),
                attitude_error_deg: MeanStd::of(
                    st.iter().map(|&i| errs[i].attitude.norm().to_degrees()),
                ),
                position_sigma_mm: mean(&|i| {
                    ((rows[i].cov_p_xx + rows[i].cov_p_yy + rows[i].cov_p_zz) / 3.0).sqrt() * 1e3
                }),
                accepted_mean: mean(&|i| rows[i].n_accepted as f64),
                gated_mean: mean(&|i| rows[i].n_gated as f64),
                nis_per_dof: st.iter().map(|&i| rows[i].nis).sum::<f64>() / dof,
                nees_position: Bounded::new(mean(&|i| errs[i].nees_position), band(st.len())),
                nees_attitude: Bounded::new(mean(&|i| errs[i].nees_attitude), band(st.len())),
                nees_position_truth: with_truth
                    .then(|| Bounded::new(mean(&|i| errs[i].nees_position_truth), band(st.len()))),
                nees_attitude_truth: with_truth
                    .then(|| Bounded::new(mean(&|i| errs[i].nees_attitude_truth), band(st.len()))),
            }
        })
        .collect()
}

impl Summary {
    /// summary.md: the headline table and the per-station table.
    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let f = |x: f64, d: usize| if x.is_finite() { format!("{x:.d$}") } else { "n/a".into() };
        s.push_str("| figure | value |\n|---|---|\n");
        s.push_str(&format!(
            "| steady-state position error | {} +/- {} mm ({} updates after the first {}) |\n",
            f(self.position_error_mm.mean, 3),
            f(self.position_error_mm.std, 3),
            self.steady_state_updates,
            self.steady_state_after
        ));
        s.push_str(&format!(
            "| steady-state attitude error | {} +/- {} deg |\n",
            f(self.attitude_error_deg.mean, 4),
            f(self.attitude_error_deg.std, 4)
        ));
        if let Some(fu) = &self.first_update {
            s.push_str(&format!(
                "| error after the first update | {} mm, {} deg ({} iterations) |\n",
                f(fu.position_error_mm, 2),
                f(fu.attitude_error_deg, 3),
                fu.iterations
            ));
        }
        let conv = self.updates_to_converge.map_or("never".to_string(), |n| n.to_string());
        s.push_str(&format!(
            "| updates to converge (< {} mm for good) | {conv} |\n",
            f(self.converged_position_mm, 1)
        ));
        s.push_str(&format!(
            "| residual RMS against assumed sigma (face-on) | {} px against {} px |\n",
            f(self.residual_rms_px, 3),
            f(self.sigma_pixel_assumed, 3)
        ));
        s.push_str(&format!(
            "| residual RMS in units of each measurement's own sigma | {} (1 if the noise model holds) |\n",
            f(self.residual_rms_sigma, 3)
        ));
        s.push_str(&format!(
            "| updates with all 6 components inside 3 sigma | {}% |\n",
            f(100.0 * self.inside_3sigma, 1)
        ));
        let with_truth = [
            ("mean NEES against P + P_truth, position", &self.nees_position_truth),
            ("mean NEES against P + P_truth, attitude", &self.nees_attitude_truth),
        ];
        for (name, b) in [
            ("mean NEES, position (3 dof)", &self.nees_position),
            ("mean NEES, attitude (3 dof)", &self.nees_attitude),
        ]
        .into_iter()
        .chain(with_truth.iter().filter_map(|(n, b)| b.as_ref().map(|b| (*n, b))))
        .chain([("mean NIS per dof", &self.nis_per_dof)])
        {
            s.push_str(&format!(
                "| {name} | {} in [{}, {}]: {} |\n",
                f(b.mean, 3),
                f(b.lower, 3),
                f(b.upper, 3),
                if b.inside { "inside" } else { "outside" }
            ));
        }
        s.push_str(&format!(
            "| frames, starved, coasted | {}, {}, {} |\n",
            self.frames, self.starved_frames, self.coasted_frames
        ));
        if self.unrefined_corners > 0 {
            s.push_str(&format!(
                "| corners found but left out, their marker's edges unrefined | {} ({}%) |\n",
                self.unrefined_corners,
                f(100.0 * self.unrefined_fraction, 1)
            ));
        }
        if self.searched_whole_frames > 0 {
            s.push_str(&format!(
                "| frames searched whole, the rest tracked from the prior | {} of {} |\n",
                self.searched_whole_frames, self.frames
            ));
        }
        if let Some(a) = &self.association {
            s.push_str(&format!(
                "| associations, wrong by the truth (simulator) | {}, {} ({}%) |\n| looked for, missed; tracks lost, new | {}, {}; {}, {} |\n| frames associated without a prior | {} |\n",
                a.associations, a.wrong, f(100.0 * a.wrong_fraction, 2), a.searched, a.missed, a.tracks_lost, a.new_tracks, a.global_frames
            ));
        }
        s.push('\n');
        let truth = self.nees_position_truth.is_some();
        s.push_str("| station | range (m) | turntable (deg) | light | arm / elevation (deg) | phase (deg) | in view: lit, shadowed | updates | position error (mm) | attitude error (deg) | 1-sigma (mm) | accepted | gated | NIS/dof | NEES position | NEES attitude |");
        s.push_str(if truth { " with P_truth: position | attitude |\n" } else { "\n" });
        s.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
        s.push_str(if truth { "---|---|\n" } else { "\n" });
        // A NEES outside its (indicative) band is marked, low or high.
        let nees = |b: &Bounded| {
            let mark = if b.mean < b.lower {
                " (low)"
            } else if b.mean > b.upper {
                " (high)"
            } else {
                ""
            };
            format!("{}{mark}", f(b.mean, 2))
        };
        for st in &self.stations {
            let with_truth = match (&st.nees_position_truth, &st.nees_attitude_truth) {
                (Some(p), Some(a)) => format!(" {} | {} |", nees(p), nees(a)),
                _ => String::new(),
            };
            s.push_str(&format!(
                "| {} | {:.3} | {:.1} | {:.2} | {:.0} / {:.0} | {:.1} | {:.0}, {:.0} | {} | {} +/- {} | {} | {} | {:.1} | {:.1} | {} | {} | {} |{with_truth}\n",
                st.station,
                st.range_m,
                st.turntable_deg,
                st.light_level,
                st.light_arm_deg,
                st.light_elevation_deg,
                st.phase_deg,
                st.lit_in_view,
                st.shadowed_in_view,
                st.updates,
                f(st.position_error_mm.mean, 3),
                f(st.position_error_mm.std, 3),
                f(st.attitude_error_deg.mean, 4),
                f(st.position_sigma_mm, 3),
                st.accepted_mean,
                st.gated_mean,
                f(st.nis_per_dof, 2),
                nees(&st.nees_position),
                nees(&st.nees_attitude)
            ));
        }
        if let Some(st) = self.stations.iter().max_by_key(|st| st.updates) {
            s.push_str(&format!(
                "\nPer-station NEES against [{:.2}, {:.2}] for {} updates (3 dof), marked when \
                 outside: indicative for one run, since a station's frames repeat the same pixel \
                 errors; a Monte Carlo's per-station ANEES is the test.\n",
                st.nees_position.lower, st.nees_position.upper, st.updates
            ));
        }
        if let Some(l) = &self.latency {
            s.push_str(&format!(
                "\n| latency over {} frames (ms) | p50 | p99 | max |\n|---|---|---|---|\n",
                l.frames
            ));
            for (name, p) in [
                ("capture to estimate", &l.end_to_end_ms),
                ("detect", &l.detect_ms),
                ("estimate", &l.estimate_ms),
                ("everything else (transport, queues)", &l.other_ms),
            ] {
                s.push_str(&format!("| {name} | {:.2} | {:.2} | {:.2} |\n", p.p50, p.p99, p.max));
            }
        }
        s
    }
}
