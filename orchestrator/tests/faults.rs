//! Faults a sweep must survive or refuse cleanly, with real processes over real shared memory:
//! pauses of each daemon and of the whole group, an attached logger that stops draining, a
//! second owner of a domain, a domain its dead owner left, a pipeline whose shared memory
//! cannot fit, a service segment a killed creator left empty, a tool attached to no
//! pipeline, a damaged natural map; each daemon killed and
//! restarted, the supervisor killed and the run resumed, a full disk.

// A test states what it expects with unwrap and expect: a failure is the report.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::time::Duration;

mod common;
use common::*;

fn rows(csv: &Path) -> Vec<testbed_estimator::record::RunRow> {
    testbed_analysis::read::read_run_csv(csv).unwrap().rows
}

#[test]
fn sigstop_and_sigcont_of_each_daemon_and_of_the_whole_group_lose_no_row() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3]", 60);
    let out = tmp.path().join("run");
    let domain = format!("test-pause-{}", std::process::id());
    // Its own process group, as a shell job is: Ctrl-Z stops the whole group.
    let run = testbed()
        .args(["--config", config.to_str().unwrap(), "run", "--simulate"])
        .args(["--out", out.to_str().unwrap(), "--domain", &domain, "--time-scale", "0.02"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .process_group(0)
        .spawn()
        .unwrap();
    let group = run.id() as i32;
    wait_for_lines(&out.join("run.csv"), 4);
    let pause = Duration::from_millis(600);
    for name in ["stage", "estimate", "detect", "capture", "logger"] {
        let pid = daemon_pid(name, &domain);
        signal(pid, libc::SIGSTOP);
        std::thread::sleep(pause);
        signal(pid, libc::SIGCONT);
    }
    signal(-group, libc::SIGSTOP);
    std::thread::sleep(pause);
    signal(-group, libc::SIGCONT);
    let o = run.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m = manifest(&out);
    assert_eq!(m["status"], "ok");
    // Every station has its 40 rows, no frame twice. Frames the paused detector dropped (the
    // frames channel keeps the newest) were never estimated: they were taken again, and the
    // manifest says how many, which accounts for every gap in the sequence.
    let all = rows(&out.join("run.csv"));
    for station in [0, 1] {
        assert_eq!(all.iter().filter(|r| r.station == station).count(), 60, "{m}");
    }
    let seqs: Vec<u64> = all.iter().map(|r| r.frame_seq).collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    let retaken: u64 = m["notes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|n| n.as_str()?.split(": ").nth(1)?.split(' ').next()?.parse::<u64>().ok())
        .sum();
    assert_eq!(seqs.last().unwrap() + 1 - 120, retaken, "{m}");
}

#[test]
fn an_attached_logger_that_stops_draining_never_holds_the_sweep_and_counts_what_it_lost() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.3]", 30);
    // A small observer buffer, so the stopped logger overflows it within the sweep.
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(&config, text.replacen("estimate_buffers: 64", "estimate_buffers: 4", 1))
        .unwrap();
    let out = tmp.path().join("run");
    let domain = format!("test-observer-{}", std::process::id());
    let run = spawn_run(&config, &out, &domain);
    wait_for_lines(&out.join("run.csv"), 3);
    let attached = tmp.path().join("attached.csv");
    let logger = KillOnDrop(
        testbed()
            .args(["--config", config.to_str().unwrap(), "log", "--domain", &domain])
            .args(["--out", attached.to_str().unwrap()])
            .spawn()
            .unwrap(),
    );
    wait_for_lines(&attached, 2);
    signal(logger.0.id() as i32, libc::SIGSTOP);
    let o = run.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    signal(logger.0.id() as i32, libc::SIGCONT);
    std::thread::sleep(Duration::from_millis(300));
    signal(logger.0.id() as i32, libc::SIGTERM);
    let mut logger = logger;
    assert!(logger.0.wait().unwrap().success());
    // The run's own record is complete; the observer has gaps, written down, that with its
    // rows account for every estimate from its first row on.
    let all = rows(&out.join("run.csv"));
    assert_eq!(all.len(), 60);
    let seen = rows(&attached);
    let gaps = std::fs::read_to_string(tmp.path().join("attached.csv.gaps.csv")).unwrap();
    let missing: u64 =
        gaps.lines().skip(1).map(|l| l.split(',').nth(1).unwrap().parse::<u64>().unwrap()).sum();
    assert!(missing > 0, "the stopped observer lost nothing: {gaps}");
    let (first, last) = (seen.first().unwrap().frame_seq, seen.last().unwrap().frame_seq);
    let span = all.iter().filter(|r| (first..=last).contains(&r.frame_seq)).count() as u64;
    assert_eq!(seen.len() as u64 + missing, span, "{gaps}");
    // The pipeline did not wait for it: no estimate took long in transport.
    for r in &all {
        let s = r.stamps();
        let queued = s.t_estimate_in_ns.saturating_sub(s.t_detect_out_ns);
        assert!(queued < 2_000_000_000, "frame {} queued {} ms", r.frame_seq, queued / 1_000_000);
    }
}

#[test]
fn a_second_owner_of_a_live_domain_is_refused_and_a_dead_owners_domain_is_reused() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4]", 3);
    let cfg = config.to_str().unwrap();
    let domain = format!("test-owner-{}", std::process::id());
    let mut up = KillOnDrop(
        testbed()
            .args(["--config", cfg, "up", "--domain", &domain, "--time-scale", "0.01"])
            .args(["--logs", tmp.path().join("up").to_str().unwrap()])
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    daemon_pid("capture", &domain);
    let second = tmp.path().join("second");
    let o = testbed()
        .args(["--config", cfg, "run", "--simulate", "--domain", &domain])
        .args(["--out", second.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains(&format!("domain {domain} is in use")), "{err}");
    assert!(err.contains(&format!("pid {}", up.0.id())), "{err}");
    assert!(!second.exists(), "the refused run created its directory");
    let o = testbed()
        .args(["--config", cfg, "up", "--domain", &domain])
        .args(["--logs", tmp.path().join("up2").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("is in use"));
    // The owner dies without cleaning up; its daemons follow; the domain is free again.
    up.0.kill().unwrap();
    up.0.wait().unwrap();
    wait_until_daemons_gone(&domain);
    let third = tmp.path().join("third");
    let o = testbed()
        .args(["--config", cfg, "run", "--simulate", "--domain", &domain, "--time-scale", "0.01"])
        .args(["--out", third.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(rows(&third.join("run.csv")).len(), 3);
}

#[test]
fn a_service_segment_a_killed_creator_left_empty_is_removed_and_the_run_goes_on() {
    use std::os::unix::fs::PermissionsExt;
    // What a process SIGKILLed between creating a service's dynamic config and sizing it
    // leaves: empty, write-only, named as iceoryx2 names it. iceoryx2 0.10 waits forever to
    // open one in the dead-node cleanup of every node created after it.
    let segment = Path::new("/dev/shm")
        .join(format!("iox2_testbed_unfinished_{}.dynamic", std::process::id()));
    std::fs::write(&segment, b"").unwrap();
    let f = std::fs::File::options().write(true).open(&segment).unwrap();
    f.set_modified(std::time::SystemTime::now() - Duration::from_secs(3600)).unwrap();
    std::fs::set_permissions(&segment, std::fs::Permissions::from_mode(0o200)).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4]", 3);
    let out = tmp.path().join("run");
    let o = testbed()
        .args(["--config", config.to_str().unwrap(), "run", "--simulate", "--time-scale", "0.01"])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Removed by this run's first node, or by a node another test created meanwhile: gone
    // either way, and the run lost no row.
    assert!(!segment.exists(), "{} is still there", segment.display());
    assert_eq!(rows(&out.join("run.csv")).len(), 3);
}

#[test]
fn a_pipeline_that_cannot_fit_in_shared_memory_is_refused_before_it_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4]", 3);
    let text = std::fs::read_to_string(&config).unwrap();
    let huge = text
        .replacen("width_px: 1536", "width_px: 16384", 1)
        .replacen("height_px: 864", "height_px: 16384", 1)
        // The same 66 deg field of view at the new width.
        .replacen("fx_px: 1182.61", "fx_px: 12614.5", 1)
        .replacen("fy_px: 1182.61", "fy_px: 12614.5", 1)
        .replacen("cx_px: 767.5 ", "cx_px: 8191.5 ", 1)
        .replacen("cy_px: 431.5", "cy_px: 8191.5", 1)
        .replacen("frame_buffers: 4", "frame_buffers: 64", 1);
    std::fs::write(&config, huge).unwrap();
    // Valid as a file (config check passes) ...
    let o = testbed().args(["--config", config.to_str().unwrap(), "config", "check"]).output();
    let o = o.unwrap();
    if !o.status.success() {
        // The camera block changed shape: say so rather than test nothing.
        panic!("the edited config is invalid: {}", String::from_utf8_lossy(&o.stderr));
    }
    // ... but the run would need over 100 GiB of /dev/shm.
    let out = tmp.path().join("run");
    let o = testbed()
        .args(["--config", config.to_str().unwrap(), "run", "--simulate"])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("the frames service needs"), "{err}");
    assert!(!out.exists(), "a refused run created its directory");
}

#[test]
fn tools_attached_to_no_pipeline_say_so_within_seconds() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4]", 3);
    let domain = format!("nobody-{}", std::process::id());
    let start = std::time::Instant::now();
    for tool in ["log", "record"] {
        let o = testbed()
            .args(["--config", config.to_str().unwrap(), tool, "--domain", &domain])
            .args(["--out", tmp.path().join(tool).to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(&format!("no pipeline on domain {domain}")),
            "{err}"
        );
    }
    assert!(start.elapsed() < Duration::from_secs(20));
}

#[test]
fn a_damaged_natural_map_is_refused_before_anything_starts() {
    use testbed_scene::natural_map::{NaturalLandmark, NaturalMap, Provenance};
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4]", 3);
    let c = testbed_config::Config::load(&config).unwrap();
    let map = NaturalMap {
        provenance: Provenance {
            run: "r".into(),
            frames: "r/frames".into(),
            config_yaml: String::new(),
            built: String::new(),
            testbed_version: String::new(),
            frames_used: 1,
            frames_skipped: 0,
            semi_axes_m: c.body.semi_axes_m,
            surface_seed: Some(c.simulator.render.surface_seed),
        },
        landmarks: (0..20)
            .map(|i| NaturalLandmark {
                position: [c.body.semi_axes_m[0], 0.0, i as f64 * 1e-3],
                normal: [1.0, 0.0, 0.0],
                descriptor: [i as u8; 32],
                observations: 4,
                stations: 2,
                scatter_m: 1e-4,
                truth_error_m: f64::NAN,
                triangulated: false,
                surface_offset_m: 0.0,
                survey_light: None,
                patches: Vec::new(),
            })
            .collect(),
    };
    let path = tmp.path().join("map.bin");
    map.write(&path).unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    let k = bytes.len() / 2;
    bytes[k..k + 4].iter_mut().for_each(|b| *b ^= 0xa5);
    std::fs::write(&path, bytes).unwrap();
    let out = tmp.path().join("run");
    let o = testbed()
        .args(["--config", config.to_str().unwrap(), "run", "--simulate", "--mode", "natural"])
        .args(["--map", path.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("checksum"), "{err}");
    assert!(!out.exists());
}

/// Per station, over the second half of its final attempt's rows: the mean position error and
/// the mean reported 1-sigma (root of the position covariance's trace), m.
fn station_errors(run: &Path) -> Vec<(f64, f64)> {
    let last = testbed_analysis::read::final_attempts(&rows(&run.join("run.csv")));
    let mut stations: Vec<u32> = last.iter().map(|r| r.station).collect();
    stations.dedup();
    stations
        .into_iter()
        .map(|s| {
            let at: Vec<_> = last.iter().filter(|r| r.station == s).collect();
            let half = &at[at.len() / 2..];
            let n = half.len() as f64;
            let err = half.iter().map(|r| (r.estimate().p - r.truth().p).norm()).sum::<f64>() / n;
            let sigma = half.iter().map(|r| r.cov_position().trace().sqrt()).sum::<f64>() / n;
            (err, sigma)
        })
        .collect()
}

/// A faulted run's errors per station are those of a clean run of the same config and seed,
/// within three of the clean run's reported sigmas.
fn assert_within_noise(faulted: &Path, clean: &Path) {
    let (f, c) = (station_errors(faulted), station_errors(clean));
    assert_eq!(f.len(), c.len());
    for (k, ((fe, _), (ce, cs))) in f.iter().zip(&c).enumerate() {
        assert!(
            (fe - ce).abs() < 3.0 * cs,
            "station {k}: {:.3} mm after the faults, {:.3} mm clean (1-sigma {:.3} mm)",
            fe * 1e3,
            ce * 1e3,
            cs * 1e3
        );
    }
}

/// The sweep the restart and resume tests fault (3 stations of 30 frames), run once without
/// faults, shared by both (the first to ask runs it while the other waits).
fn clean_reference() -> &'static Path {
    static CLEAN: std::sync::OnceLock<std::path::PathBuf> = std::sync::OnceLock::new();
    CLEAN.get_or_init(|| {
        let dir =
            Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("faults-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let config = short_config(&dir, "[0.4, 0.35, 0.3]", 30);
        let out = dir.join("clean");
        let domain = format!("test-clean-{}", std::process::id());
        let o = spawn_run(&config, &out, &domain).wait_with_output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    })
}

fn with_restarts(config: &Path, n: u32) {
    let text = std::fs::read_to_string(config).unwrap();
    let text = text.replacen("max_restarts: 2 ", &format!("max_restarts: {n} "), 1);
    assert!(text.contains(&format!("max_restarts: {n} ")), "the shipped config changed shape");
    std::fs::write(config, text).unwrap();
}

fn wait_for_file(path: &Path) {
    let start = std::time::Instant::now();
    while !path.exists() {
        assert!(start.elapsed().as_secs() < 60, "{} never appeared", path.display());
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn notes(m: &serde_json::Value) -> String {
    m["notes"].as_array().unwrap().iter().filter_map(|n| n.as_str()).collect::<Vec<_>>().join("\n")
}

#[test]
fn each_daemon_killed_mid_station_is_restarted_and_its_station_redone() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.35, 0.3]", 30);
    with_restarts(&config, 5);
    let out = tmp.path().join("run");
    let domain = format!("test-restart-{}", std::process::id());
    // Killed with a failed test: it would go on running beside the next tests.
    let mut run = KillOnDrop(spawn_run(&config, &out, &domain));
    let csv = out.join("run.csv");
    wait_for_lines(&csv, 4);
    let names = ["detect", "estimate", "capture", "stage", "logger"];
    for name in names {
        signal(daemon_pid(name, &domain), libc::SIGKILL);
        wait_for_file(&out.join(format!("logs/{name}.2.log")));
        // Rows flow again before the next fault.
        wait_for_lines(&csv, lines(&csv) + 3);
    }
    let (status, stderr) = run.finish();
    assert!(status.success(), "{stderr}");
    let m = manifest(&out);
    assert_eq!(m["status"], "ok", "{m}");
    let said = notes(&m);
    for name in names {
        let restarted = format!("the {name} daemon died (signal: 9 (SIGKILL)); restarted");
        assert!(said.contains(&restarted), "{name}: {said}");
        // Both logs are kept.
        assert!(out.join(format!("logs/{name}.log")).is_file());
    }
    // No frame twice; every station's final attempt has all its rows; earlier attempts' rows
    // stay, marked.
    let all = rows(&csv);
    let mut seqs: Vec<u64> = all.iter().map(|r| r.frame_seq).collect();
    seqs.sort_unstable();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "a frame is in run.csv twice");
    let last = testbed_analysis::read::final_attempts(&all);
    for station in 0..3 {
        assert_eq!(last.iter().filter(|r| r.station == station).count(), 30, "station {station}");
    }
    assert!(all.iter().any(|r| r.attempt >= 2) && all.len() > last.len());
    assert_within_noise(&out, clean_reference());
}

#[test]
fn a_killed_supervisor_is_resumed_from_its_first_incomplete_station() {
    let tmp = tempfile::tempdir().unwrap();
    let config = short_config(tmp.path(), "[0.4, 0.35, 0.3]", 30);
    let out = tmp.path().join("run");
    let domain = format!("test-resume-{}", std::process::id());
    let mut run = spawn_run(&config, &out, &domain);
    let csv = out.join("run.csv");
    // Into the second station, then SIGKILL: the supervisor runs no code of its own.
    wait_for_lines(&csv, 1 + 30 + 5);
    run.kill().unwrap();
    run.wait().unwrap();
    wait_until_daemons_gone(&domain);
    let before = rows(&csv).len();
    // No --config: a resumed run reads its own copy, and the original command's options.
    let resume = || {
        testbed()
            .args(["run", "--resume", out.to_str().unwrap()])
            .current_dir(tmp.path())
            .output()
            .unwrap()
    };
    let o = resume();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m = manifest(&out);
    assert_eq!(m["status"], "ok", "{m}");
    assert_eq!(m["previous"].as_array().unwrap().len(), 1, "{m}");
    assert_eq!(m["previous"][0]["status"], "aborted", "{m}");
    assert!(notes(&m).contains("station 1 attempt 1: its supervisor died during it"), "{m}");
    // Station 0 was not redone; station 1's interrupted rows stay under attempt 1, and its
    // redo was appended after them; nothing twice.
    let all = rows(&csv);
    assert!(all.len() > before);
    assert!(all.iter().filter(|r| r.station == 0).all(|r| r.attempt == 1));
    assert!(all.iter().any(|r| r.station == 1 && r.attempt == 1));
    let seqs: Vec<u64> = all.iter().map(|r| r.frame_seq).collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    let last = testbed_analysis::read::final_attempts(&all);
    for station in 0..3 {
        assert_eq!(last.iter().filter(|r| r.station == station).count(), 30, "station {station}");
    }
    // A finished run is not resumed again.
    let o = resume();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("nothing to resume"));
    assert_within_noise(&out, clean_reference());
}

/// A small tmpfs, unmounted when dropped.
struct SmallDisk(std::path::PathBuf);

impl SmallDisk {
    fn mount(path: &Path, size: &str) -> Option<SmallDisk> {
        std::fs::create_dir_all(path).unwrap();
        let ok = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(path)
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| SmallDisk(path.to_owned()))
    }

    fn grow(&self, size: &str) {
        let s = std::process::Command::new("mount")
            .args(["-o", &format!("remount,size={size}")])
            .arg(&self.0)
            .status()
            .unwrap();
        assert!(s.success());
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

#[test]
fn a_full_disk_fails_the_run_cleanly_and_it_resumes_once_there_is_room() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(disk) = SmallDisk::mount(&tmp.path().join("disk"), "96k") else {
        eprintln!("skipped: mounting a small tmpfs needs root (CI runs as root)");
        return;
    };
    let config = short_config(tmp.path(), "[0.4, 0.3]", 40);
    let out = disk.0.join("run");
    let domain = format!("test-disk-{}", std::process::id());
    let o = spawn_run(&config, &out, &domain).wait_with_output().unwrap();
    assert!(!o.status.success(), "the run fit in 96 KiB");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("No space left on device") || e.contains("is full"), "{e}");
    // What was written is intact: rows (a last one cut off is skipped), none twice.
    let before = rows(&out.join("run.csv"));
    assert!(!before.is_empty());
    disk.grow("16m");
    let o = testbed().args(["run", "--resume", out.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let all = rows(&out.join("run.csv"));
    let seqs: Vec<u64> = all.iter().map(|r| r.frame_seq).collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    let last = testbed_analysis::read::final_attempts(&all);
    for station in 0..2 {
        assert_eq!(last.iter().filter(|r| r.station == station).count(), 40, "station {station}");
    }
    let m = manifest(&out);
    assert_eq!(m["status"], "ok");
    // The resume says the run failed during the station it redid, not that its supervisor
    // died.
    let notes = m["notes"].to_string();
    assert!(
        notes.contains("the run failed during it") && !notes.contains("supervisor died"),
        "{m}"
    );
}
