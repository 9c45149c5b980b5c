//! Standard input as an input (`-`). A pipe cannot be mapped or read twice, so it is
//! spooled to a file in the run's scratch folder (copied in fixed-size blocks: bounded
//! memory) and the run then reads that file as it reads any other. Messages name it
//! `<stdin>`, not the spool file.

use pointsieve_core::run::Cancel;
use pointsieve_core::{Error, Result};
use pointsieve_io::Temps;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// The input name that stands for standard input.
pub const DASH: &str = "-";

/// How messages name standard input.
pub const NAME: &str = "<stdin>";

/// Bytes copied per block while spooling.
const BLOCK: usize = 1 << 20;

/// True if `p` is `-` (standard input).
pub fn is_stdin(p: &Path) -> bool {
    p.as_os_str() == DASH
}

/// True if standard input is a terminal (nothing was piped in).
pub fn is_terminal() -> bool {
    use std::io::IsTerminal;
    std::io::stdin().is_terminal()
}

/// Copies standard input to `dir/stdin.spool` (registered in `temps`, so an interrupt
/// removes it) in blocks of 1 MiB, checking `cancel` between blocks. Returns the spool
/// file's path.
pub fn spool(dir: &Path, temps: &Temps, cancel: &Cancel) -> Result<PathBuf> {
    #[cfg(unix)]
    {
        spool_from(&mut Polled { cancel }, dir, temps, cancel)
    }
    #[cfg(not(unix))]
    {
        spool_from(&mut std::io::stdin().lock(), dir, temps, cancel)
    }
}

/// Standard input read only once poll(2) says it is readable (or closed), waking every
/// 200 ms to look at `cancel`: a blocking read on an idle pipe would hold off Ctrl-C and
/// SIGTERM until data came or the pipe closed. Reads file descriptor 0 directly (no
/// buffer that poll could not see).
#[cfg(unix)]
struct Polled<'a> {
    cancel: &'a Cancel,
}

#[cfg(unix)]
impl Read for Polled<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        loop {
            if self.cancel.is_requested() {
                // The caller's cancel check turns this into "interrupted".
                return Err(std::io::ErrorKind::Interrupted.into());
            }
            let mut p = libc::pollfd {
                fd: 0,
                events: libc::POLLIN,
                revents: 0,
            };
            // SAFETY: one valid pollfd, for the duration of the call.
            let r = unsafe { libc::poll(&mut p, 1, 200) };
            if r > 0 {
                break;
            }
            if r < 0 && std::io::Error::last_os_error().kind() != std::io::ErrorKind::Interrupted {
                // poll cannot watch it (e.g. a regular file): read as before.
                break;
            }
        }
        // SAFETY: fd 0 is open for the whole process; ManuallyDrop never closes it.
        let mut f = std::mem::ManuallyDrop::new(unsafe {
            <std::fs::File as std::os::fd::FromRawFd>::from_raw_fd(0)
        });
        f.read(buf)
    }
}

/// [`spool`] from any reader.
pub fn spool_from(
    src: &mut dyn Read,
    dir: &Path,
    temps: &Temps,
    cancel: &Cancel,
) -> Result<PathBuf> {
    let path = dir.join("stdin.spool");
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&path)
        .map_err(|e| Error::io(&path, e))?;
    temps.register(&path);
    let mut buf = vec![0u8; BLOCK];
    let mut total = 0u64;
    loop {
        cancel.check()?;
        let n = match src.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(Error::io(NAME, e)),
        };
        f.write_all(&buf[..n]).map_err(|e| {
            // A full disk must name where the room was missing.
            Error::io(
                &path,
                std::io::Error::new(
                    e.kind(),
                    format!("spooling {NAME} into {}: {e}", dir.display()),
                ),
            )
        })?;
        total += n as u64;
    }
    f.flush().map_err(|e| Error::io(&path, e))?;
    if total == 0 {
        return Err(Error::bad(
            NAME,
            "standard input is empty (expected LAS or LAZ data)",
        ));
    }
    Ok(path)
}

/// Renames the spool file to `<stdin>` in an error's path and message.
pub fn rename_in_error(e: Error, spool: &Path) -> Error {
    let fix = |s: String| rename_in_text(&s, spool);
    match e {
        Error::BadInput { path, fault, msg } if path == spool => Error::BadInput {
            path: PathBuf::from(NAME),
            fault,
            msg: fix(msg),
        },
        Error::BadInput { path, fault, msg } => Error::BadInput {
            path,
            fault,
            msg: fix(msg),
        },
        Error::Io { path, source } if path == spool => Error::Io {
            path: PathBuf::from(NAME),
            source,
        },
        Error::Config(m) => Error::Config(fix(m)),
        other => other,
    }
}

/// Renames the spool file to `<stdin>` in a message.
pub fn rename_in_text(s: &str, spool: &Path) -> String {
    s.replace(&spool.display().to_string(), NAME)
}
