//! What the process-level tests share: a short config, finding daemons by their command line,
//! waiting for a CSV to grow, children that die with a failed test, signals.

#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;

/// The shipped config's text with the simulated rig built exactly as it believes itself
/// (`simulator.as_built: null`): for tests of the estimator and the detectors, not of the
/// rig's geometry, whose error would otherwise sit in every truth.
pub fn perfect_rig(text: &str) -> String {
    let start = text.find("\n  as_built:").expect("the shipped config has simulator.as_built") + 1;
    let end = text[start..].find("\n\n").map_or(text.len(), |e| start + e + 1);
    format!("{}  as_built: null\n{}", &text[..start], &text[end..])
}

pub fn short_config(dir: &Path, stations: &str, frames: u32) -> std::path::PathBuf {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../config.yaml"))
            .unwrap();
    // A perfect rig: these tests are of the plumbing, their error bounds of the estimator.
    let text = perfect_rig(&text)
        .replacen("stations_m: [0.6, 0.5, 0.4, 0.3, 0.2]", &format!("stations_m: {stations}"), 1)
        .replacen("frames_per_station: 20", &format!("frames_per_station: {frames}"), 1)
        .replacen("steady_state_after: 10 ", "steady_state_after: 2 ", 1)
        // One ray per pixel: these tests are of the plumbing, and several pipelines share the
        // two cores while they run.
        .replacen("    supersample: 3 ", "    supersample: 1 ", 1)
        // A quarter of the texels: the relief and its shadow maps are baked at each run's
        // start (and each restart), a second of two cores at the shipped 2048.
        .replacen("    texture_px: 2048 ", "    texture_px: 1024 ", 1)
        // The repeated corner error was measured at the shipped supersampling; one ray per
        // pixel places corners worse, so these frames count as independent at sigma_pixel.
        .replacen("repeat_noise: { enabled: true,", "repeat_noise: { enabled: false,", 1);
    assert!(text.contains("    supersample: 1 "), "the shipped config changed shape");
    assert!(text.contains("    texture_px: 1024 "), "the shipped config changed shape");
    assert!(text.contains("repeat_noise: { enabled: false,"), "the shipped config changed shape");
    let path = dir.join("config.yaml");
    std::fs::write(&path, text).unwrap();
    path
}

pub fn pids_of(pattern: &str) -> Vec<i32> {
    std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<i32>().ok())
        .filter(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline"))
                .map(|c| String::from_utf8_lossy(&c).replace('\0', " ").contains(pattern))
                .unwrap_or(false)
        })
        .collect()
}

/// Wait (up to two minutes) until a CSV being written has `n` lines, header included. A stall
/// fails with what the run beside the CSV said: its manifest and its logs' last lines.
pub fn wait_for_lines(csv: &Path, n: usize) {
    let start = std::time::Instant::now();
    loop {
        let have = lines(csv);
        if have >= n {
            return;
        }
        if start.elapsed().as_secs() >= 120 {
            let dir = csv.parent().unwrap();
            panic!("{} never reached {n} lines (has {have})\n{}", csv.display(), run_story(dir));
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// Lines in a CSV being written (0 before it exists).
pub fn lines(csv: &Path) -> usize {
    std::fs::read_to_string(csv).map(|t| t.lines().count()).unwrap_or(0)
}

/// A run directory's manifest and the last lines of each of its logs, for a failed test.
pub fn run_story(dir: &Path) -> String {
    let mut story = format!(
        "manifest: {}\n",
        std::fs::read_to_string(dir.join("manifest.json")).unwrap_or_default()
    );
    let mut logs: Vec<_> = std::fs::read_dir(dir.join("logs"))
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    logs.sort();
    for log in logs {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        let tail = lines[lines.len().saturating_sub(15)..].join("\n");
        story += &format!("--- {} ---\n{tail}\n", log.display());
    }
    story
}

/// A child that cannot outlive a failed test (it would hold the test's output open).
pub struct KillOnDrop(pub std::process::Child);

impl KillOnDrop {
    /// Wait for the child to exit by itself: its status and stderr.
    pub fn finish(&mut self) -> (std::process::ExitStatus, String) {
        use std::io::Read;
        let mut err = String::new();
        if let Some(mut e) = self.0.stderr.take() {
            e.read_to_string(&mut err).unwrap();
        }
        (self.0.wait().unwrap(), err)
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

pub fn spawn_run(config: &Path, out: &Path, domain: &str) -> std::process::Child {
    testbed()
        .args([
            "--config",
            config.to_str().unwrap(),
            "run",
            "--simulate",
            "--out",
            out.to_str().unwrap(),
            "--domain",
            domain,
            "--time-scale",
            "0.02",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

/// Send `sig` to `pid` (a child of the test, or its process group when negative).
pub fn signal(pid: i32, sig: i32) {
    // SAFETY: kill(2) on a process the test started; at worst it is already gone.
    unsafe { libc::kill(pid, sig) };
}

/// The pid of the daemon `name` of `domain`, waiting for it to start.
pub fn daemon_pid(name: &str, domain: &str) -> i32 {
    let start = std::time::Instant::now();
    loop {
        if let Some(pid) = pids_of(&format!("daemon {name} --domain {domain}")).first() {
            return *pid;
        }
        assert!(start.elapsed().as_secs() < 60, "no {name} daemon on {domain}");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// Wait (up to ten seconds) until no daemon of `domain` runs: they go with a killed
/// supervisor (the kernel's parent-death signal).
pub fn wait_until_daemons_gone(domain: &str) {
    let start = std::time::Instant::now();
    while !pids_of(&format!("--domain {domain}")).is_empty() {
        assert!(
            start.elapsed().as_secs() < 10,
            "daemons outlived their supervisor: {:?}",
            pids_of(&format!("--domain {domain}"))
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}

pub fn manifest(run: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(run.join("manifest.json")).unwrap()).unwrap()
}

/// The testbed binary as a person starts it from a terminal: SIGINT and SIGTERM at their
/// default action. A test run started in the background by a script inherits them ignored,
/// and an ignored SIGINT stays ignored until iceoryx2 installs its handler, so a test that
/// stops a run early would test the script, not the run.
pub fn testbed() -> Command {
    use std::os::unix::process::CommandExt;
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_testbed"));
    // SAFETY: signal(2) is async-signal-safe, as the code between fork and exec must be.
    unsafe {
        cmd.pre_exec(|| {
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            libc::signal(libc::SIGTERM, libc::SIG_DFL);
            Ok(())
        });
    }
    cmd
}
