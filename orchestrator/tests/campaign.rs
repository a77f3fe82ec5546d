//! The cases a fault campaign found, each with real processes over real shared memory: a
//! detector paused for seconds mid-station, a run stopped before its first row, a resume that
//! is refused, a bad frame in a replay, domains that are not names, an attached logger whose
//! pipeline ends, the terminal closing (SIGHUP), tools run from another directory, a config
//! another YAML tool wrote. (docs/faults.md lists them with what happens.)

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::time::{Duration, Instant};

mod common;
use common::*;

fn rows(csv: &Path) -> Vec<testbed_estimator::record::RunRow> {
    testbed_analysis::read::read_run_csv(csv).unwrap().rows
}

fn run_args<'a>(config: &'a Path, out: &'a Path, domain: &'a str) -> Vec<&'a str> {
    vec![
        "--config",
        config.to_str().unwrap(),
        "run",
        "--simulate",
        "--out",
        out.to_str().unwrap(),
        "--domain",
        domain,
        "--time-scale",
        "0.01",
    ]
}

/// What the manifest's notes say was taken again, in all.
fn retaken(m: &serde_json::Value) -> u64 {
    m["notes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|n| n.as_str().is_some_and(|s| s.contains("were dropped")))
        .filter_map(|n| n.as_str()?.split(": ").nth(1)?.split(' ').next()?.parse::<u64>().ok())
        .sum()
}

#[test]
fn a_detector_paused_for_seconds_mid_station_leaves_exactly_its_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3]", 12);
    let out = tmp.path().join("run");
    let domain = format!("test-detect-pause-{}", std::process::id());
    let run = spawn_run(&config, &out, &domain);
    wait_for_lines(&out.join("run.csv"), 4);
    // Long enough for capture to finish the station and the frames channel to drop all but
    // its newest frames.
    let detect = daemon_pid("detect", &domain);
    signal(detect, libc::SIGSTOP);
    std::thread::sleep(Duration::from_secs(4));
    signal(detect, libc::SIGCONT);
    let o = run.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m = manifest(&out);
    assert_eq!(m["status"], "ok");
    let all = rows(&out.join("run.csv"));
    for station in [0, 1] {
        assert_eq!(all.iter().filter(|r| r.station == station).count(), 12, "station {station}");
    }
    let seqs: Vec<u64> = all.iter().map(|r| r.frame_seq).collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    // The manifest's count of frames taken again is every gap in the sequence.
    assert_eq!(seqs.last().unwrap() + 1 - 24, retaken(&m), "{m}");
}

#[test]
fn a_run_stopped_before_its_first_row_resumes_from_its_start() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4]", 3);
    let out = tmp.path().join("run");
    let domain = format!("test-early-{}", std::process::id());
    let run = spawn_run(&config, &out, &domain);
    // Stopped while it starts: no row yet.
    let start = Instant::now();
    while !out.join("manifest.json").exists() {
        assert!(start.elapsed() < Duration::from_secs(20));
        std::thread::sleep(Duration::from_millis(5));
    }
    signal(run.id() as i32, libc::SIGINT);
    let o = run.wait_with_output().unwrap();
    assert!(!o.status.success());
    assert_eq!(rows_or_none(&out.join("run.csv")), 0);
    let o = testbed().args(["run", "--resume", out.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(manifest(&out)["status"], "ok");
    assert_eq!(rows(&out.join("run.csv")).len(), 3);
}

/// Rows in a run.csv that may be empty or missing.
fn rows_or_none(csv: &Path) -> usize {
    testbed_analysis::read::read_run_csv(csv).map(|d| d.rows.len()).unwrap_or(0)
}

#[test]
fn a_refused_resume_leaves_the_run_as_it_was_and_a_lost_progress_is_rebuilt() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3]", 4);
    let out = tmp.path().join("run");
    let domain = format!("test-refused-{}", std::process::id());
    let run = spawn_run(&config, &out, &domain);
    // The first station complete, then stopped.
    wait_for_lines(&out.join("run.csv"), 6);
    signal(run.id() as i32, libc::SIGINT);
    assert!(!run.wait_with_output().unwrap().status.success());
    let before = std::fs::read(out.join("manifest.json")).unwrap();
    for bad in ["", "{\"t0_ns\": 1", "[1, 2, 3]"] {
        std::fs::write(out.join("progress.json"), bad).unwrap();
        let o = testbed().args(["run", "--resume", out.to_str().unwrap()]).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("not a run's progress"), "{err}");
        assert_eq!(std::fs::read(out.join("manifest.json")).unwrap(), before, "{bad:?}");
    }
    // Without the file: rebuilt from run.csv, the complete station kept and said so.
    std::fs::remove_file(out.join("progress.json")).unwrap();
    let o = testbed().args(["run", "--resume", out.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m = manifest(&out);
    assert_eq!(m["status"], "ok");
    assert!(m["notes"].to_string().contains("was missing"), "{m}");
    let all = rows(&out.join("run.csv"));
    let station0: Vec<_> = all.iter().filter(|r| r.station == 0).collect();
    assert!(station0.iter().all(|r| r.attempt == 1) && station0.len() == 4, "{m}");
    assert_eq!(testbed_analysis::read::final_attempts(&all).len(), 8);
}

#[test]
fn a_bad_frame_in_a_replay_is_refused_before_the_run_naming_it_and_why() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4]", 3);
    let frames = tmp.path().join("frames");
    let o = testbed()
        .args(run_args(
            &config,
            &tmp.path().join("recorded"),
            &format!("test-rec-{}", std::process::id()),
        ))
        .args(["--record", frames.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let pngs: Vec<_> = {
        let mut p: Vec<_> = std::fs::read_dir(&frames)
            .unwrap()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "png"))
            .collect();
        p.sort();
        p
    };
    let replay = |name: &str| {
        let out = tmp.path().join(name);
        let o = testbed()
            .args(["--config", config.to_str().unwrap(), "run", "--simulate", "--time-scale", "0"])
            .args(["--replay", frames.to_str().unwrap(), "--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(!o.status.success());
        assert!(!out.exists(), "the refused replay created its run directory");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    // A frame whose data is cut short: the stream does not decode.
    let good = std::fs::read(&pngs[2]).unwrap();
    std::fs::write(&pngs[2], &good[..good.len() / 2]).unwrap();
    let err = replay("cut");
    assert!(
        err.contains("refused before the run") && err.contains(&pngs[2].display().to_string()),
        "{err}"
    );
    std::fs::write(&pngs[2], &good).unwrap();
    // A frame of another size.
    let kept = std::fs::read(&pngs[1]).unwrap();
    testbed_pipeline::frames_dir::write_png(&pngs[1], &vec![0u8; 768 * 432], 768, 432).unwrap();
    let err = replay("small");
    assert!(err.contains("768x432") && err.contains("but the camera is 1536x864"), "{err}");
    std::fs::write(&pngs[1], kept).unwrap();
    // A frame missing.
    std::fs::remove_file(&pngs[0]).unwrap();
    let err = replay("missing");
    assert!(
        err.contains("which does not exist") && err.contains(&pngs[0].display().to_string()),
        "{err}"
    );
}

#[test]
fn a_domain_is_a_name_and_its_lock_goes_with_its_owner() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4]", 3);
    let long = "d".repeat(300);
    for bad in ["a/b", "", "my dom", "..", long.as_str()] {
        let out = tmp.path().join("never");
        let o = testbed().args(run_args(&config, &out, bad)).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("ASCII letters, digits"), "{bad:?}: {err}");
        // The value quoted once (clap's), the reason once.
        assert!(err.len() < 400 + bad.len(), "{err}");
        assert!(!out.exists());
    }
    let domain = format!("test-lock-{}", std::process::id());
    let out = tmp.path().join("run");
    let o = testbed().args(run_args(&config, &out, &domain)).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lock = std::env::temp_dir().join(format!("testbed-domain-{domain}.lock"));
    assert!(!lock.exists(), "{} was left behind", lock.display());
}

#[test]
fn an_attached_logger_ends_when_its_pipeline_does_and_says_why() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3]", 4);
    let out = tmp.path().join("run");
    let domain = format!("test-log-end-{}", std::process::id());
    let run = spawn_run(&config, &out, &domain);
    wait_for_lines(&out.join("run.csv"), 2);
    let attached = tmp.path().join("attached.csv");
    let mut logger = KillOnDrop(
        testbed()
            .args(["--config", config.to_str().unwrap(), "log", "--domain", &domain])
            .args(["--out", attached.to_str().unwrap()])
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    assert!(run.wait_with_output().unwrap().status.success());
    let ended = Instant::now();
    let (status, err) = logger.finish();
    assert!(status.success(), "{err}");
    assert!(err.contains("the pipeline ended"), "{err}");
    assert!(ended.elapsed() < Duration::from_secs(15), "{:?}", ended.elapsed());
}

#[test]
fn sighup_ends_a_run_as_sigterm_does() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3]", 30);
    let out = tmp.path().join("run");
    let domain = format!("test-hup-{}", std::process::id());
    let run = spawn_run(&config, &out, &domain);
    wait_for_lines(&out.join("run.csv"), 3);
    signal(run.id() as i32, libc::SIGHUP);
    let o = run.wait_with_output().unwrap();
    assert!(!o.status.success());
    // A handled stop (exit 1 with the run marked failed), not death by the signal (129).
    assert_eq!(o.status.code(), Some(1), "{}", String::from_utf8_lossy(&o.stderr));
    let m = manifest(&out);
    assert_eq!(m["status"], "failed", "{m}");
    wait_until_daemons_gone(&domain);
}

#[test]
fn analyze_and_compare_read_the_runs_own_config_from_any_directory() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3]", 12);
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    for (dir, seed) in [(&a, "1"), (&b, "2")] {
        let o = testbed()
            .args(["--config", config.to_str().unwrap(), "run", "--simulate", "--direct"])
            .args(["--in-process", "--seed", seed, "--out", dir.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let elsewhere = tempfile::tempdir().unwrap();
    let in_elsewhere =
        |args: &[&str]| testbed().current_dir(elsewhere.path()).args(args).output().unwrap();
    let o = in_elsewhere(&[
        "analyze",
        a.to_str().unwrap(),
        "--out",
        tmp.path().join("an").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = in_elsewhere(&[
        "compare",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--out",
        tmp.path().join("cmp").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(tmp.path().join("cmp").join("compare.md").is_file());
    let o = in_elsewhere(&["export", "--tum", a.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// A valid config another YAML tool wrote (block sequences, no comments): the calibration's
/// edit takes it, and one it could not take would be refused before the sweep.
#[test]
fn calibrate_rig_writes_into_a_config_another_yaml_tool_wrote() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4]", 2);
    let loaded = testbed_config::Config::load(&config).unwrap();
    let block = serde_yaml_ng::to_string(&loaded).unwrap();
    assert!(block.contains("rail_axis:\n") && !block.contains('#'), "not block style");
    std::fs::write(&config, &block).unwrap();
    let cal = tmp.path().join("cal");
    let o = testbed()
        .args(["--config", config.to_str().unwrap(), "calibrate", "rig", "--simulate", "--write"])
        .args(["--out", cal.to_str().unwrap(), "--stations-m", "0.5,0.3", "--frames", "1"])
        .args(["--turntable-deg", "0,90,180,270"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let written = testbed_config::Config::load(&config).unwrap();
    assert!(written.stage.geometry.calibrated.is_some());
    // A valid file the edit cannot take (no `turntable_error_deg` line: it defaults): refused
    // before the sweep, at once, and nothing calibrated.
    let mut lines: Vec<&str> = block.lines().collect();
    let at = lines.iter().position(|l| l.trim_start() == "turntable_error_deg:").unwrap();
    let indent = lines[at].len() - lines[at].trim_start().len();
    let items = lines[at + 1..]
        .iter()
        .take_while(|l| {
            l.trim_start().starts_with("- ") && l.len() - l.trim_start().len() >= indent
        })
        .count();
    lines.drain(at..at + 1 + items);
    let old = tmp.path().join("old.yaml");
    std::fs::write(&old, lines.join("\n") + "\n").unwrap();
    testbed_config::Config::load(&old).unwrap();
    let cal = tmp.path().join("cal-old");
    let started = Instant::now();
    let o = testbed()
        .args(["--config", old.to_str().unwrap(), "calibrate", "rig", "--simulate", "--write"])
        .args(["--out", cal.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("refused before the sweep"), "{err}");
    assert!(err.contains("turntable_error_deg"), "{err}");
    assert!(started.elapsed() < Duration::from_secs(10) && !cal.exists());
}
