//! One owner per domain: the supervisor (`run`, `up`) holds an exclusive lock on a file named
//! after its domain for as long as it lives. A second owner is refused before it touches
//! anything, naming the domain and the owner's pid; the kernel drops the lock when its holder
//! dies (even by SIGKILL), so a domain a dead owner left is reused, after iceoryx2's cleanup of
//! the dead processes' resources.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};

/// Held while the domain is owned; dropping it releases the domain.
pub struct DomainOwner {
    _file: File,
}

fn lock_path(domain: &str) -> PathBuf {
    std::env::temp_dir().join(format!("testbed-domain-{domain}.lock"))
}

impl DomainOwner {
    pub fn acquire(domain: &str) -> Result<Self> {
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
        file.set_len(0)?;
        file.rewind()?;
        write!(file, "{}", std::process::id())?;
        file.flush()?;
        Ok(DomainOwner { _file: file })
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
        let _again = DomainOwner::acquire(&domain).unwrap();
        let _ = std::fs::remove_file(lock_path(&domain));
    }
}
