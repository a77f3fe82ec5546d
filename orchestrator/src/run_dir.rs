//! A run directory: created fresh (an existing one is never overwritten), holding a verbatim
//! copy of the config used and a manifest of what ran. A run that did not finish can be
//! reopened once its writer is gone (`run --resume`): the manifest then keeps every
//! invocation.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

pub struct RunDir {
    pub path: PathBuf,
    manifest: Manifest,
}

#[derive(Serialize, Deserialize)]
struct Manifest {
    testbed_version: String,
    git_revision: String,
    command: Vec<String>,
    /// Where the command ran (its relative paths are relative to this); absent in manifests
    /// written before it was recorded.
    #[serde(default)]
    cwd: Option<PathBuf>,
    config: String,
    /// The rig calibration the truth's geometry comes from (`stage.geometry.calibrated`);
    /// null: the geometry was measured by hand.
    #[serde(default)]
    geometry_calibration: Option<testbed_config::RigCalibration>,
    /// The process that writes this run: while `status` is `running`, a run whose writer is
    /// gone was aborted (see [`mark_if_aborted`]).
    pid: u32,
    started: String,
    ended: Option<String>,
    /// `running` until finished; then `ok` or `failed` (or `aborted`, set by the next command
    /// that finds the writer dead).
    status: String,
    failures: Vec<String>,
    /// What happened that a reader of the results should know, without failing the run.
    notes: Vec<String>,
    /// The earlier invocations of a resumed run, oldest first (the fields above are the
    /// latest one's; notes accumulate).
    #[serde(default)]
    previous: Vec<Invocation>,
    /// CPU seconds (user and system) each daemon of the latest invocation used, read at the
    /// end of its sweep (a restarted daemon's since its restart).
    #[serde(default)]
    cpu_s: BTreeMap<String, f64>,
}

#[derive(Serialize, Deserialize)]
struct Invocation {
    testbed_version: String,
    git_revision: String,
    command: Vec<String>,
    cwd: Option<PathBuf>,
    pid: u32,
    started: String,
    ended: Option<String>,
    status: String,
    failures: Vec<String>,
    #[serde(default)]
    cpu_s: BTreeMap<String, f64>,
}

/// What the original invocation of a run was: its command line and where it ran.
pub struct Origin {
    pub command: Vec<String>,
    pub cwd: Option<PathBuf>,
}

fn now() -> String {
    humantime::format_rfc3339_seconds(SystemTime::now()).to_string()
}

fn git_revision() -> String {
    let out = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match out(&["rev-parse", "HEAD"]) {
        Some(rev) => {
            let dirty = out(&["status", "--porcelain", "--untracked-files=no"])
                .is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{rev}-dirty")
            } else {
                rev
            }
        }
        None => "unknown".into(),
    }
}

impl RunDir {
    /// Create `path` (its parent may exist; `path` itself must not) and copy the config in.
    pub fn create(path: &Path, config_path: &Path) -> Result<Self> {
        if path.exists() {
            bail!(
                "{}: already exists; a run directory is never overwritten (choose another --out)",
                path.display()
            );
        }
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent)
                .with_context(|| format!("creating {}", parent.display()))?;
        }
        // create_dir (not _all) fails if another process created it meanwhile.
        std::fs::create_dir(path).with_context(|| format!("creating {}", path.display()))?;
        std::fs::copy(config_path, path.join("config.yaml")).with_context(|| {
            format!("copying {} into {}", config_path.display(), path.display())
        })?;
        let dir = RunDir {
            path: path.to_owned(),
            manifest: Manifest {
                testbed_version: env!("CARGO_PKG_VERSION").into(),
                git_revision: git_revision(),
                command: std::env::args().collect(),
                cwd: std::env::current_dir().ok(),
                config: config_path.display().to_string(),
                geometry_calibration: testbed_config::Config::load(config_path)
                    .ok()
                    .and_then(|c| c.stage.geometry.calibrated),
                pid: std::process::id(),
                started: now(),
                ended: None,
                status: "running".into(),
                failures: vec![],
                notes: vec![],
                previous: vec![],
                cpu_s: BTreeMap::new(),
            },
        };
        dir.write_manifest()?;
        Ok(dir)
    }

    /// The manifest of the run in `path`, read and checked.
    fn read_manifest(path: &Path) -> Result<Manifest> {
        let p = path.join("manifest.json");
        let text = std::fs::read_to_string(&p).with_context(|| {
            format!("{}: no manifest.json; not a run directory", path.display())
        })?;
        serde_json::from_str(&text)
            .with_context(|| format!("{}: not a run's manifest", p.display()))
    }

    /// The first invocation of the run in `path` (for `--resume`: the options to go on with).
    pub fn origin(path: &Path) -> Result<Origin> {
        let m = RunDir::read_manifest(path)?;
        Ok(match m.previous.into_iter().next() {
            Some(first) => Origin { command: first.command, cwd: first.cwd },
            None => Origin { command: m.command, cwd: m.cwd },
        })
    }

    /// Whether the run in `path` can be resumed, read only: a refused resume must leave the
    /// run's record as it was (only a supervisor writes a run's status). A run whose writer is
    /// gone (marked `aborted` first if it still said `running`) or that failed can be; one
    /// that finished `ok`, or whose writer still runs, cannot.
    pub fn check_resumable(path: &Path) -> Result<()> {
        if let Some(warning) = mark_if_aborted(path)? {
            eprintln!("warning: {warning}");
        }
        let m = RunDir::read_manifest(path)?;
        match m.status.as_str() {
            "ok" => bail!("{}: the run finished (status ok): nothing to resume", path.display()),
            "running" => {
                bail!("{}: the run is still running (pid {}): stop it first", path.display(), m.pid)
            }
            _ => Ok(()),
        }
    }

    /// Why the last invocation of the run in `path` ended, when it failed by itself (not
    /// killed): its last failure.
    pub fn failed_because(path: &Path) -> Option<String> {
        let m = RunDir::read_manifest(path).ok()?;
        (m.status == "failed").then(|| m.failures.last().cloned()).flatten()
    }

    /// The run in `path` taken over by this process to resume it (`check_resumable` first).
    pub fn reopen(path: &Path) -> Result<Self> {
        RunDir::check_resumable(path)?;
        let mut m = RunDir::read_manifest(path)?;
        m.previous.push(Invocation {
            testbed_version: std::mem::take(&mut m.testbed_version),
            git_revision: std::mem::take(&mut m.git_revision),
            command: std::mem::take(&mut m.command),
            cwd: m.cwd.take(),
            pid: m.pid,
            started: std::mem::take(&mut m.started),
            ended: m.ended.take(),
            status: std::mem::take(&mut m.status),
            failures: std::mem::take(&mut m.failures),
            cpu_s: std::mem::take(&mut m.cpu_s),
        });
        m.testbed_version = env!("CARGO_PKG_VERSION").into();
        m.git_revision = git_revision();
        m.command = std::env::args().collect();
        m.cwd = std::env::current_dir().ok();
        m.pid = std::process::id();
        m.started = now();
        m.status = "running".into();
        let dir = RunDir { path: path.to_owned(), manifest: m };
        dir.write_manifest()?;
        Ok(dir)
    }

    pub fn note(&mut self, what: impl Into<String>) {
        self.manifest.notes.push(what.into());
    }

    pub fn record_cpu(&mut self, seconds: &[(&str, f64)]) {
        self.manifest.cpu_s = seconds.iter().map(|(n, s)| (n.to_string(), *s)).collect();
    }

    pub fn fail(&mut self, what: impl Into<String>) {
        self.manifest.failures.push(what.into());
    }

    /// Record the end; the status is `failed` if anything failed.
    pub fn finish(&mut self) -> Result<()> {
        self.manifest.ended = Some(now());
        self.manifest.status =
            if self.manifest.failures.is_empty() { "ok" } else { "failed" }.into();
        self.write_manifest()
    }

    fn write_manifest(&self) -> Result<()> {
        let p = self.path.join("manifest.json");
        std::fs::write(&p, serde_json::to_string_pretty(&self.manifest)?)
            .with_context(|| format!("writing {}", p.display()))
    }

    pub fn write_json(&self, name: &str, value: &impl Serialize) -> Result<()> {
        let p = self.path.join(name);
        std::fs::write(&p, serde_json::to_string_pretty(value)? + "\n")
            .with_context(|| format!("writing {}", p.display()))
    }

    pub fn write_text(&self, name: &str, text: &str) -> Result<()> {
        let p = self.path.join(name);
        std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))
    }
}

/// Whether the process `pid` still exists.
fn alive(pid: u32) -> bool {
    Path::new(&format!("/proc/{pid}")).exists()
}

/// A run whose manifest says `running` but whose writer is gone (killed, the machine lost
/// power) is marked `aborted` here, by whichever command touches it next, and the returned
/// warning says so. `None` for a finished run, one still running, or a directory without a
/// manifest.
pub fn mark_if_aborted(dir: &Path) -> Result<Option<String>> {
    let path = dir.join("manifest.json");
    let Ok(text) = std::fs::read_to_string(&path) else { return Ok(None) };
    let mut m: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let pid = m["pid"].as_u64().and_then(|p| u32::try_from(p).ok());
    // Marked before: say so again, to every command that reads the run.
    if m["status"] == "aborted" {
        let why = m["failures"]
            .as_array()
            .and_then(|f| {
                f.iter().rev().find_map(|x| x.as_str().filter(|s| s.starts_with("aborted")))
            })
            .unwrap_or("aborted");
        return Ok(Some(format!("{}: {why}; its rows end where it stopped", dir.display())));
    }
    if m["status"] != "running" || pid.is_some_and(alive) {
        return Ok(None);
    }
    let who = pid.map_or("its writer (no pid recorded)".to_string(), |p| format!("pid {p}"));
    let why = format!("aborted: {who} is gone and never finished the run (found {})", now());
    m["status"] = "aborted".into();
    if let Some(f) = m["failures"].as_array_mut() {
        f.push(why.clone().into());
    }
    std::fs::write(&path, serde_json::to_string_pretty(&m)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(Some(format!("{}: {why}; its rows end where it stopped", dir.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_whose_writer_died_is_marked_aborted_once_said_every_time_and_a_live_one_left_alone() {
        let tmp = tempfile::tempdir().unwrap();
        let m = |pid: u32, status: &str| {
            format!(r#"{{"pid": {pid}, "status": "{status}", "failures": []}}"#)
        };
        std::fs::write(tmp.path().join("manifest.json"), m(std::process::id(), "running")).unwrap();
        assert_eq!(mark_if_aborted(tmp.path()).unwrap(), None);
        // pid_max is at most 2^22: this pid cannot exist.
        std::fs::write(tmp.path().join("manifest.json"), m(4_194_305, "running")).unwrap();
        let w = mark_if_aborted(tmp.path()).unwrap().unwrap();
        assert!(w.contains("aborted") && w.contains("pid 4194305"), "{w}");
        let after: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(tmp.path().join("manifest.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(after["status"], "aborted");
        // Marked once; said to every later command, the manifest unchanged by them.
        let again = mark_if_aborted(tmp.path()).unwrap().unwrap();
        assert!(again.contains("pid 4194305"), "{again}");
        let later: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(tmp.path().join("manifest.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(later["failures"].as_array().unwrap().len(), 1);
    }
}
