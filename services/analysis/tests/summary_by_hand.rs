//! On synthetic rows with known errors and covariances, every summary figure equals the value
//! computed by hand.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use nalgebra::{UnitQuaternion, Vector3};
use testbed_analysis::summary::{summarize, SummaryParams};
use testbed_estimator::record::RunRow;

/// A row whose estimate is off by `dx_mm` along body x and `dth_deg` about body z, with
/// 1-sigma 1 mm and 0.1 deg on every axis.
fn row(
    seq: u64,
    station: u32,
    dx_mm: f64,
    dth_deg: f64,
    rms: f64,
    accepted: u32,
    nis: f64,
) -> RunRow {
    let q_true = UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3);
    // q_true = q_est * exp(dtheta)  =>  q_est = q_true * exp(-dtheta).
    let q_est = q_true * UnitQuaternion::from_scaled_axis(Vector3::z() * -dth_deg.to_radians());
    let (t, e) = (q_true.quaternion(), q_est.quaternion());
    let sp = 1e-3;
    let sth = 0.1f64.to_radians();
    RunRow {
        frame_seq: seq,
        station,
        range_m: 0.4 - 0.1 * station as f64,
        true_px: 0.4,
        true_qw: t.w,
        true_qx: t.i,
        true_qy: t.j,
        true_qz: t.k,
        est_px: 0.4 + dx_mm * 1e-3,
        est_qw: e.w,
        est_qx: e.i,
        est_qy: e.j,
        est_qz: e.k,
        sig_px: sp,
        sig_py: sp,
        sig_pz: sp,
        sig_thx: sth,
        sig_thy: sth,
        sig_thz: sth,
        cov_p_xx: sp * sp,
        cov_p_yy: sp * sp,
        cov_p_zz: sp * sp,
        cov_th_xx: sth * sth,
        cov_th_yy: sth * sth,
        cov_th_zz: sth * sth,
        nis,
        nis_dof: 2 * accepted,
        n_obs: accepted,
        n_accepted: accepted,
        residual_rms_px: rms,
        iterations: 3,
        ..RunRow::default()
    }
}

#[test]
fn every_figure_matches_the_hand_computation() {
    let rows = vec![
        row(0, 0, 10.0, 1.0, 0.9, 10, 30.0), // the transient, excluded from the steady state
        row(1, 0, 1.0, 0.1, 0.6, 10, 20.0),
        row(2, 1, 2.0, 0.2, 0.8, 10, 18.0),
        row(3, 1, 3.5, 0.35, 0.7, 20, 44.0),
    ];
    let s = summarize(
        &rows,
        &SummaryParams {
            steady_state_after: 1,
            converged_position_m: 0.005,
            sigma_pixel: 0.7,
            truth: None,
        },
    )
    .unwrap();
    let close = |a: f64, b: f64, what: &str| {
        assert!((a - b).abs() < 1e-9 * b.abs().max(1.0), "{what}: {a} vs {b}")
    };

    // Errors 1, 2, 3.5 mm: mean 13/6, sample std sqrt(19/12).
    close(s.position_error_mm.mean, 13.0 / 6.0, "position mean");
    close(s.position_error_mm.std, (19.0f64 / 12.0).sqrt(), "position std");
    close(s.attitude_error_deg.mean, 0.65 / 3.0, "attitude mean");
    assert_eq!(s.steady_state_updates, 3);
    let first = s.first_update.unwrap();
    close(first.position_error_mm, 10.0, "first update position");
    close(first.attitude_error_deg, 1.0, "first update attitude");
    // Above 5 mm only at update 1, so converged from update 2 on.
    assert_eq!(s.updates_to_converge, Some(2));
    // Pooled residual RMS: sqrt((0.36 * 10 + 0.64 * 10 + 0.49 * 20) / 40).
    close(s.residual_rms_px, (19.8f64 / 40.0).sqrt(), "residual rms");
    // NEES: (e / sigma)^2 = 1, 4, 12.25 for both blocks.
    close(s.nees_position.mean, 17.25 / 3.0, "NEES position");
    close(s.nees_attitude.mean, 17.25 / 3.0, "NEES attitude");
    // NIS per dof: (20 + 18 + 44) / (20 + 20 + 40).
    close(s.nis_per_dof.mean, 82.0 / 80.0, "NIS per dof");
    // 3.5 sigma in x and about z at update 3: 2 of 3 fully inside; per axis x and thz 2/3.
    close(s.inside_3sigma, 2.0 / 3.0, "inside 3 sigma");
    assert_eq!(s.inside_3sigma_per_axis.map(|f| (f * 3.0).round() as u32), [2, 3, 3, 3, 3, 2]);
    // Per station: station 0 has one steady update (1 mm), station 1 two (2 and 3.5 mm).
    assert_eq!(s.stations.len(), 2);
    assert_eq!((s.stations[0].frames, s.stations[0].updates), (2, 1));
    close(s.stations[1].position_error_mm.mean, 2.75, "station 1 mean");
    close(s.stations[1].accepted_mean, 15.0, "station 1 accepted");
    close(s.stations[1].nis_per_dof, 62.0 / 60.0, "station 1 NIS");
}
