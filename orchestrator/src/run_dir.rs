//! A run directory: created fresh (an existing one is never overwritten), holding a verbatim
//! copy of the config used and a manifest of what ran.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use anyhow::{bail, Context, Result};
use serde::Serialize;

pub struct RunDir {
    pub path: PathBuf,
    manifest: Manifest,
}

#[derive(Serialize)]
struct Manifest {
    testbed_version: &'static str,
    git_revision: String,
    command: Vec<String>,
    config: String,
    started: String,
    ended: Option<String>,
    /// `running` until finished; then `ok` or `failed`.
    status: String,
    failures: Vec<String>,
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
                testbed_version: env!("CARGO_PKG_VERSION"),
                git_revision: git_revision(),
                command: std::env::args().collect(),
                config: config_path.display().to_string(),
                started: now(),
                ended: None,
                status: "running".into(),
                failures: vec![],
            },
        };
        dir.write_manifest()?;
        Ok(dir)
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
