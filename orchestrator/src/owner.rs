//! One owner per domain: the supervisor (`run`, `up`) holds an exclusive lock on a file named
//! after its domain for as long as it lives. A second owner is refused before it touches
//! anything, naming the domain and the owner's pid; the kernel drops the lock when its holder
//! dies (even by SIGKILL), so a domain a dead owner left is reused, after iceoryx2's cleanup of
//! the dead processes' resources. The owner removes its lock file as it ends (a killed one
//! cannot: the next owner of that domain removes it then).
//!
//! Removing a lock file another process may be waiting on is the classic flock race (it locks
//! the unlinked file, a third creates a new one: two owners). So an owner unlinks only while it
//! holds the lock, and a new owner checks, once locked, that the path still names the file it
//! locked, and tries again if not.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};

/// Held while the domain is owned; dropping it removes the lock file and releases the domain.
pub struct DomainOwner {
    file: File,
    path: PathBuf,
}

fn lock_path(domain: &str) -> PathBuf {
    std::env::temp_dir().join(format!("testbed-domain-{domain}.lock"))
}

impl DomainOwner {
    pub fn acquire(domain: &str) -> Result<Self> {
        loop {
            if let Some(owner) = Self::try_acquire(domain)? {
                return Ok(owner);
            }
        }
    }

    /// The domain's lock, or `None` when the file locked was removed meanwhile (try again).
    fn try_acquire(domain: &str) -> Result<Option<Self>> {
        let path = lock_path(domain);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        // SAFETY: flock(2) on a descriptor this File owns; no memory is involved.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let mut pid = String::new();
            let _ = file.read_to_string(&mut pid);
            bail!(
                "domain {domain} is in use by a running pipeline (pid {}; lock {}): stop it, or \
                 choose another --domain",
                pid.trim(),
                path.display()
            );
        }
        // Locked: but is it still the file at `path`, or one its owner removed as it ended?
        use std::os::unix::fs::MetadataExt;
        let still = std::fs::metadata(&path)
            .map(|m| m.ino() == file.metadata().map(|f| f.ino()).unwrap_or(0))
            .unwrap_or(false);
        if !still {
            return Ok(None);
        }
        file.set_len(0)?;
        file.rewind()?;
        write!(file, "{}", std::process::id())?;
        file.flush()?;
        Ok(Some(DomainOwner { file, path }))
    }
}

impl Drop for DomainOwner {
    /// Unlinked while still locked (the lock goes with the descriptor, after).
    fn drop(&mut self) {
        let _ = &self.file;
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_owner_is_refused_and_the_domain_is_free_again_once_released() {
        let domain = format!("owner-test-{}", std::process::id());
        let first = DomainOwner::acquire(&domain).unwrap();
        let e = DomainOwner::acquire(&domain).err().unwrap().to_string();
        assert!(e.contains(&format!("domain {domain} is in use")), "{e}");
        assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
        drop(first);
        assert!(!lock_path(&domain).exists(), "the owner left its lock file");
        let again = DomainOwner::acquire(&domain).unwrap();
        assert!(lock_path(&domain).exists());
        drop(again);
        assert!(!lock_path(&domain).exists());
    }

    /// Owners taking the domain in turn from many threads: never two at once, and no lock file
    /// left once all are done.
    #[test]
    fn owners_in_turn_never_overlap() {
        let domain = format!("owner-race-{}", std::process::id());
        let inside = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(0));
        let threads: Vec<_> = (0..4)
            .map(|_| {
                let (domain, inside) = (domain.clone(), inside.clone());
                std::thread::spawn(move || {
                    for _ in 0..50 {
                        // flock is per open file, so threads of one process contend like
                        // processes do.
                        if let Ok(owner) = DomainOwner::acquire(&domain) {
                            assert_eq!(inside.fetch_add(1, std::sync::atomic::Ordering::SeqCst), 0);
                            std::thread::yield_now();
                            inside.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
                            drop(owner);
                        }
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().unwrap();
        }
        assert!(!lock_path(&domain).exists());
    }
}
