//! What a long run receives from its caller instead of process-wide globals: a
//! cancellation token (set by the binary's signal handler, or a library user) and a
//! progress sink.

use crate::error::{Error, Result};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Receives progress of long work (the CLI draws bars; the library never prints).
pub trait Progress: Sync {
    /// A new stage with `total` units of work.
    fn stage(&self, name: &str, total: u64);
    /// `n` more units done.
    fn inc(&self, n: u64);
    /// The current stage is done.
    fn finish(&self);
    /// One line about a step that just ended (read, bin, a sweep, the regions, a pass),
    /// for a log that is kept when stderr is not a terminal (`--verbose`). Ignored by
    /// default.
    fn log(&self, _line: &str) {}
}

/// Progress that goes nowhere.
pub struct NoProgress;

impl Progress for NoProgress {
    fn stage(&self, _: &str, _: u64) {}
    fn inc(&self, _: u64) {}
    fn finish(&self) {}
}

/// Asks a running job to stop at its next chunk or block. Clones share one flag.
#[derive(Debug, Clone, Default)]
pub struct Cancel(Arc<AtomicBool>);

impl Cancel {
    /// A token that nobody has cancelled yet.
    pub fn new() -> Cancel {
        Cancel::default()
    }

    /// Requests the stop (safe to call from a signal handler thread).
    pub fn request(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// True once a stop was requested.
    pub fn is_requested(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// Fails with [`Error::Interrupted`] once a stop was requested.
    pub fn check(&self) -> Result<()> {
        if self.is_requested() {
            Err(Error::Interrupted)
        } else {
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clones_share_the_flag() {
        let a = Cancel::new();
        let b = a.clone();
        assert!(b.check().is_ok());
        a.request();
        assert!(matches!(b.check(), Err(Error::Interrupted)));
    }
}
