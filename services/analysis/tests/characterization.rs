//! The characterization of a sweep over illumination geometries: one cell per geometry and
//! stand-off over the turntable angles, the accuracy target judged only where it applies,
//! and the report and figure written.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use testbed_analysis::characterization::{self, Characterization};
use testbed_analysis::summary::{summarize, SummaryParams};
use testbed_config::Config;
use testbed_sim::direct_run::{run_direct, DirectRunOptions, InitialGuess};

#[test]
fn a_sweep_over_arm_elevation_and_turntable_is_told_per_geometry_and_range() {
    let mut config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    config.run.light_arm_deg = vec![20.0, 80.0];
    config.run.light_elevation_deg = vec![12.0, 30.0];
    config.run.turntable_deg = vec![0.0, 60.0];
    // The shipped 20 frames a station: after the return from 0.2 to 0.6 m (the fed-forward
    // move's 2% error is 8 mm), fewer leave the far station short of converged.
    // A perfect rig: the uncalibrated one's truth is 0.9 mm off (the by-hand budget).
    config.simulator.as_built = None;
    let rows =
        run_direct(&config, &DirectRunOptions { seed: 1, initial: InitialGuess::Config }, |_| {})
            .unwrap()
            .rows;
    let summary = summarize(
        &rows,
        &SummaryParams {
            steady_state_after: 4,
            converged_position_m: 0.005,
            sigma_pixel: 0.7,
            truth: None,
        },
    )
    .unwrap();
    let c = Characterization::of(&rows, &summary);
    // 4 geometries x 5 stand-offs, each over both turntable angles.
    assert_eq!(c.cells.len(), 20);
    assert!(c.cells.iter().all(|x| x.stations == 2), "{:?}", c.cells);
    // Far to near within a geometry.
    assert!(c.cells[..5].windows(2).all(|w| w[0].range_m > w[1].range_m));
    // The arm moves the phase angle: 20 deg against 80 deg from the rail axis.
    let phase = |arm: f64| {
        c.cells.iter().filter(|x| x.geometry.arm_deg() == arm).map(|x| x.phase_deg).sum::<f64>()
            / 10.0
    };
    assert!(phase(80.0) > phase(20.0) + 30.0, "{} {}", phase(20.0), phase(80.0));
    // The filter's claim covers its error in every cell (the direct simulator is not lit: the
    // light changes nothing but the phase it reports).
    for x in &c.cells {
        assert!(x.error_mm < x.three_sigma_mm, "{x:?}");
    }
    assert!(c.association.is_none());
    let md = c.to_markdown("direct");
    assert_eq!(md.matches("| arm 80 deg, elevation 12 deg, level 1.00 |").count(), 1, "{md}");
    let verdict = if c.meets_target().unwrap() { "yes" } else { "no" };
    assert!(md.contains(&format!("from 20 deg elevation up: {verdict}.")), "{md}");

    let dir = tempfile::tempdir().unwrap();
    let files = characterization::write(dir.path(), "direct", &rows, &summary).unwrap();
    assert_eq!(files.len(), 3);
    assert!(files.iter().all(|f| std::fs::metadata(f).unwrap().len() > 1000), "{files:?}");
}

#[test]
fn the_target_is_judged_only_for_lights_from_twenty_degrees_up() {
    let config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    let rows =
        run_direct(&config, &DirectRunOptions { seed: 1, initial: InitialGuess::Config }, |_| {})
            .unwrap()
            .rows;
    let params = SummaryParams {
        steady_state_after: 10,
        converged_position_m: 0.005,
        sigma_pixel: 0.7,
        truth: None,
    };
    let mut summary = summarize(&rows, &params).unwrap();
    // A grazing light (12 deg) with a station far off the target does not count...
    for s in summary.stations.iter_mut() {
        s.light_elevation_deg = 12.0;
    }
    summary.stations[0].position_error_mm.mean = 2.0;
    assert_eq!(Characterization::of(&rows, &summary).meets_target(), None);
    // ... at 30 deg it fails the target.
    for s in summary.stations.iter_mut() {
        s.light_elevation_deg = 30.0;
    }
    assert_eq!(Characterization::of(&rows, &summary).meets_target(), Some(false));
}

/// `compare` across runs that differ in a sweep axis: stations are matched by where they
/// stood and how they were lit, and a setting only one run visited is shown for it alone.
#[test]
fn runs_that_differ_in_an_axis_are_compared_on_the_stations_they_share() {
    let mut config =
        Config::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml")).unwrap();
    config.run.stations_m = vec![0.4, 0.3];
    let params = SummaryParams {
        steady_state_after: 5,
        converged_position_m: 0.005,
        sigma_pixel: 0.7,
        truth: None,
    };
    let run = |c: &Config| {
        let rows =
            run_direct(c, &DirectRunOptions { seed: 1, initial: InitialGuess::Config }, |_| {})
                .unwrap()
                .rows;
        let summary = summarize(&rows, &params).unwrap();
        (rows, summary)
    };
    let (rows_a, a) = run(&config);
    config.run.light_arm_deg = vec![40.0, 80.0];
    let (rows_b, b) = run(&config);
    let md = testbed_analysis::compare::to_markdown(&[
        testbed_analysis::compare::Run { label: "a".into(), rows: &rows_a, summary: &a },
        testbed_analysis::compare::Run { label: "b".into(), rows: &rows_b, summary: &b },
    ]);
    let row = |setting: &str| md.lines().find(|l| l.starts_with(setting)).unwrap().to_string();
    // Both visited 0.4 m under the arm at 40 deg: numbers for both.
    let shared = row("| 0.400 | 0.0 | 40 / 30, 1.00 |");
    assert_eq!(shared.matches(" - |").count(), 0, "{md}");
    // Only b visited 80 deg (its second block, near to far): a's columns are empty.
    let only_b = row("| 0.400 | 0.0 | 80 / 30, 1.00 |");
    assert_eq!(only_b.matches(" - |").count(), 5, "{md}");
    assert_eq!(md.lines().count(), 2 + 4, "{md}");
}
