//! The natural-feature path end to end, as a user runs it: a fiducial sweep with its frames
//! recorded, the natural map built from it, then the same sweep on natural features through
//! the processes. Asserted: the map within 1 mm of the truth, convergence from the PnP
//! initialization, the natural error within 4 times the fiducial one at every station, and a
//! bounded rate of wrong associations.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;

mod common;

fn testbed(config: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_testbed"))
        .arg("--config")
        .arg(config)
        .args(args)
        .output()
        .unwrap()
}

/// A natural run of the rendered sweep on `map`, frames back to back.
fn natural_run(config: &Path, map: &Path, out: &Path) -> std::process::Output {
    let map = ["--map", map.to_str().unwrap(), "--out", out.to_str().unwrap()];
    let args = ["run", "--simulate", "--time-scale", "0", "--mode", "natural"];
    testbed(config, &[&args[..], &map[..]].concat())
}

#[test]
fn a_map_from_a_fiducial_run_carries_a_natural_run_through_the_same_sweep() {
    let tmp = tempfile::tempdir().unwrap();
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../config.yaml"))
            .unwrap();
    // The map's truth error is measured against the stage's truth: a perfect rig here.
    let text = common::perfect_rig(&text)
        .replacen("stations_m: [0.6, 0.5, 0.4, 0.3, 0.2]", "stations_m: [0.5, 0.35, 0.25]", 1)
        .replacen("frames_per_station: 20", "frames_per_station: 10", 1)
        .replacen("steady_state_after: 10 ", "steady_state_after: 5 ", 1);
    let config = tmp.path().join("config.yaml");
    std::fs::write(&config, &text).unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let fid = tmp.path().join("fiducial");
    let o = testbed(
        &config,
        &[
            "run",
            "--simulate",
            "--time-scale",
            "0",
            "--record",
            &s(&fid.join("frames")),
            "--out",
            &s(&fid),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let map_path = tmp.path().join("natural_map.bin");
    let o = testbed(&config, &["map", "build", "--from", &s(&fid), "--out", &s(&map_path)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let map = testbed_scene::natural_map::NaturalMap::read(&map_path).unwrap();
    assert!(map.landmarks.len() > 300, "{} landmarks", map.landmarks.len());
    assert_eq!(map.provenance.surface_seed, Some(5));
    assert!(map.provenance.config_yaml.contains("stations_m: [0.5, 0.35, 0.25]"));
    // The map's bound: every map point within 1 mm of the surface point its keypoints came
    // from (cast from the true poses). A landmark with a keypoint whose true ray misses the
    // body (at the limb, where the estimated pose's ray just hit it) has no truth error; the
    // fiducial estimates, and so the map, vary a little with the wall clock, and such a
    // landmark turned up in one run of this test: allow one in a hundred.
    let unknown = map.landmarks.iter().filter(|l| !l.truth_error_m.is_finite()).count();
    assert!(100 * unknown <= map.landmarks.len(), "{unknown} landmarks without a truth error");
    let worst =
        map.landmarks.iter().map(|l| l.truth_error_m).filter(|e| e.is_finite()).fold(0.0, f64::max);
    assert!(worst < 1e-3, "worst map point {:.3} mm off", worst * 1e3);
    // Never overwritten.
    let again = testbed(&config, &["map", "build", "--from", &s(&fid), "--out", &s(&map_path)]);
    assert!(
        !again.status.success()
            && String::from_utf8_lossy(&again.stderr).contains("never overwritten")
    );

    let nat = tmp.path().join("natural");
    let o = natural_run(&config, &map_path, &nat);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows = testbed_analysis::read::read_run_csv(&nat.join("run.csv")).unwrap().rows;
    assert_eq!(rows.len(), 30);
    // No prior on the first frame: associated by whole-map matching and PnP; never again
    // after, since every later frame waits for the estimate of the one before (at time-scale
    // 0 the next frame can be rendered first).
    let global = rows.iter().take_while(|r| r.global_association == 1).count();
    assert!(
        global == 1 && rows[global..].iter().all(|r| r.global_association == 0),
        "whole-map association at frames {:?}",
        rows.iter().filter(|r| r.global_association == 1).map(|r| r.frame_seq).collect::<Vec<_>>()
    );
    let (mut wrong, mut total) = (0, 0);
    for r in &rows {
        assert!(
            r.n_accepted >= 30 && r.predicted > r.n_accepted && r.coasted == 0,
            "frame {}: {} accepted of {} predicted",
            r.frame_seq,
            r.n_accepted,
            r.predicted
        );
        wrong += r.truth_mismatches;
        total += r.n_obs;
        let err = (r.estimate().p - r.truth().p).norm();
        assert!(err < 5e-3, "frame {} at {:.2} m: {:.2} mm", r.frame_seq, r.range_m, err * 1e3);
    }
    let predicted = rows.iter().filter(|r| r.predicted > 0).count();
    assert!(predicted == rows.len(), "only {predicted} of {} frames had a prediction", rows.len());
    let rate = wrong as f64 / total as f64;
    assert!(rate < 0.10, "{wrong} of {total} associations wrong");
    // The run's summary reports the same count.
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(nat.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["association"]["wrong"].as_u64(), Some(wrong as u64));
    assert_eq!(summary["association"]["global_frames"].as_u64(), Some(global as u64));
    // Its config copy says how it ran (the file given says aruco and another map), and its
    // residuals are set against a natural feature's assumed noise, not a corner's: by the
    // supervisor, and by `analyze`.
    let copy = testbed_config::Config::load(&nat.join("config.yaml")).unwrap();
    assert_eq!(copy.run.mode, testbed_config::Mode::Natural);
    assert_eq!(Path::new(&copy.natural.map), map_path.as_path());
    let natural_sigma = testbed_config::Config::load(&config).unwrap().natural.sigma_px;
    assert_eq!(summary["sigma_pixel_assumed"].as_f64(), Some(natural_sigma));
    let again = tmp.path().join("natural_analyzed");
    let o = testbed(&config, &["analyze", &s(&nat.join("run.csv")), "--out", &s(&again)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let analyzed: serde_json::Value =
        serde_json::from_slice(&std::fs::read(again.join("summary.json")).unwrap()).unwrap();
    assert_eq!(analyzed["sigma_pixel_assumed"].as_f64(), Some(natural_sigma));
    // Steady-state error per station, natural against fiducial (each run's summary.json).
    let stations = |dir: &Path| -> Vec<f64> {
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
        v["stations"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["position_error_mm"]["mean"].as_f64().unwrap())
            .collect()
    };
    let (f, n) = (stations(&fid), stations(&nat));
    assert_eq!(f.len(), 3);
    for (k, (f, n)) in f.iter().zip(&n).enumerate() {
        eprintln!("station {k}: fiducial {f:.3} mm, natural {n:.3} mm");
    }
    for (k, (f, n)) in f.iter().zip(&n).enumerate() {
        // 3 x until the fiducial path modelled its corners' repeated error and left out the
        // markers it cannot refine: its error here fell to 0.29 mm at 0.5 m, the
        // natural path's stayed at 1.13 mm. Near in, the natural path's floor is its map:
        // ORB's keypoints sit 0.2 to 0.3 mm from their landmarks on the relief
        // (services/vision/tests/natural_tracking.rs), while the fiducial path reaches 0.04 mm
        // at 0.25 m; measured with the relief: about 0.56 / 0.32 / 0.21 mm against 0.25 / 0.10
        // / 0.04. Since natural.repeat_noise the natural filter no longer averages a station's
        // frames, which KLT makes repeat the first (consistent now, less precise), and since a
        // marker's corners are one block of the fiducial noise that path is more precise:
        // measured 0.64 / 0.32 and 1.19 / 0.34 / 0.17 mm in two runs of the same code against
        // 0.27 / 0.07 / 0.03 (the first station, where the filter converges from PnP, varies
        // with the wall clock at time-scale 0): the floor is 1.5 mm there, 0.5 mm after it.
        let floor = if k == 0 { 1.5 } else { 0.5 };
        assert!(
            *n <= (4.0 * f).max(floor),
            "station {k}: natural {n:.3} mm, more than 4 x fiducial {f:.3} mm and {floor} mm"
        );
    }

    // Under a light 41 deg from the survey's (arm 80 / 12 deg against 40 / 30), no surveyed
    // setting serves: the run is warned up front, and every frame coasts rather than fit the
    // few features that still match (re-acquired 63 mm off at NEES 26 before it coasted there).
    let far_light = tmp.path().join("far_light.yaml");
    let far_text = text.replacen("light_arm_deg: [40]", "light_arm_deg: [80]", 1).replacen(
        "light_elevation_deg: [30]",
        "light_elevation_deg: [12]",
        1,
    );
    std::fs::write(&far_light, far_text).unwrap();
    let dark = tmp.path().join("far_light");
    let o = natural_run(&far_light, &map_path, &dark);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("80/12 deg: more than 30 deg from every surveyed light"), "{err}");
    let rows = testbed_analysis::read::read_run_csv(&dark.join("run.csv")).unwrap().rows;
    assert_eq!(rows.len(), 30, "a coasting frame is still a row");
    // (A frame before the filter's first prior has nothing to predict from: it starves.)
    assert!(
        rows.iter().all(|r| r.n_accepted == 0 && r.predicted == 0)
            && rows.iter().skip(3).all(|r| r.coasted == 1),
        "frames updated or not coasting under a light no setting serves: {:?}",
        rows.iter()
            .map(|r| (r.frame_seq, r.n_accepted, r.predicted, r.coasted))
            .collect::<Vec<_>>()
    );

    // Turned 25 deg from the one angle the map was surveyed at, ORB still matches tens of
    // landmarks (on `make demo`'s map they were fitted 32 mm off at an 8 mm 1-sigma): the run
    // is warned and no frame is associated, so the filter coasts from its prior and says how
    // little it knows.
    let turned = tmp.path().join("turned.yaml");
    std::fs::write(&turned, text.replacen("turntable_deg: [0]", "turntable_deg: [25]", 1)).unwrap();
    let off = tmp.path().join("turned");
    let o = natural_run(&turned, &map_path, &off);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("turntable 25 deg: more than 10 deg from every angle"), "{err}");
    let rows = testbed_analysis::read::read_run_csv(&off.join("run.csv")).unwrap().rows;
    assert_eq!(rows.len(), 30, "a coasting frame is still a row");
    for r in &rows {
        let e = (r.estimate().p - r.truth().p).norm();
        let s = (r.sig_px.powi(2) + r.sig_py.powi(2) + r.sig_pz.powi(2)).sqrt();
        assert!(
            r.n_accepted == 0 && r.predicted == 0 && e < 3.0 * s,
            "frame {}: {} accepted, {} predicted, {:.1} mm off at sqrt(tr P) {:.1} mm",
            r.frame_seq,
            r.n_accepted,
            r.predicted,
            e * 1e3,
            s * 1e3
        );
    }
    assert!(rows.iter().skip(3).all(|r| r.coasted == 1));

    // The comparison figure of the two runs.
    let cmp = tmp.path().join("compare");
    let o = testbed(&config, &["compare", &s(&fid), &s(&nat), "--out", &s(&cmp)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        cmp.join("compare.png").is_file()
            && std::fs::read_to_string(cmp.join("compare.md"))
                .unwrap()
                .contains("natural: position error")
    );

    // A map is refused by a config of another surface, before anything starts.
    let other = tmp.path().join("other.yaml");
    std::fs::write(&other, text.replacen("surface_seed: 5", "surface_seed: 6", 1)).unwrap();
    let o = testbed(
        &other,
        &[
            "run",
            "--simulate",
            "--mode",
            "natural",
            "--map",
            &s(&map_path),
            "--out",
            &s(&tmp.path().join("never")),
        ],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("surface_seed") && !tmp.path().join("never").exists(),
        "{err}"
    );
}

/// The bald patch: a turntable sweep at 0.3 m across the side with no markers and no craters
/// (it faces the camera near 233 deg), on a map surveyed from a fiducial turntable sweep.
/// Landmarks thin out as the patch comes into view; the filter's covariance must grow with
/// them, and the estimate must come back when features return, without diverging.
#[test]
fn a_sweep_across_the_bald_patch_loses_features_and_recovers() {
    let tmp = tempfile::tempdir().unwrap();
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../config.yaml"))
            .unwrap();
    // Errors against the stage's truth: a perfect rig here.
    let text = common::perfect_rig(&text);
    let edit = |stations: &str, turntable: &str, frames: u32| {
        text.replacen(
            "stations_m: [0.6, 0.5, 0.4, 0.3, 0.2]",
            &format!("stations_m: {stations}"),
            1,
        )
        .replacen("turntable_deg: [0]", &format!("turntable_deg: {turntable}"), 1)
        .replacen("frames_per_station: 20", &format!("frames_per_station: {frames}"), 1)
        .replacen("steady_state_after: 10 ", "steady_state_after: 3 ", 1)
    };
    // The sweeps are rendered at one ray per pixel: what they test is where landmarks thin
    // out and the filter coasts and recovers, which the shipped 3 x 3 does not change
    // (measured: landmarks per station within 10%, errors no larger), at a third of the
    // time (the close sweep's frames are relief from edge to edge, supersampled almost
    // everywhere). The survey keeps 3 x 3: the map is what the sweeps are judged against.
    let one_ray = |text: String| text.replacen("    supersample: 3 ", "    supersample: 1 ", 1);
    let survey = tmp.path().join("survey.yaml");
    std::fs::write(&survey, edit("[0.35, 0.28]", "[160, 180, 200, 220, 240, 260, 280, 300]", 6))
        .unwrap();
    let sweep = tmp.path().join("sweep.yaml");
    let text = one_ray(edit("[0.3]", "[170, 185, 200, 215, 230, 245, 260, 275, 290]", 6));
    assert!(text.contains("    supersample: 1 "), "the shipped config changed shape");
    std::fs::write(&sweep, text).unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let fid = tmp.path().join("survey");
    let o = testbed(
        &survey,
        &[
            "run",
            "--simulate",
            "--time-scale",
            "0",
            "--record",
            &s(&fid.join("frames")),
            "--out",
            &s(&fid),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let map = tmp.path().join("map.bin");
    let o = testbed(&survey, &["map", "build", "--from", &s(&fid), "--out", &s(&map)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let nat = tmp.path().join("natural");
    let o = natural_run(&sweep, &map, &nat);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Inside the survey's angles, stand-offs and light: nothing to warn about.
    assert!(!String::from_utf8_lossy(&o.stderr).contains("warning"));

    let rows = testbed_analysis::read::read_run_csv(&nat.join("run.csv")).unwrap().rows;
    let per_station =
        |f: &dyn Fn(&testbed_estimator::record::RunRow) -> f64| per_station_of(&rows, f);
    let accepted = per_station(&|r| r.n_accepted as f64);
    let sigma = per_station(&|r| (r.sig_px.powi(2) + r.sig_py.powi(2) + r.sig_pz.powi(2)).sqrt());
    let error = per_station(&|r| (r.estimate().p - r.truth().p).norm());
    for st in 0..9 {
        eprintln!(
            "turntable {}: {:.0} landmarks, sigma {:.3} mm, error {:.3} mm",
            170 + 15 * st,
            accepted[st],
            sigma[st] * 1e3,
            error[st] * 1e3
        );
    }
    // The patch in view (200 to 230 deg): a fraction of the landmarks of either end (with the
    // relief, measured: 111 against 325 and 576; since the survey runs its stations as a
    // serpentine and landmarks in shadow are not predicted: 128 against 320 and 539; 6 frames a
    // station and supersampling where it matters: 119 against 314 and 527; one ray per pixel:
    // 121 against 313 and 495).
    let patch = accepted[2..5].iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(patch < accepted[0] / 2.0 && patch < accepted[8] / 2.0, "{accepted:?}");
    // The covariance grows there (honestly: the filter knows less) ... (measured: 1.04 mm
    // against 0.74 and 0.69; since natural.repeat_noise the ends no longer count a station's
    // frames as independent, so they are wider and the patch stands out less than the 1.5
    // times it did.)
    let patch_sigma = sigma[2..5].iter().cloned().fold(0.0, f64::max);
    assert!(patch_sigma > 1.25 * sigma[0] && patch_sigma > 1.25 * sigma[8], "{sigma:?}");
    // ... no divergence anywhere, and the estimate recovers once features return.
    assert!(error.iter().all(|e| *e < 5e-3), "{error:?}");
    assert!(error[7] < 1e-3 && error[8] < 1e-3, "{error:?}");

    // At 0.15 m the patch fills most of the view: on the bare ellipsoid nothing was left to
    // associate and the filter coasted at the patch's stations (no inflation without
    // evidence). With the relief, the rims and shadows at the patch's edge stay in view and
    // are tracked: the filter may coast there, nowhere else, and it must neither jump nor
    // stay lost.
    let close = tmp.path().join("close.yaml");
    std::fs::write(
        &close,
        one_ray(edit("[0.15]", "[170, 185, 200, 215, 230, 245, 260, 275, 290]", 6)),
    )
    .unwrap();
    let nat = tmp.path().join("close");
    let o = natural_run(&close, &map, &nat);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Closer than the survey came (0.28 m) by more than a pyramid level: told up front.
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("warning") && err.contains("stand-off 0.15 m: outside"), "{err}");
    let rows = testbed_analysis::read::read_run_csv(&nat.join("run.csv")).unwrap().rows;
    let coasted: Vec<u32> = rows.iter().filter(|r| r.coasted > 0).map(|r| r.station).collect();
    let accepted = per_station_of(&rows, &|r| r.n_accepted as f64);
    eprintln!("close: coasted at stations {coasted:?}, landmarks per station {accepted:.0?}");
    assert!(coasted.iter().all(|st| (2..=4).contains(st)), "coasted at {coasted:?}");
    let patch = accepted[2..5].iter().cloned().fold(f64::INFINITY, f64::min);
    // (Measured, 6 frames a station: 54 against 134 and 191; one ray per pixel: 46 against
    // 127 and 192.)
    assert!(patch < accepted[0] / 2.0 && patch < accepted[8] / 2.0, "{accepted:?}");
    let worst = rows.iter().map(|r| (r.estimate().p - r.truth().p).norm()).fold(0.0, f64::max);
    assert!(worst < 5e-3, "the estimate jumped by {:.1} mm", worst * 1e3);
    let last = rows
        .iter()
        .rev()
        .take(4)
        .map(|r| (r.estimate().p - r.truth().p).norm())
        .fold(0.0, f64::max);
    assert!(last < 1e-3, "not recovered: {:.2} mm at the end", last * 1e3);
}

/// Mean of `f` over each of the 9 stations' rows after the first 3.
fn per_station_of(
    rows: &[testbed_estimator::record::RunRow],
    f: &dyn Fn(&testbed_estimator::record::RunRow) -> f64,
) -> Vec<f64> {
    (0..9)
        .map(|st| {
            let v: Vec<f64> = rows.iter().filter(|r| r.station == st).skip(3).map(f).collect();
            v.iter().sum::<f64>() / v.len() as f64
        })
        .collect()
}

/// The natural detector waits for the estimate of the frame before (at most 500 ms): an
/// estimate daemon paused mid-station is named in the detector's log, frame by frame, and the
/// run loses no row once it goes on.
#[test]
fn a_paused_estimator_is_waited_for_then_passed_and_no_row_is_lost() {
    let tmp = tempfile::tempdir().unwrap();
    let config = common::short_config(tmp.path(), "[0.35, 0.3]", 12);
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let fid = tmp.path().join("survey");
    let args = ["run", "--simulate", "--time-scale", "0", "--record", &s(&fid.join("frames"))];
    let o = testbed(&config, &[&args[..], &["--out", &s(&fid)]].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let map = tmp.path().join("map.bin");
    let o = testbed(&config, &["map", "build", "--from", &s(&fid), "--out", &s(&map)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let out = tmp.path().join("natural");
    let domain = format!("test-prior-{}", std::process::id());
    let run = common::testbed()
        .args(["--config", &s(&config), "run", "--simulate", "--mode", "natural"])
        .args(["--map", &s(&map), "--out", &s(&out), "--domain", &domain])
        .args(["--time-scale", "0.02"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    common::wait_for_lines(&out.join("run.csv"), 4);
    let estimate = common::daemon_pid("estimate", &domain);
    common::signal(estimate, libc::SIGSTOP);
    std::thread::sleep(std::time::Duration::from_millis(2000));
    common::signal(estimate, libc::SIGCONT);
    let o = run.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(common::manifest(&out)["status"], "ok");
    let rows = testbed_analysis::read::read_run_csv(&out.join("run.csv")).unwrap().rows;
    for station in [0, 1] {
        assert_eq!(rows.iter().filter(|r| r.station == station).count(), 12, "station {station}");
    }
    let log = std::fs::read_to_string(out.join("logs/detect.log")).unwrap();
    assert!(log.contains("after 500ms; going on from the latest"), "{log}");
}
