//! Outputs are written under a temporary name beside their final path and renamed into
//! place only when the whole run succeeded, so a failed or interrupted run leaves no
//! output behind and never a half-written one.
//!
//! [`Temps`] is the run's registry of temporary files and folders: the binary's signal
//! handler removes what it holds when a second interrupt asks to exit at once.

use pointsieve_core::{Error, Result};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// The temporary files and folders of a run (clones share one registry).
#[derive(Debug, Clone, Default)]
pub struct Temps(Arc<Mutex<Vec<PathBuf>>>);

impl Temps {
    /// An empty registry.
    pub fn new() -> Temps {
        Temps::default()
    }

    /// Records a temporary file or folder to remove if the run is interrupted.
    pub fn register(&self, p: &Path) {
        if let Ok(mut t) = self.0.lock() {
            t.push(p.to_path_buf());
        }
    }

    /// Forgets a temporary file (renamed into place or removed).
    pub fn unregister(&self, p: &Path) {
        if let Ok(mut t) = self.0.lock() {
            t.retain(|q| q != p);
        }
    }

    /// Removes every registered temporary file or folder (from a signal handler).
    pub fn remove_all(&self) {
        if let Ok(t) = self.0.lock() {
            for p in t.iter() {
                // A scratch folder is registered as a whole; its files are not.
                if p.is_dir() {
                    let _ = std::fs::remove_dir_all(p);
                } else {
                    let _ = std::fs::remove_file(p);
                }
            }
        }
    }
}

/// The temporary name of an output: a hidden file in the same folder (so the final
/// rename stays on one file system), named after the output and this process.
pub fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "output".into());
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    dir.join(crate::names::temp_name(&name))
}

/// Whether a run still owns a file: the owner holds an exclusive lock (`flock`) on it
/// for as long as it lives. Unlike the PID in a leftover's name, the lock is seen by runs
/// in other PID namespaces (containers) and, on file systems that support it, on other
/// hosts; the kernel drops it when its process dies however it died.
#[derive(Debug)]
pub enum Owner {
    /// Another process holds the lock: a live run.
    Held,
    /// Nobody holds it; the lock is now held through this handle (drop it to release).
    Free(std::fs::File),
    /// The file cannot be opened (gone, or not ours to open).
    Unknown,
}

/// Tries to take the exclusive lock of `path` without waiting (see [`Owner`]).
pub fn owner_of(path: &Path) -> Owner {
    // Opened for writing (never written): NFS emulates flock with POSIX locks, whose
    // exclusive form needs a writable descriptor.
    let f = match std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)
    {
        Ok(f) => f,
        Err(_) => return Owner::Unknown,
    };
    try_own(f)
}

/// Tries to take the exclusive lock of an open file without waiting (see [`Owner`]).
pub fn try_own(f: std::fs::File) -> Owner {
    match f.try_lock() {
        Ok(()) => Owner::Free(f),
        Err(std::fs::TryLockError::WouldBlock) => Owner::Held,
        // A file system without locks: no evidence either way.
        Err(std::fs::TryLockError::Error(_)) => Owner::Unknown,
    }
}

/// Takes the exclusive lock of `file`, just created at `path`, and checks that `path`
/// still names it. A sweep by another run may take the lock for a moment between the
/// create and the lock (it then finds the file in use, or removes it): the lock is
/// retried for a few seconds. `Ok(false)`: lost to such a sweep (removed), or still
/// busy: try again under a fresh file or name.
pub fn lock_fresh(file: &std::fs::File, path: &Path) -> std::io::Result<bool> {
    let mut waited = 0;
    loop {
        match file.try_lock() {
            Ok(()) => break,
            Err(std::fs::TryLockError::WouldBlock) if waited < 100 => {
                waited += 1;
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
            Err(std::fs::TryLockError::WouldBlock) => return Ok(false),
            // No locks on this file system: owned by name alone, as before locks.
            Err(std::fs::TryLockError::Error(_)) => return Ok(true),
        }
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        let (a, b) = (file.metadata()?, std::fs::metadata(path));
        Ok(b.is_ok_and(|b| a.dev() == b.dev() && a.ino() == b.ino()))
    }
    #[cfg(not(unix))]
    {
        Ok(path.exists())
    }
}

/// An output file being written, or written and waiting for [`Staged::commit`]. Dropped
/// without a commit, it removes its temporary file. It holds the lock of its temporary
/// file (see [`Owner`]) so that no other run takes it for a dead run's leftover.
#[derive(Debug)]
pub struct Staged {
    tmp: PathBuf,
    path: PathBuf,
    temps: Temps,
    live: bool,
    _lock: std::fs::File,
}

impl Staged {
    /// Creates the temporary file of output `path` (which must not exist yet under its
    /// temporary name), locks it and registers it.
    pub fn create(path: &Path, temps: &Temps) -> Result<(Staged, std::fs::File)> {
        let tmp = temp_path(path);
        let mut tries = 0;
        let file = loop {
            tries += 1;
            // Bounded: a file that a sweep keeps busy (or never removes) is an error, not
            // a wait without end.
            if tries > 20 {
                return Err(Error::io(
                    path,
                    std::io::Error::other(format!(
                        "{}: taken by another run while being created",
                        tmp.display()
                    )),
                ));
            }
            let file = match std::fs::OpenOptions::new()
                .write(true)
                .read(true)
                .create_new(true)
                .open(&tmp)
            {
                Ok(f) => f,
                // The sweep that took it has not removed it yet.
                Err(e) if tries > 1 && e.kind() == std::io::ErrorKind::AlreadyExists => {
                    std::thread::sleep(std::time::Duration::from_millis(50));
                    continue;
                }
                Err(e) => return Err(Error::io(path, e)),
            };
            if lock_fresh(&file, &tmp).map_err(|e| Error::io(path, e))? {
                break file;
            }
            // Swept by another run between the create and the lock: create it again.
        };
        let lock = file.try_clone().map_err(|e| Error::io(path, e))?;
        temps.register(&tmp);
        Ok((
            Staged {
                tmp,
                path: path.to_path_buf(),
                temps: temps.clone(),
                live: true,
                _lock: lock,
            },
            file,
        ))
    }

    /// The temporary file being written.
    pub fn tmp(&self) -> &Path {
        &self.tmp
    }

    /// The output's final path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Renames the temporary file into place.
    pub fn commit(mut self) -> Result<()> {
        let r = std::fs::rename(&self.tmp, &self.path).map_err(|e| Error::io(&self.path, e));
        if r.is_ok() {
            self.temps.unregister(&self.tmp);
            self.live = false;
        }
        r
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        if self.live {
            let _ = std::fs::remove_file(&self.tmp);
            self.temps.unregister(&self.tmp);
        }
    }
}

/// Renames every staged output into place, in order. Called once all of a run's outputs
/// were written: until then no output exists under its final name.
pub fn commit_all(staged: Vec<Staged>) -> Result<()> {
    for s in staged {
        s.commit()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Regression: a second Ctrl-C (immediate exit) left the scratch folder and its
    /// scratch files behind, because only plain files were removed.
    #[test]
    fn remove_all_removes_registered_folders() {
        let d = std::env::temp_dir().join(format!("ps-temps-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("store-x.bin"), b"x").unwrap();
        let f = std::env::temp_dir().join(format!("ps-temps-{}.tmp", std::process::id()));
        std::fs::write(&f, b"y").unwrap();
        let t = Temps::new();
        t.register(&d);
        t.register(&f);
        t.remove_all();
        assert!(!d.exists() && !f.exists());
    }

    #[test]
    fn staged_files_appear_only_when_committed() {
        let d = std::env::temp_dir().join(format!("ps-staged-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let t = Temps::new();
        let (a, _) = Staged::create(&d.join("a.las"), &t).unwrap();
        let (b, _) = Staged::create(&d.join("b.las"), &t).unwrap();
        assert!(a.tmp().exists() && !d.join("a.las").exists());
        drop(b);
        assert!(
            !temp_path(&d.join("b.las")).exists(),
            "an uncommitted output is removed"
        );
        commit_all(vec![a]).unwrap();
        assert!(d.join("a.las").exists());
        std::fs::remove_dir_all(d).unwrap();
    }
}
