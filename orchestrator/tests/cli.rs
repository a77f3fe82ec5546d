//! The `testbed` binary as a person runs it.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn testbed(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_testbed")).current_dir(repo()).args(args).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn direct_run_writes_a_complete_run_directory_whose_summary_the_csv_reproduces() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let o =
        testbed(&["run", "--simulate", "--direct", "--in-process", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in ["run.csv", "config.yaml", "manifest.json", "summary.json", "summary.md"] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    // The config copy is verbatim.
    assert_eq!(
        std::fs::read(out.join("config.yaml")).unwrap(),
        std::fs::read(repo().join("config.yaml")).unwrap()
    );
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["status"], "ok");
    assert!(manifest["ended"].is_string());

    // One row per frame: 5 stations x 20 frames in the shipped config.
    let data = testbed_analysis::read::read_run_csv(&out.join("run.csv")).unwrap();
    assert_eq!(data.rows.len(), 100);
    assert!(data.rows.iter().all(|r| r.true_qw != 0.0 && r.est_qw != 0.0));
    let config = testbed_config::Config::load(&out.join("config.yaml")).unwrap();
    let again = testbed_analysis::summary::summarize(
        &data.rows,
        &testbed_analysis::summary::SummaryParams {
            steady_state_after: config.run.steady_state_after,
            converged_position_m: config.run.converged_position_m,
            sigma_pixel: config.estimator.sigma_pixel,
            truth: None,
        },
    )
    .unwrap();
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_close(&json, &serde_json::to_value(&again).unwrap(), "summary");
}

/// JSON equality with numbers compared to 1e-12 relative: the binary and this test are built
/// with different optimization levels, and `powi` may round differently between them.
fn assert_close(a: &serde_json::Value, b: &serde_json::Value, at: &str) {
    use serde_json::Value::*;
    match (a, b) {
        (Number(x), Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() <= 1e-12 * x.abs().max(y.abs()), "{at}: {x} vs {y}");
        }
        (Object(x), Object(y)) => {
            assert_eq!(x.keys().collect::<Vec<_>>(), y.keys().collect::<Vec<_>>(), "{at}");
            for (k, v) in x {
                assert_close(v, &y[k], &format!("{at}.{k}"));
            }
        }
        (Array(x), Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}");
            for (i, (v, w)) in x.iter().zip(y).enumerate() {
                assert_close(v, w, &format!("{at}[{i}]"));
            }
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

#[test]
fn an_existing_run_directory_is_never_overwritten() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("run.csv"), "precious").unwrap();
    let o =
        testbed(&["run", "--simulate", "--direct", "--in-process", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("already exists; a run directory is never overwritten"),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read_to_string(out.join("run.csv")).unwrap(), "precious");
}

#[test]
fn an_invalid_config_is_rejected_with_its_path_before_anything_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("bad.yaml");
    let text = std::fs::read_to_string(repo().join("config.yaml")).unwrap().replacen(
        "  sigma_pixel: 0.7 ",
        "  sigma_pixel: -0.7 ",
        1,
    );
    std::fs::write(&cfg, text).unwrap();
    let out = tmp.path().join("run");
    let o = testbed(&[
        "--config",
        cfg.to_str().unwrap(),
        "run",
        "--simulate",
        "--direct",
        "--in-process",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("bad.yaml") && e.contains("estimator.sigma_pixel = -0.7: must be positive"),
        "{e}"
    );
    assert!(!out.exists(), "nothing may be created for an invalid config");
    let o = testbed(&["--config", cfg.to_str().unwrap(), "config", "check"]);
    assert_eq!(o.status.code(), Some(1));
}

#[test]
fn config_set_edits_the_key_its_whole_path_names_and_names_one_it_cannot_find() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("config.yaml");
    std::fs::copy(repo().join("config.yaml"), &cfg).unwrap();
    let c = cfg.to_str().unwrap();
    let o = testbed(&[
        "--config",
        c,
        "config",
        "set",
        "stage.turntable.backlash=0.003",
        "estimator.repeat_noise.bias_px_per_m=0.2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let edited = testbed_config::Config::load(&cfg).unwrap();
    let shipped = testbed_config::Config::load(&repo().join("config.yaml")).unwrap();
    assert_eq!(edited.stage.turntable.backlash, 0.003);
    assert_eq!(edited.stage.rail.backlash, shipped.stage.rail.backlash, "not the rail's");
    assert_eq!(edited.estimator.repeat_noise.bias_px_per_m, 0.2);
    let before = std::fs::read_to_string(&cfg).unwrap();
    let o = testbed(&["--config", c, "config", "set", "stage.backlash=1"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("no key stage.backlash"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&cfg).unwrap(), before, "a failed edit writes nothing");
}

#[test]
fn landmarks_writes_the_map_from_config() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("map.csv");
    let o = testbed(&["landmarks", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let map = testbed_scene::landmarks::LandmarkMap::read_csv(&out).unwrap();
    assert_eq!(map.len(), 140);
}

#[test]
fn runs_that_cannot_start_say_why_before_anything_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("never");
    let missing = tmp.path().join("no_map.bin");
    let o = testbed(&[
        "run",
        "--simulate",
        "--mode",
        "natural",
        "--map",
        missing.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("no_map.bin") && stderr(&o).contains("testbed map build"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
    let o = testbed(&[
        "run",
        "--simulate",
        "--direct",
        "--mode",
        "natural",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(stderr(&o).contains("--mode natural needs images"), "{}", stderr(&o));
    assert!(!out.exists());
    let o = testbed(&["run", "--direct", "--out", out.to_str().unwrap()]);
    assert!(
        stderr(&o).contains("--direct and --replay are simulations: add --simulate"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
}

#[test]
fn monte_carlo_reports_anees_with_bounds() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("mc");
    let o = testbed(&[
        "run",
        "--simulate",
        "--direct",
        "--monte-carlo",
        "10",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("monte_carlo.json")).unwrap()).unwrap();
    assert_eq!(r["runs"], 10);
    for k in ["anees_position", "anees_attitude", "anis"] {
        let (m, lo, hi) = (
            r[k]["mean"].as_f64().unwrap(),
            r[k]["lower"].as_f64().unwrap(),
            r[k]["upper"].as_f64().unwrap(),
        );
        assert!(lo < hi && m.is_finite(), "{k}: {m} [{lo}, {hi}]");
    }
    // chi2(30) / 10 at 95%: [1.67, 4.70].
    assert!((r["anees_position"]["lower"].as_f64().unwrap() - 1.679).abs() < 0.01);
    assert_eq!(std::fs::read_dir(out.join("runs")).unwrap().count(), 10);
}

#[test]
fn analyze_export_and_diagram_work_from_the_run_directory() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    assert!(testbed(&[
        "run",
        "--simulate",
        "--direct",
        "--in-process",
        "--out",
        run.to_str().unwrap()
    ])
    .status
    .success());
    let figs = tmp.path().join("figs");
    let o = testbed(&[
        "analyze",
        run.join("run.csv").to_str().unwrap(),
        "--out",
        figs.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for name in ["errors", "standoff", "residuals", "consistency"] {
        for ext in ["png", "svg"] {
            let f = figs.join(format!("{name}.{ext}"));
            assert!(
                std::fs::metadata(&f).map(|m| m.len() > 10_000).unwrap_or(false),
                "{} missing or tiny",
                f.display()
            );
        }
    }
    assert!(figs.join("summary.json").is_file() && figs.join("summary.md").is_file());

    let o = testbed(&["export", "--tum", run.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let tum = std::fs::read_to_string(run.join("estimate.tum")).unwrap();
    let lines: Vec<&str> = tum.lines().filter(|l| !l.starts_with('#')).collect();
    assert_eq!(lines.len(), 100);
    assert_eq!(lines[0].split_whitespace().count(), 8);

    let svg = tmp.path().join("rig.svg");
    let o = testbed(&["diagram", "--out", svg.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(
        text.contains("rail: 600 mm travel") && text.contains("66 deg HFOV"),
        "the diagram must be drawn from config"
    );
}

#[test]
fn analyze_rejects_a_broken_csv_with_its_line() {
    let tmp = tempfile::tempdir().unwrap();
    let csv = tmp.path().join("run.csv");
    std::fs::write(&csv, "frame_seq,station\n1,2\n").unwrap();
    let o = testbed(&[
        "analyze",
        csv.to_str().unwrap(),
        "--out",
        tmp.path().join("o").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("missing columns"), "{}", stderr(&o));
}

#[test]
fn stage_budget_dry_run_and_a_missing_daemon() {
    let o = testbed(&["stage", "budget"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let table = String::from_utf8_lossy(&o.stdout);
    for row in [
        "rail step resolution",
        "rail homing repeatability",
        "turntable homing repeatability",
        "residual backlash",
        "turntable microstep accuracy",
        "mount offset",
        "turntable, once per table revolution",
        "total",
    ] {
        assert!(table.contains(row), "no {row:?} in\n{table}");
    }
    let o = testbed(&["stage", "move", "--rail-mm", "120", "--dry-run"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("rail 120.0000 mm") && out.contains("simulated truth: carriage 1"),
        "{out}"
    );
    let o = testbed(&["stage", "move", "--rail-mm", "620", "--dry-run"]);
    assert!(
        !o.status.success() && stderr(&o).contains("outside the travel [0, 0.6"),
        "{}",
        stderr(&o)
    );
    let o = testbed(&["stage", "status", "--domain", &format!("nobody-{}", std::process::id())]);
    assert!(
        !o.status.success() && stderr(&o).contains("no stage daemon on domain nobody-"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn doctor_reports_every_check_and_fails_only_on_what_the_pipeline_needs() {
    let o = testbed(&["doctor"]);
    let out = String::from_utf8_lossy(&o.stdout);
    for name in [
        "machine",
        "OpenCV",
        "/dev/shm",
        "iceoryx2 leftovers",
        "GPIO",
        "light PWM",
        "camera",
        "clock source",
        "real-time priority",
    ] {
        assert!(out.contains(name), "no {name:?} check in\n{out}");
    }
    assert!(out.contains("OpenCV               4."), "{out}");
    // Off a Pi the rig's checks are warnings, so the verdict rests on OpenCV and /dev/shm.
    let failed = out.lines().any(|l| l.starts_with("FAIL"));
    assert_eq!(o.status.success(), !failed, "{out}\n{}", stderr(&o));
}

#[test]
fn committed_cad_files_are_what_the_config_generates() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("cad");
    let o = testbed(&["cad", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in [
        "body.scad",
        "markers.svg",
        "carriage/carriage.scad",
        "turntable/wheel.scad",
        "turntable/worm.scad",
        "turntable/table.scad",
        "turntable/base.scad",
        "turntable/saddle.scad",
        "light-arm/hub.scad",
        "light-arm/quadrant.scad",
        "light-arm/members.md",
    ] {
        assert_eq!(
            std::fs::read_to_string(out.join(f)).unwrap(),
            std::fs::read_to_string(repo().join("CAD").join(f)).unwrap(),
            "CAD/{f} is stale: run `testbed cad --out CAD`"
        );
    }
    // The relief's shell, which body.scad imports: a million triangles of 50 bytes.
    for f in ["body.stl", "surface.stl"] {
        assert!(std::fs::metadata(out.join(f)).unwrap().len() > 50_000_000, "{f}");
    }
    // Every rig part's STL is written, and reads back as closed shells.
    for f in ["carriage/carriage.stl", "turntable/wheel.stl", "light-arm/hub.stl"] {
        let bytes = std::fs::read(out.join(f)).unwrap();
        let mesh = stl_io::read_stl(&mut std::io::Cursor::new(&bytes)).unwrap();
        assert!(!mesh.faces.is_empty(), "{f}");
    }
    // Never overwritten.
    let o = testbed(&["cad", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success() && stderr(&o).contains("already exists"));
}

#[test]
fn calibration_on_rendered_board_views_recovers_the_camera_and_writes_only_the_camera_block() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("config.yaml");
    let shipped = std::fs::read_to_string(repo().join("config.yaml")).unwrap();
    std::fs::write(&config, &shipped).unwrap();
    let views = tmp.path().join("views");
    let cfg = config.to_str().unwrap();
    let o = testbed(&[
        "--config",
        cfg,
        "calibrate",
        "capture",
        "--simulate",
        "--out",
        views.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("image coverage 100%"));
    let o = testbed(&[
        "--config",
        cfg,
        "calibrate",
        "solve",
        "--views",
        views.to_str().unwrap(),
        "--write",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    let rms: f64 =
        out.split("reprojection RMS ").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap();
    assert!(rms < 0.5, "{out}");
    let written = testbed_config::Config::load(&config).unwrap();
    let truth = testbed_config::Config::load(&repo().join("config.yaml")).unwrap();
    assert!(
        (written.camera.fx_px / truth.camera.fx_px - 1.0).abs() < 0.005
            && (written.camera.fy_px / truth.camera.fy_px - 1.0).abs() < 0.005
    );
    // Only the camera block's values changed; comments and every other line as they were.
    let after = std::fs::read_to_string(&config).unwrap();
    for (a, b) in shipped.lines().zip(after.lines()) {
        if a != b {
            let key = a.trim_start().split(':').next().unwrap();
            assert!(
                ["fx_px", "fy_px", "cx_px", "cy_px", "distortion", "hfov_deg"].contains(&key),
                "{a:?} became {b:?}"
            );
            if let Some(c) = a.find(" #") {
                assert!(b.ends_with(&a[c + 1..]), "comment lost: {a:?} became {b:?}");
            }
        }
    }
    assert_eq!(shipped.lines().count(), after.lines().count());
}

#[test]
fn a_rig_run_off_the_rig_fails_at_once_naming_the_missing_hardware() {
    // On a Pi this would move the motors: not a test to run there.
    if std::fs::read_to_string("/proc/device-tree/model").is_ok_and(|m| m.contains("Raspberry Pi"))
    {
        eprintln!("skipped on a Raspberry Pi: it would drive the stage");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("rig");
    let o = testbed(&["run", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    // Both rig daemons fail here (no GPIO, no rpicam-vid); whichever the supervisor notices
    // first is reported, with its reason.
    let e = stderr(&o);
    let stage = e.contains("the stage daemon exited") && e.contains("GPIO");
    let camera = e.contains("the capture daemon exited") && e.contains("rpicam-vid");
    assert!(stage || camera, "{e}");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["status"], "failed");
}

/// The rig's light arm is set by hand: a rig sweep over several arm settings with nobody at a
/// terminal to ask is refused before anything starts (here stdin is not a terminal).
#[test]
fn an_unattended_rig_run_that_moves_the_light_arm_is_refused_before_it_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let shipped = std::fs::read_to_string(repo().join("config.yaml")).unwrap();
    let config = tmp.path().join("config.yaml");
    std::fs::write(&config, shipped.replacen("light_arm_deg: [40]", "light_arm_deg: [20, 80]", 1))
        .unwrap();
    let out = tmp.path().join("rig");
    let o = Command::new(env!("CARGO_BIN_EXE_testbed"))
        .args(["--config", config.to_str().unwrap(), "run", "--out", out.to_str().unwrap()])
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("2 arm settings") && e.contains("not a terminal"),
        "{e}"
    );
    assert!(!out.exists(), "a refused run left a directory");
}

#[test]
fn a_webcam_run_without_a_webcam_says_which_device() {
    if std::path::Path::new("/dev/video0").exists() {
        eprintln!("skipped: this machine has /dev/video0, and the test is about its absence");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("desk");
    let o = testbed(&[
        "run",
        "--simulate",
        "--webcam",
        "--time-scale",
        "0.02",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("the capture daemon exited") && e.contains("/dev/video0: cannot open it"),
        "{e}"
    );
}

#[test]
fn a_camera_refocused_since_its_calibration_is_refused_before_anything_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let shipped = std::fs::read_to_string(repo().join("config.yaml")).unwrap();
    // Calibrated at 3 dioptres; the capture lock says 2.5.
    let text = shipped.replacen(
        "calibrated_at: null",
        "calibrated_at: { lens_position: 3.0, mode: \"1536:864:10:P\" }",
        1,
    );
    assert_ne!(text, shipped, "the shipped config changed shape");
    let config = tmp.path().join("config.yaml");
    std::fs::write(&config, text).unwrap();
    let out = tmp.path().join("run");
    let o = testbed(&[
        "--config",
        config.to_str().unwrap(),
        "run",
        "--simulate",
        "--rpicam",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("capture.rpicam.lock") && e.contains("camera.calibrated_at"), "{e}");
    assert!(!out.exists(), "a refused run left a directory");
}

fn station_errors_mm(monte_carlo: &Path) -> Vec<(f64, f64)> {
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(monte_carlo.join("monte_carlo.json")).unwrap())
            .unwrap();
    r["stations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let e = &s["position_error_mm"];
            let n = e["n"].as_f64().unwrap();
            (e["mean"].as_f64().unwrap(), e["std"].as_f64().unwrap() / n.sqrt())
        })
        .collect()
}

/// The rig calibration end to end on the simulated as-built rig: the calibration sweep through the real
/// pipeline (rendered frames, OpenCV's corners), the fit, --write, the budget, and a sweep on
/// the calibrated geometry against one on a perfect rig.
#[test]
fn calibrate_rig_recovers_the_as_built_rig_and_the_budget_and_runs_inherit_it() {
    let tmp = tempfile::tempdir().unwrap();
    let shipped = std::fs::read_to_string(repo().join("config.yaml")).unwrap();
    let config = tmp.path().join("config.yaml");
    std::fs::write(&config, shipped.replacen("    supersample: 3 ", "    supersample: 1 ", 1))
        .unwrap();
    let c = config.to_str().unwrap();
    let before =
        String::from_utf8_lossy(&testbed(&["--config", c, "stage", "budget"]).stdout).into_owned();
    // Bad sweeps are refused before anything starts.
    let cal = tmp.path().join("calibration");
    let cal_s = cal.to_str().unwrap();
    let o = testbed(&[
        "--config",
        c,
        "calibrate",
        "rig",
        "--simulate",
        "--out",
        cal_s,
        "--stations-m",
        "0.9,0.3",
    ]);
    assert!(!o.status.success() && stderr(&o).contains("--stations-m 0.9"), "{}", stderr(&o));
    let o = testbed(&[
        "--config",
        c,
        "calibrate",
        "rig",
        "--simulate",
        "--out",
        cal_s,
        "--turntable-deg",
        "0",
    ]);
    assert!(!o.status.success() && stderr(&o).contains("two values each"), "{}", stderr(&o));
    // A live calibration with no pipeline on its domain names the domain and leaves only the
    // empty calibration directory it had created.
    let nobody = format!("nobody-{}", std::process::id());
    let live = tmp.path().join("live");
    let o = testbed(&[
        "--config",
        c,
        "calibrate",
        "rig",
        "--domain",
        &nobody,
        "--out",
        live.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success()
            && stderr(&o).contains(&format!("no stage or capture daemon on domain {nobody}")),
        "{}",
        stderr(&o)
    );
    assert!(!live.join("calibration.json").exists());
    assert!(!cal.exists());

    let o = testbed(&[
        "--config",
        c,
        "calibrate",
        "rig",
        "--simulate",
        "--write",
        "--out",
        cal_s,
        "--stations-m",
        "0.5,0.35,0.2",
        "--turntable-deg",
        "0,60,120,240,300",
        "--frames",
        "2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("not observed: +0.71 mount_offset_m[0] -0.71 rail_zero_m ("), "{out}");
    assert!(out.contains("not observed: +1.00 turntable_pivot_m[2] ("), "{out}");
    assert!(cal.join("views.csv").is_file(), "{out}");
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(cal.join("calibration.json")).unwrap()).unwrap();
    // At every run station the fitted camera pose is within 3 sigma of the as-built one and
    // far closer than the believed geometry put it.
    for s in record["stations"].as_array().unwrap() {
        let (err, sigma, was) = (
            s["position_error_m"].as_f64().unwrap(),
            s["position_sigma_m"].as_f64().unwrap(),
            s["position_error_before_m"].as_f64().unwrap(),
        );
        assert!(err < 3.0 * sigma && err < was / 5.0, "{s}");
        let (qe, qs) =
            (s["attitude_error_deg"].as_f64().unwrap(), s["attitude_sigma_deg"].as_f64().unwrap());
        assert!(qe < 3.0 * qs, "{s}");
    }
    // --write: the geometry and its record, which the budget then uses.
    let written = testbed_config::Config::load(&config).unwrap();
    let rec = written.stage.geometry.calibrated.clone().expect("calibrated record written");
    assert_eq!(rec.views, cal_s);
    assert!(written.stage.geometry.mount_rotation_deg[2] > 0.3, "{:?}", written.stage.geometry);
    let after =
        String::from_utf8_lossy(&testbed(&["--config", c, "stage", "budget"]).stdout).into_owned();
    let total = |t: &str| -> f64 {
        let line = t.lines().find(|l| l.starts_with("total")).unwrap();
        line.split_whitespace().nth(1).unwrap().parse().unwrap()
    };
    assert!(
        after.contains("rig geometry, calibrated") && !after.contains("mount offset"),
        "{after}"
    );
    // One ray per pixel (the test's frames) leaves the corners about eight times noisier than
    // the shipped 3 x 3, and the fit's 1-sigma with them; still well below the hand-measured
    // geometry's (the shipped frames' calibration: README, "The rig calibration").
    assert!(total(&after) < 0.6 * total(&before), "{before}\n{after}");
    // A run's manifest names the calibration its truth came from.
    let run = tmp.path().join("run");
    let o = testbed(&[
        "--config",
        c,
        "run",
        "--simulate",
        "--direct",
        "--in-process",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["geometry_calibration"]["views"], cal_s);

    // Position error per station on the calibrated rig no worse than on a perfect one (the
    // same Monte Carlo seeds; within 3 standard errors of their difference plus the
    // calibration's own 3-sigma), where the uncalibrated rig is millimetres off.
    let perfect = tmp.path().join("perfect.yaml");
    std::fs::write(&perfect, common::perfect_rig(&std::fs::read_to_string(&config).unwrap()))
        .unwrap();
    let mc = |cfg: &Path, name: &str| {
        let dir = tmp.path().join(name);
        let o = testbed(&[
            "--config",
            cfg.to_str().unwrap(),
            "run",
            "--simulate",
            "--direct",
            "--monte-carlo",
            "10",
            "--out",
            dir.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        station_errors_mm(&dir)
    };
    let (calibrated, ideal) = (mc(&config, "mc-calibrated"), mc(&perfect, "mc-perfect"));
    let bound_mm = 3.0 * rec.position_sigma_m * 1e3;
    for (k, ((a, sa), (b, sb))) in calibrated.iter().zip(&ideal).enumerate() {
        let slack = 3.0 * (sa * sa + sb * sb).sqrt() + bound_mm;
        assert!(
            a <= &(b + slack),
            "station {k}: {a:.3} mm calibrated, {b:.3} mm perfect (slack {slack:.3})"
        );
    }
}

/// `testbed render` with the light's geometry from the command line: the same pose under two
/// arm azimuths is a different image, and an elevation beyond the zenith is refused.
#[test]
fn render_takes_the_light_arm_and_elevation() {
    let tmp = tempfile::tempdir().unwrap();
    let frame = |arm: &str, name: &str| {
        let out = tmp.path().join(name);
        let o = testbed(&[
            "render",
            "--rail-m",
            "0.3",
            "--supersample",
            "1",
            "--light-elevation-deg",
            "12",
            "--light-arm-deg",
            arm,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        std::fs::read(out).unwrap()
    };
    let (a, b) = (frame("20", "a.png"), frame("80", "b.png"));
    assert_ne!(a, b, "the light moved and the frame did not change");
    let o = testbed(&[
        "render",
        "--rail-m",
        "0.3",
        "--light-elevation-deg",
        "95",
        "--out",
        tmp.path().join("c.png").to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("--light-elevation-deg 95"),
        "{}",
        stderr(&o)
    );
}

/// Every subcommand that reads a config, run from a directory that has no config.yaml with
/// `--config` naming one: each process the CLI starts (the daemons, a calibration's
/// pipeline, a bench's runs) is given that config too.
#[test]
fn every_subcommand_that_reads_a_config_runs_from_any_directory() {
    let tmp = tempfile::tempdir().unwrap();
    let shipped = std::fs::read_to_string(repo().join("config.yaml")).unwrap();
    let config = tmp.path().join("elsewhere.yaml");
    let short = common::perfect_rig(&shipped)
        .replacen("stations_m: [0.6, 0.5, 0.4, 0.3, 0.2]", "stations_m: [0.4]", 1)
        .replacen("frames_per_station: 20", "frames_per_station: 3", 1)
        .replacen("steady_state_after: 10 ", "steady_state_after: 1 ", 1)
        .replacen("    supersample: 3 ", "    supersample: 1 ", 1);
    std::fs::write(&config, short).unwrap();
    let cwd = tempfile::tempdir().unwrap();
    let c = config.to_str().unwrap();
    let at = |name: &str| tmp.path().join(name).to_str().unwrap().to_string();
    let commands: Vec<Vec<String>> = vec![
        vec!["config", "check"],
        vec!["stage", "budget"],
        vec!["stage", "move", "--rail-mm", "100", "--dry-run"],
        vec!["stage", "phase", "--dry-run", "--homings", "3"],
        vec!["render", "--rail-m", "0.3", "--supersample", "1", "--out", &at("f.png")],
        vec!["landmarks", "--out", &at("landmarks.csv")],
        vec!["diagram", "--out", &at("rig.svg")],
        vec!["run", "--simulate", "--direct", "--in-process", "--out", &at("direct")],
        vec!["run", "--simulate", "--time-scale", "0", "--out", &at("rendered")],
        vec!["bench", "pipeline", "--frames", "3", "--out", &at("bench")],
        vec![
            "calibrate",
            "rig",
            "--simulate",
            "--out",
            &at("cal"),
            "--stations-m",
            "0.4,0.3",
            "--turntable-deg",
            "0,90,180,270",
            "--frames",
            "1",
        ],
        vec!["bench", "transport", "--frames", "5", "--sizes-kib", "64"],
    ]
    .into_iter()
    .map(|v| v.into_iter().map(String::from).collect())
    .collect();
    for args in commands {
        let o = Command::new(env!("CARGO_BIN_EXE_testbed"))
            .current_dir(cwd.path())
            .arg("--config")
            .arg(c)
            .args(&args)
            .output()
            .unwrap();
        assert!(o.status.success(), "testbed {}:\n{}", args.join(" "), stderr(&o));
    }
    assert!(!cwd.path().join("config.yaml").exists());
}
