//! The pipeline as processes over real iceoryx2 shared memory, each test in its own domain.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;

mod common;
use common::*;

#[test]
fn a_short_rendered_sweep_through_the_processes_logs_every_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.25]", 4);
    let out = tmp.path().join("run");
    let domain = format!("test-sweep-{}", std::process::id());
    let o = spawn_run(&config, &out, &domain).wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let data = testbed_analysis::read::read_run_csv(&out.join("run.csv")).unwrap();
    // Exactly one row per captured frame, estimate and truth present, the stamps chain full.
    assert_eq!(data.rows.len(), 8);
    let seqs: Vec<u64> = data.rows.iter().map(|r| r.frame_seq).collect();
    assert_eq!(seqs, (0..8).collect::<Vec<_>>());
    for r in &data.rows {
        assert!(r.true_qw != 0.0 && r.est_qw != 0.0);
        assert!(r.n_accepted >= 8, "frame {}: {} landmarks", r.frame_seq, r.n_accepted);
        let s = r.stamps();
        assert!(
            s.t_captured_ns < s.t_published_ns
                && s.t_published_ns <= s.t_detect_in_ns
                && s.t_detect_in_ns < s.t_detect_out_ns
                && s.t_detect_out_ns <= s.t_estimate_in_ns
                && s.t_estimate_in_ns < s.t_estimate_out_ns,
            "stamps out of order: {s:?}"
        );
    }
    let last = data.rows.last().unwrap();
    let err = (last.estimate().p - last.truth().p).norm();
    assert!(err < 0.002, "position error at the last station {:.3} mm", err * 1e3);
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["status"], "ok", "{manifest}");
    assert!(out.join("errors.png").is_file() && out.join("summary.json").is_file());
}

#[test]
fn a_killed_daemon_with_no_restarts_left_fails_the_run_with_a_clear_message() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3, 0.25]", 40);
    // No restarts: the death itself is the failure (faults.rs restarts daemons).
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(&config, text.replacen("max_restarts: 2 ", "max_restarts: 0 ", 1)).unwrap();
    let out = tmp.path().join("run");
    let domain = format!("test-kill-{}", std::process::id());
    let run = spawn_run(&config, &out, &domain);
    // Wait until frames flow, then kill the detector.
    let csv = out.join("run.csv");
    wait_for_lines(&csv, 3);
    let pids = pids_of(&format!("daemon detect --domain {domain}"));
    assert_eq!(pids.len(), 1, "{pids:?}");
    // SAFETY: kill(2) on a child of this test; at worst the pid is already gone.
    unsafe { libc::kill(pids[0], libc::SIGKILL) };
    let killed = std::time::Instant::now();
    let o = run.wait_with_output().unwrap();
    assert!(
        killed.elapsed().as_secs() < 10,
        "the supervisor took {:?} to notice",
        killed.elapsed()
    );
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("the detect daemon exited") && e.contains("signal: 9"), "{e}");
    assert!(e.contains("no restarts left (run.max_restarts = 0)"), "{e}");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["status"], "failed");
    // The other daemons were stopped.
    std::thread::sleep(std::time::Duration::from_millis(200));
    assert!(pids_of(&format!("--domain {domain}")).is_empty(), "daemons left running");
}

#[test]
fn a_killed_supervisor_takes_its_daemons_down_and_the_stage_disables_first() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3, 0.25]", 40);
    let out = tmp.path().join("run");
    let domain = format!("test-orphan-{}", std::process::id());
    let mut run = spawn_run(&config, &out, &domain);
    wait_for_lines(&out.join("run.csv"), 3);
    // SIGKILL: the supervisor runs no code of its own; the kernel's parent-death signal must
    // reach every daemon.
    run.kill().unwrap();
    run.wait().unwrap();
    wait_until_daemons_gone(&domain);
    let log = std::fs::read_to_string(out.join("logs/stage.log")).unwrap();
    assert!(log.contains("stage disabled: drivers off, light off"), "{log}");
    // The manifest still says "running": the next command that touches the run marks it
    // aborted and warns; every later one warns too, and leaves the manifest as it is.
    assert_eq!(manifest(&out)["status"], "running");
    let export = || {
        testbed()
            .args(["--config", config.to_str().unwrap(), "export", "--tum", out.to_str().unwrap()])
            .output()
            .unwrap()
    };
    let o = export();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && err.contains("aborted"), "{err}");
    assert_eq!(manifest(&out)["status"], "aborted");
    let marked = std::fs::read(out.join("manifest.json")).unwrap();
    assert!(String::from_utf8_lossy(&export().stderr).contains("aborted"));
    assert_eq!(std::fs::read(out.join("manifest.json")).unwrap(), marked);
}

#[test]
fn two_pipelines_with_different_domains_do_not_see_each_other_and_a_late_logger_gets_every_later_row(
) {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3]", 12);
    let (out_a, out_b) = (tmp.path().join("a"), tmp.path().join("b"));
    let (da, db) =
        (format!("test-a-{}", std::process::id()), format!("test-b-{}", std::process::id()));
    let a = spawn_run(&config, &out_a, &da);
    let b = spawn_run(&config, &out_b, &db);
    // Attach a second logger to pipeline A once it is running.
    let csv_a = out_a.join("run.csv");
    wait_for_lines(&csv_a, 4);
    let late = tmp.path().join("late.csv");
    let mut logger = KillOnDrop(
        testbed()
            .args([
                "--config",
                config.to_str().unwrap(),
                "log",
                "--domain",
                &da,
                "--out",
                late.to_str().unwrap(),
            ])
            .spawn()
            .unwrap(),
    );
    let (oa, ob) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
    assert!(oa.status.success(), "{}", String::from_utf8_lossy(&oa.stderr));
    assert!(ob.status.success(), "{}", String::from_utf8_lossy(&ob.stderr));
    // SAFETY: kill(2) on a child of this test; at worst the pid is already gone.
    unsafe { libc::kill(logger.0.id() as i32, libc::SIGTERM) };
    assert!(logger.0.wait().unwrap().success());
    let rows = |p: &Path| testbed_analysis::read::read_run_csv(p).unwrap().rows;
    // Each pipeline logged exactly its own 24 frames.
    assert_eq!(rows(&csv_a).len(), 24);
    assert_eq!(rows(&out_b.join("run.csv")).len(), 24);
    // The late logger has every row from its attachment on: a non-empty suffix of A's.
    let (all, tail) = (rows(&csv_a), rows(&late));
    assert!(
        !tail.is_empty() && tail.len() < all.len(),
        "late logger got {} of {}",
        tail.len(),
        all.len()
    );
    let offset = all.len() - tail.len();
    for (x, y) in all[offset..].iter().zip(&tail) {
        assert_eq!(x.frame_seq, y.frame_seq);
        assert_eq!(x.est_px, y.est_px);
    }
}

#[test]
fn sigint_disables_the_stage_stops_the_children_and_marks_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3, 0.25]", 40);
    let out = tmp.path().join("run");
    let domain = format!("test-sigint-{}", std::process::id());
    let run = spawn_run(&config, &out, &domain);
    let csv = out.join("run.csv");
    wait_for_lines(&csv, 3);
    // SAFETY: kill(2) on a child of this test; at worst the pid is already gone.
    unsafe { libc::kill(run.id() as i32, libc::SIGINT) };
    let o = run.wait_with_output().unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("interrupted"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["status"], "failed");
    assert!(std::fs::read_to_string(out.join("logs/stage.log"))
        .unwrap()
        .contains("stage disabled"));
    std::thread::sleep(std::time::Duration::from_millis(200));
    assert!(pids_of(&format!("--domain {domain}")).is_empty(), "daemons left running");
    // What was logged is complete rows only, and capture stopped within a few frames of the
    // signal, not at the end of the station's 40.
    let data = testbed_analysis::read::read_run_csv(&csv).unwrap();
    assert!(data.warnings.is_empty() && !data.rows.is_empty());
    assert!(data.rows.len() < 12, "{} frames after SIGINT at frame 2", data.rows.len());
    // Files carry no terminal colour codes.
    for log in ["stage", "capture", "estimate"] {
        let text = std::fs::read_to_string(out.join(format!("logs/{log}.log"))).unwrap();
        assert!(!text.contains('\x1b'), "ANSI codes in {log}.log");
    }
    assert!(!manifest.to_string().contains("\\u001b"), "ANSI codes in the manifest");
}

#[test]
fn up_runs_the_pipeline_until_ctrl_c_and_then_disables_the_stage() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4]", 1);
    let logs = tmp.path().join("logs");
    let domain = format!("test-up-{}", std::process::id());
    let mut up = testbed()
        .args([
            "--config",
            config.to_str().unwrap(),
            "up",
            "--logs",
            logs.to_str().unwrap(),
            "--domain",
            &domain,
            "--time-scale",
            "0.01",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Up once it says so (under load the daemons can take seconds to connect; a signal
    // before that is a failed start, rightly).
    let stdout = up.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let said =
        rx.recv_timeout(std::time::Duration::from_secs(120)).expect("the pipeline never came up");
    assert!(said.contains(&format!("pipeline up on domain {domain}")), "{said}");
    assert!(!pids_of(&format!("daemon capture --domain {domain}")).is_empty());
    // SAFETY: kill(2) on a child of this test; at worst the pid is already gone.
    unsafe { libc::kill(up.id() as i32, libc::SIGINT) };
    let o = up.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(std::fs::read_to_string(logs.join("stage.log")).unwrap().contains("stage disabled"));
    std::thread::sleep(std::time::Duration::from_millis(200));
    assert!(pids_of(&format!("--domain {domain}")).is_empty(), "daemons left running");
}

#[test]
fn bench_commands_drive_a_running_stage_daemon() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4]", 1);
    let domain = format!("test-bench-{}", std::process::id());
    let cfg = config.to_str().unwrap();
    let mut daemon = KillOnDrop(
        testbed()
            .args(["--config", cfg, "daemon", "stage", "--domain", &domain, "--time-scale", "0"])
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let stage = |args: &[&str]| {
        let mut all = vec!["--config", cfg, "stage"];
        all.extend_from_slice(args);
        all.extend_from_slice(&["--domain", &domain]);
        testbed().args(&all).output().unwrap()
    };
    // The daemon may still be starting: status until it answers.
    let start = std::time::Instant::now();
    while !stage(&["status"]).status.success() {
        assert!(start.elapsed().as_secs() < 30, "the stage daemon never came up");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let refused = stage(&["move", "--rail-mm", "100"]);
    assert!(
        !refused.status.success() && String::from_utf8_lossy(&refused.stderr).contains("not homed"),
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );
    assert!(stage(&["home"]).status.success());
    let moved = stage(&["move", "--rail-mm", "250"]);
    assert!(moved.status.success(), "{}", String::from_utf8_lossy(&moved.stderr));
    let turned = stage(&["turn", "--deg", "30.001"]);
    assert!(turned.status.success());
    let status = String::from_utf8_lossy(&stage(&["status"]).stdout).into_owned();
    // 30.001 deg is 16000.53 microsteps of 0.001875 deg (the 60:1 worm): the table stops at
    // the nearest, 30.001875.
    assert!(
        status.contains("homed true")
            && status.contains("rail 250.0000 mm")
            && status.contains("turntable 30.0019"),
        "{status}"
    );
    let out_of_travel = stage(&["move", "--rail-mm", "700"]);
    assert!(
        String::from_utf8_lossy(&out_of_travel.stderr).contains("target outside the travel"),
        "{}",
        String::from_utf8_lossy(&out_of_travel.stderr)
    );
    // Still where it was.
    assert!(String::from_utf8_lossy(&stage(&["status"]).stdout).contains("rail 250.0000 mm"));
    // SAFETY: kill(2) on a child of this test; at worst the pid is already gone.
    unsafe { libc::kill(daemon.0.id() as i32, libc::SIGTERM) };
    let o = std::mem::replace(&mut daemon.0, Command::new("true").spawn().unwrap())
        .wait_with_output()
        .unwrap();
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("stage disabled: drivers off, light off"));
}

#[test]
fn a_recorded_sweep_replays_through_detect_and_estimate_to_the_same_result() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3]", 5);
    let cfg = config.to_str().unwrap();
    let frames = tmp.path().join("frames");
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let run = |extra: &[&str], out: &Path| {
        let mut args = vec![
            "--config",
            cfg,
            "run",
            "--simulate",
            "--time-scale",
            "0.02",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        testbed().args(&args).output().unwrap()
    };
    let o = run(&["--record", frames.to_str().unwrap()], &a);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let index = std::fs::read_to_string(frames.join("index.csv")).unwrap();
    assert_eq!(index.lines().count(), 11, "{index}");
    let o = run(&["--replay", frames.to_str().unwrap()], &b);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows = |p: &Path| testbed_analysis::read::read_run_csv(&p.join("run.csv")).unwrap().rows;
    let (ra, rb) = (rows(&a), rows(&b));
    assert_eq!(ra.len(), 10);
    assert_eq!(ra.len(), rb.len());
    for (x, y) in ra.iter().zip(&rb) {
        // The same pixels: the same detections, the same truth.
        assert_eq!(
            (x.station, x.n_obs, x.n_accepted),
            (y.station, y.n_obs, y.n_accepted),
            "frame {}",
            x.frame_seq
        );
        assert_eq!(x.truth().p, y.truth().p);
        // The filter's time steps come from the wall clock, so the estimates agree closely,
        // not bit for bit.
        assert!(
            (x.estimate().p - y.estimate().p).norm() < 2e-5,
            "frame {}: {:?} vs {:?}",
            x.frame_seq,
            x.estimate().p,
            y.estimate().p
        );
    }
    // A recording is never overwritten, and a replay that asks for more than was recorded fails.
    let o = run(&["--record", frames.to_str().unwrap()], &tmp.path().join("c"));
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("already exists"));
    let more = short_config(
        &std::fs::create_dir_all(tmp.path().join("more")).map(|_| tmp.path().join("more")).unwrap(),
        "[0.4, 0.3]",
        6,
    );
    let o = testbed()
        .args([
            "--config",
            more.to_str().unwrap(),
            "run",
            "--simulate",
            "--time-scale",
            "0.02",
            "--replay",
            frames.to_str().unwrap(),
            "--out",
            tmp.path().join("d").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let log = std::fs::read_to_string(tmp.path().join("d/logs/capture.log")).unwrap();
    assert!(log.contains("no more recorded frames of station 0"), "{log}");
}

#[test]
fn the_direct_simulator_replaces_capture_and_detect_and_agrees_with_the_in_process_run() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.5, 0.3]", 6);
    let cfg = config.to_str().unwrap();
    let (a, b) = (tmp.path().join("procs"), tmp.path().join("inproc"));
    let o = testbed()
        .args([
            "--config",
            cfg,
            "run",
            "--simulate",
            "--direct",
            "--time-scale",
            "0.02",
            "--out",
            a.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let log = std::fs::read_dir(a.join("logs"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect::<Vec<_>>();
    assert!(
        log.contains(&"direct.log".to_string()) && !log.contains(&"detect.log".to_string()),
        "{log:?}"
    );
    let o = testbed()
        .args([
            "--config",
            cfg,
            "run",
            "--simulate",
            "--direct",
            "--in-process",
            "--out",
            b.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows = |p: &Path| testbed_analysis::read::read_run_csv(&p.join("run.csv")).unwrap().rows;
    let (ra, rb) = (rows(&a), rows(&b));
    assert_eq!(ra.len(), 12);
    assert_eq!(ra.len(), rb.len());
    // The same seed draws the same noise for the first frame, so the first updates agree but
    // for the simulated stage: homed, it sits up to a microstep off its nominal pose, and a
    // turntable microstep (0.0225 deg) is 0.2 mm sideways at 0.5 m. The in-process run uses
    // the nominal pose.
    let first = (ra[0].estimate().p - rb[0].estimate().p).norm();
    assert!(first < 1e-4, "first updates differ by {:.2} um", first * 1e6);
    assert_eq!(ra[0].n_obs, rb[0].n_obs);
    let err = |r: &testbed_estimator::record::RunRow| (r.estimate().p - r.truth().p).norm();
    for (x, y) in ra.iter().zip(&rb).skip(2) {
        // Both runs converge alike (from 114 mm to millimetres by the third frame); the process
        // run also carries the stage's real offset.
        assert!(
            err(x) < 5e-3 && (err(x) - err(y)).abs() < 3e-4,
            "frame {}: {:.3} mm through the processes, {:.3} in process",
            x.frame_seq,
            err(x) * 1e3,
            err(y) * 1e3
        );
    }
}

#[test]
fn pnp_on_the_first_frame_initializes_the_filter() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3]", 3);
    let text = std::fs::read_to_string(&config).unwrap().replacen(
        "    source: config ",
        "    source: pnp ",
        1,
    );
    assert!(text.contains("    source: pnp "), "the shipped config changed shape");
    std::fs::write(&config, text).unwrap();
    let out = tmp.path().join("run");
    let o = testbed()
        .args([
            "--config",
            config.to_str().unwrap(),
            "run",
            "--simulate",
            "--time-scale",
            "0.02",
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let log = std::fs::read_to_string(out.join("logs/estimate.log")).unwrap();
    assert!(log.contains("initialized from PnP on frame 0"), "{log}");
    let rows = testbed_analysis::read::read_run_csv(&out.join("run.csv")).unwrap().rows;
    // Started at the PnP pose, not 114 mm / 10 deg off: the first update converges in fewer
    // Gauss-Newton steps than from the configured guess (5), to the same accuracy.
    assert!(
        rows[0].iterations <= 3,
        "{} iterations, {} gated of {}",
        rows[0].iterations,
        rows[0].n_gated,
        rows[0].n_obs
    );
    assert!((rows[0].estimate().p - rows[0].truth().p).norm() < 3e-3);
    // The in-process direct run cannot do PnP: it says so.
    let o = testbed()
        .args([
            "--config",
            config.to_str().unwrap(),
            "run",
            "--simulate",
            "--direct",
            "--in-process",
            "--out",
            tmp.path().join("d").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        !o.status.success()
            && String::from_utf8_lossy(&o.stderr).contains("pnp runs in the estimate daemon")
    );
}

#[test]
fn calibrate_noise_measures_the_detector_at_the_parked_stage_and_writes_the_config() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4]", 1);
    let cfg = config.to_str().unwrap();
    let logs = tmp.path().join("logs");
    let domain = format!("test-noise-{}", std::process::id());
    let up = KillOnDrop(
        testbed()
            .args([
                "--config",
                cfg,
                "up",
                "--logs",
                logs.to_str().unwrap(),
                "--domain",
                &domain,
                "--time-scale",
                "0",
            ])
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let tb = |args: &[&str]| testbed().args([&["--config", cfg], args].concat()).output().unwrap();
    let start = std::time::Instant::now();
    // `up` homes the stage; once homed, park it at 0.4 m with the light on.
    while !tb(&["stage", "status", "--domain", &domain]).stdout.starts_with(b"homed true") {
        assert!(start.elapsed().as_secs() < 60, "the pipeline never came up");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    // Not lit: nothing to measure, and it says why.
    let dark = tb(&["calibrate", "noise", "--domain", &domain, "--frames", "10"]);
    assert!(
        !dark.status.success()
            && String::from_utf8_lossy(&dark.stderr).contains("is the body in view and lit"),
        "{}",
        String::from_utf8_lossy(&dark.stderr)
    );
    assert!(tb(&["stage", "move", "--rail-mm", "250", "--domain", &domain]).status.success());
    assert!(tb(&["stage", "light", "--level", "1", "--domain", &domain]).status.success());
    let o = tb(&["calibrate", "noise", "--domain", &domain, "--frames", "20", "--write"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("20 frames at station 0") && out.contains("pooled per axis"), "{out}");
    // Rendered corners jitter by hundredths to tenths of a pixel: far below the shipped 0.7.
    let written = testbed_config::Config::load(&config).unwrap().estimator.sigma_pixel;
    assert!(written > 0.0 && written < 0.5, "sigma_pixel {written}");
    // Calibration views from the live camera: the simulated camera shows the body, not a
    // board, so it finds none and says so (views from the rendered board are tested in cli.rs).
    let views = tmp.path().join("views");
    let o = tb(&[
        "calibrate",
        "capture",
        "--domain",
        &domain,
        "--out",
        views.to_str().unwrap(),
        "--max-frames",
        "3",
    ]);
    assert!(
        !o.status.success()
            && String::from_utf8_lossy(&o.stderr)
                .contains("no board with at least 12 ChArUco corners in 3 frames"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    drop(up);
}

/// A config whose camera is the rpicam stand-in with these extra arguments.
fn rpicam_config(dir: &Path, extra: &str) -> std::path::PathBuf {
    let path = short_config(dir, "[0.4, 0.3]", 3);
    let text = std::fs::read_to_string(&path)
        .unwrap()
        .replacen(
            "    command: rpicam-vid",
            &format!("    command: {}", env!("CARGO_BIN_EXE_rpicam_stand_in")),
            1,
        )
        .replacen("    extra_args: []", &format!("    extra_args: {extra}"), 1)
        .replacen("    discard_frames: 3 ", "    discard_frames: 2 ", 1);
    assert!(
        text.contains("rpicam_stand_in") && text.contains("discard_frames: 2 "),
        "the shipped config changed shape"
    );
    std::fs::write(&path, text).unwrap();
    path
}

fn first_pixel(png: &Path) -> u8 {
    let mut r = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(png).unwrap()))
        .read_info()
        .unwrap();
    let mut buf = vec![0; r.output_buffer_size()];
    r.next_frame(&mut buf).unwrap();
    assert!(buf.iter().all(|b| *b == buf[0]), "{}: not one frame's Y plane", png.display());
    buf[0]
}

#[test]
fn the_rpicam_source_reads_y_planes_into_shared_memory_and_reports_a_dying_camera() {
    let tmp = tempfile::tempdir().unwrap();
    let config = rpicam_config(tmp.path(), "[]");
    let (frames, out) = (tmp.path().join("frames"), tmp.path().join("run"));
    let o = testbed()
        .args([
            "--config",
            config.to_str().unwrap(),
            "run",
            "--simulate",
            "--rpicam",
            "--time-scale",
            "0.02",
            "--record",
            frames.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    // Uniform frames have no markers: every update starves and the summary says so.
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("no steady-state updates"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // Each request threw away two frames, then kept three whole Y planes, in stream order.
    let mut kept: Vec<u8> =
        (0..6).map(|k| first_pixel(&frames.join(format!("frame_{k:06}.png")))).collect();
    assert_eq!(kept, [2, 3, 4, 7, 8, 9]);
    kept.clear();
    assert_eq!(testbed_analysis::read::read_run_csv(&out.join("run.csv")).unwrap().rows.len(), 6);

    // A camera process that dies after 6 frames (the second request needs 10), and one that
    // dies in the middle of a frame. With no restarts the run fails and says what happened;
    // with restarts (the default) the camera process is started again and the station redone.
    let rpicam_run = |dir: &Path, extra: &str, restarts: u32| {
        std::fs::create_dir_all(dir).unwrap();
        let config = rpicam_config(dir, extra);
        let text = std::fs::read_to_string(&config).unwrap();
        let text = text.replacen("max_restarts: 2 ", &format!("max_restarts: {restarts} "), 1);
        std::fs::write(&config, text).unwrap();
        let out = dir.join("run");
        let o = testbed()
            .args(["--config", config.to_str().unwrap(), "run", "--simulate", "--rpicam"])
            .args(["--time-scale", "0.02", "--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        (o, out)
    };
    for (extra, expect) in [
        ("[--stand-in-frames, '6']", "short read of the Y plane after 6 frames (0 bytes"),
        (
            "[--stand-in-frames, '8', --stand-in-short]",
            "short read of the Y plane after 8 frames (663552 bytes",
        ),
    ] {
        let (o, _) = rpicam_run(&tmp.path().join(format!("case-{}", expect.len())), extra, 0);
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains("the capture daemon exited"), "{e}");
        assert!(e.contains(expect), "expected {expect:?} in {e}");
    }
    let (o, out) = rpicam_run(&tmp.path().join("restarted"), "[--stand-in-frames, '6']", 2);
    // The sweep got all its frames (uniform ones, so the summary still has nothing to say).
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("no steady-state updates"), "{e}");
    let m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    let notes = m["notes"].to_string();
    assert!(
        notes.contains("station 1: the capture daemon died (exit status: 1); restarted"),
        "{m}"
    );
    let log = std::fs::read_to_string(out.join("logs/capture.log")).unwrap();
    assert!(log.contains("short read of the Y plane after 6 frames"), "{log}");
}

#[test]
fn a_rendered_monte_carlo_runs_each_sweep_through_the_processes_and_reports_per_station() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3]", 6);
    let out = tmp.path().join("mc");
    let o = testbed()
        .args(["--config", config.to_str().unwrap(), "run", "--simulate", "--monte-carlo", "3"])
        .args(["--out", out.to_str().unwrap(), "--time-scale", "0.02", "--seed", "5"])
        .args(["--vary-turntable-deg", "10"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Each run is a whole run directory of its own, through the real processes.
    let runs: Vec<Vec<testbed_estimator::record::RunRow>> = (0..3)
        .map(|i| {
            let dir = out.join(format!("runs/{i:03}"));
            assert_eq!(manifest(&dir)["status"], "ok");
            assert!(dir.join("summary.md").is_file() && dir.join("logs/capture.log").is_file());
            testbed_analysis::read::read_run_csv(&dir.join("run.csv")).unwrap().rows
        })
        .collect();
    assert!(runs.iter().all(|r| r.len() == 12));
    // Each run turned the body by its own offset within +/- 10 deg, and its config copy says so.
    let turned: Vec<f64> = runs.iter().map(|r| r[0].turntable_deg).collect();
    let off = |a: f64| if a > 180.0 { a - 360.0 } else { a };
    assert!(turned.iter().all(|a| off(*a).abs() <= 10.0 && *a != 0.0), "{turned:?}");
    assert!(turned[0] != turned[1] && turned[1] != turned[2], "{turned:?}");
    for (i, a) in turned.iter().enumerate() {
        let copy =
            testbed_config::Config::load(&out.join(format!("runs/{i:03}/config.yaml"))).unwrap();
        // Within half a microstep of the table (0.0225 deg).
        assert!((copy.run.turntable_deg[0] - a).abs() < 0.012, "run {i}: {a} against its config");
    }
    // Independent initial errors, drawn from the initial covariance (not the fixed offset).
    let first: Vec<f64> = runs.iter().map(|r| r[0].est_px).collect();
    assert!(first[0] != first[1] && first[1] != first[2], "{first:?}");
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("monte_carlo.json")).unwrap()).unwrap();
    assert_eq!((r["kind"].as_str(), r["runs"].as_u64()), (Some("rendered"), Some(3)));
    let stations = r["stations"].as_array().unwrap();
    assert_eq!(stations.len(), 2);
    // Steady state from update 2: station 0 keeps 4 of its 6 updates, station 1 all 6.
    assert_eq!(stations[0]["updates"], 4);
    assert_eq!(stations[1]["updates"], 6);
    for s in stations {
        let b = &s["anees_position"];
        assert!(b["lower"].as_f64().unwrap() < 3.0 && b["upper"].as_f64().unwrap() > 3.0, "{s}");
        assert!(b["mean"].as_f64().unwrap() > 0.0);
    }
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(md.contains("rendered runs") && md.contains("Per station"), "{md}");
    assert!(md.contains("offset by a draw uniform in +/- 10 deg"), "{md}");
    assert!(md.contains("| 0 | 0.400 | per run |"), "the table names no one run's angle: {md}");
}
