//! `testbed bench transport` and `testbed profile`, as processes over real shared memory.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;

fn testbed() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_testbed"));
    // Every command reads ./config.yaml unless given --config.
    c.current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join(".."));
    c
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

#[test]
fn transport_bench_moves_every_frame_intact_through_both_transports() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("bench");
    for spin in [false, true] {
        let dir = out.join(if spin { "spin" } else { "event" });
        let mut cmd = testbed();
        cmd.args([
            "bench",
            "transport",
            "--sizes-kib",
            "64,1024",
            "--frames",
            "30",
            "--out",
            dir.to_str().unwrap(),
        ]);
        if spin {
            cmd.arg("--spin");
        }
        let o = cmd.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        // The peer checks every frame's contents and order and fails the run otherwise; here:
        // one result per transport and size, each over every measured frame.
        let r = json(&dir.join("transport.json"));
        let rows = r.as_array().unwrap();
        assert_eq!(rows.len(), 4);
        for row in rows {
            assert_eq!(row["frames"], 30, "{row}");
            let (p50, p99, max) = (
                row["p50_us"].as_f64().unwrap(),
                row["p99_us"].as_f64().unwrap(),
                row["max_us"].as_f64().unwrap(),
            );
            assert!(p50 > 0.0 && p50 <= p99 && p99 <= max, "{row}");
        }
        let sizes: Vec<u64> = rows.iter().map(|r| r["size_bytes"].as_u64().unwrap()).collect();
        assert_eq!(sizes, [65536, 65536, 1048576, 1048576]);
        for f in ["transport.csv", "transport.png", "transport.svg"] {
            assert!(dir.join(f).is_file(), "no {f}");
        }
    }
    // An existing output directory is never overwritten.
    let o = testbed()
        .args(["bench", "transport", "--frames", "5", "--out", out.join("spin").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("already exists"));
}

#[test]
fn profile_attaches_to_a_running_pipeline_and_accounts_for_every_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../config.yaml"))
            .unwrap()
            .replacen("stations_m: [0.6, 0.5, 0.4, 0.3, 0.2]", "stations_m: [0.4, 0.3]", 1)
            .replacen("frames_per_station: 20", "frames_per_station: 15", 1)
            .replacen("    supersample: 3 ", "    supersample: 1 ", 1);
    let config = tmp.path().join("config.yaml");
    std::fs::write(&config, text).unwrap();
    let domain = format!("test-profile-{}", std::process::id());
    let cfg = config.to_str().unwrap();

    let o = testbed()
        .args(["--config", cfg, "profile", "--domain", &format!("nobody-{}", std::process::id())])
        .output()
        .unwrap();
    assert!(
        !o.status.success()
            && String::from_utf8_lossy(&o.stderr).contains("no pipeline on domain nobody-"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );

    let run_dir = tmp.path().join("run");
    let mut run = testbed()
        .args([
            "--config",
            cfg,
            "run",
            "--simulate",
            "--out",
            run_dir.to_str().unwrap(),
            "--domain",
            &domain,
            "--time-scale",
            "0.02",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Attach once the estimator publishes.
    let start = std::time::Instant::now();
    let out = tmp.path().join("profile");
    let o = loop {
        let o = testbed()
            .args([
                "--config",
                cfg,
                "profile",
                "--domain",
                &domain,
                "--frames",
                "10",
                "--out",
                out.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        if o.status.success() || !String::from_utf8_lossy(&o.stderr).contains("no pipeline") {
            break o;
        }
        assert!(start.elapsed().as_secs() < 60, "the pipeline never came up");
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(run.wait().unwrap().success());
    let r = json(&out.join("latency.json"));
    let n = r["estimates"].as_u64().unwrap();
    assert!(n >= 10, "{r}");
    assert_eq!(r["dropped_frames"], 0);
    let stages = r["stages"].as_array().unwrap();
    assert_eq!(stages.len(), 8);
    let p50 = |name: &str| {
        stages.iter().find(|s| s["stage"] == name).unwrap()["p50_us"].as_f64().unwrap()
    };
    for s in stages {
        assert_eq!(s["frames"].as_u64().unwrap(), n, "{s}");
    }
    // Every frame's total is at least each of its parts, so the medians are ordered too.
    assert!(
        p50("capture to estimate") >= p50("detect")
            && p50("capture to profiler") >= p50("capture to estimate")
    );
    assert!(p50("detect") > 100.0, "detection in {} us: not a real detector", p50("detect"));
    for f in ["latency.csv", "latency.png", "latency.svg"] {
        assert!(out.join(f).is_file(), "no {f}");
    }
}

#[test]
fn pipeline_bench_reports_every_stage_and_an_efficiency_between_the_bounds() {
    let tmp = tempfile::tempdir().unwrap();
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../config.yaml"))
            .unwrap()
            .replacen("    supersample: 3 ", "    supersample: 1 ", 1);
    let config = tmp.path().join("config.yaml");
    std::fs::write(&config, text).unwrap();
    let out = tmp.path().join("bench");
    let o = testbed()
        .args([
            "--config",
            config.to_str().unwrap(),
            "bench",
            "pipeline",
            "--frames",
            "12",
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = json(&out.join("pipeline.json"));
    assert_eq!(r["frames"], 12);
    assert_eq!(r["stages"].as_array().unwrap().len(), 6);
    assert!(
        ["capture", "detect", "estimate"].contains(&r["slowest_stage"].as_str().unwrap()),
        "{r}"
    );
    // Throughput can never beat the slowest stage beyond timing noise, and three stages in a
    // row would give 1/3. The noise is large here: 12 frames, the slowest stage taken at its
    // median while other tests share the two cores (1.12 was seen under load).
    let eff = r["pipelining_efficiency"].as_f64().unwrap();
    assert!(eff > 0.2 && eff < 1.3, "efficiency {eff}: {r}");
    // The derived config is what ran, and it is a valid config on its own.
    let o = testbed()
        .args(["--config", out.join("config.yaml").to_str().unwrap(), "config", "check"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = testbed()
        .args([
            "--config",
            config.to_str().unwrap(),
            "bench",
            "pipeline",
            "--standoff-m",
            "0.9",
            "--out",
            tmp.path().join("far").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        !o.status.success() && String::from_utf8_lossy(&o.stderr).contains("stations_m"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
