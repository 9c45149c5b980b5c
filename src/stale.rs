//! What killed runs leave behind: a run that gets SIGKILL (or loses power) cannot remove
//! its scratch folder `.pointsieve-scratch-PID` or its temporary outputs
//! `.NAME.pointsieve-PID.tmp`. At the start of a run, those in the folders it uses are
//! removed when no run owns them any more, and named when one still does.
//!
//! Ownership is a lock, not the PID: a live run holds an exclusive lock on its scratch
//! folder's [`SCRATCH_LOCK`] and on each of its temporary outputs for their whole life
//! ([`pointsieve_io::staged::Owner`]). A PID means nothing in another PID namespace (a
//! container, another host on a shared folder): there a live run's PID may not exist.
//! So a leftover is removed only if its lock can be taken; the PID is an extra guard
//! only (a lock that is free while the PID runs here is left alone: that process may
//! be a run that has not taken its lock yet).

use pointsieve_io::names::{is_scratch, pid_of};
use pointsieve_io::staged::Owner;
use std::path::{Path, PathBuf};

/// Whether process `pid` exists (on Linux: /proc/PID; elsewhere kill(pid, 0)).
fn alive(pid: u32) -> bool {
    if Path::new("/proc/self").exists() {
        return Path::new(&format!("/proc/{pid}")).exists();
    }
    #[cfg(unix)]
    {
        let Ok(p) = libc::pid_t::try_from(pid) else {
            return false;
        };
        // SAFETY: kill with signal 0 only checks whether the process exists.
        let r = unsafe { libc::kill(p, 0) };
        r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
    }
    #[cfg(not(unix))]
    {
        true
    }
}

/// Bytes under a path (a file, or a folder's files one level deep: scratch folders are flat).
fn size_of(p: &Path) -> u64 {
    match std::fs::symlink_metadata(p) {
        Ok(m) if m.is_dir() => std::fs::read_dir(p)
            .map(|rd| {
                rd.flatten()
                    .filter_map(|e| e.metadata().ok())
                    .filter(|m| m.is_file())
                    .map(|m| m.len())
                    .sum()
            })
            .unwrap_or(0),
        Ok(m) => m.len(),
        Err(_) => 0,
    }
}

/// The lock file inside a scratch folder, held by its run for the folder's whole life.
pub const SCRATCH_LOCK: &str = ".lock";

/// Whether a leftover is owned by a live run: its lock is held by another process (the
/// folder's [`SCRATCH_LOCK`], or the temporary file itself). A scratch folder without a
/// lock file (a run between its mkdir and its lock, or a pointsieve without locks) gets
/// one, created and locked here, so that a run creating it cannot take it meanwhile.
fn owner(p: &Path, scratch: bool) -> Owner {
    if !scratch {
        return pointsieve_io::staged::owner_of(p);
    }
    let lock = p.join(SCRATCH_LOCK);
    match std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create_new(true)
        .open(&lock)
    {
        Ok(f) => pointsieve_io::staged::try_own(f),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            pointsieve_io::staged::owner_of(&lock)
        }
        Err(_) => Owner::Unknown,
    }
}

/// Removes the leftovers of dead runs in `folders` (each looked at once); returns notes
/// naming what was removed and what belongs to a run still going.
pub fn clean(folders: &[PathBuf]) -> Vec<String> {
    let me = std::process::id();
    let mut seen: Vec<PathBuf> = Vec::new();
    let mut notes = Vec::new();
    for f in folders {
        let key = f.canonicalize().unwrap_or_else(|_| f.clone());
        if seen.contains(&key) {
            continue;
        }
        seen.push(key);
        let Ok(rd) = std::fs::read_dir(f) else {
            continue;
        };
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(pid) = pid_of(&name) else {
                continue;
            };
            if pid == me {
                continue;
            }
            let p = e.path();
            let Ok(m) = std::fs::symlink_metadata(&p) else {
                continue;
            };
            let scratch = is_scratch(&name);
            // Only what we create: scratch folders and temporary files, no links.
            if m.file_type().is_symlink() || scratch != m.is_dir() {
                continue;
            }
            // Held while the leftover is removed: no run can take it meanwhile.
            let _lock = match owner(&p, scratch) {
                Owner::Held => {
                    notes.push(format!(
                        "{} is in use by a running pointsieve (it holds its lock; process {pid} in its own namespace); left alone",
                        p.display()
                    ));
                    continue;
                }
                Owner::Free(f) => Some(f),
                // No lock to go by (a file system without locks): the PID alone.
                Owner::Unknown => None,
            };
            if alive(pid) {
                notes.push(format!(
                    "{} belongs to process {pid}, still running (another pointsieve run?); left alone",
                    p.display()
                ));
                continue;
            }
            let bytes = size_of(&p);
            let r = if scratch {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
            match r {
                Ok(()) => notes.push(format!(
                    "removed {} ({:.1} MB), left by process {pid} which is gone",
                    p.display(),
                    bytes as f64 / 1e6
                )),
                Err(e) => notes.push(format!(
                    "{} was left by process {pid} which is gone, but cannot be removed: {e}",
                    p.display()
                )),
            }
        }
    }
    notes
}
