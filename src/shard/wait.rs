//! How a following shard step (`shard --follow`) gets its merged values: instead of
//! stopping with exit 3 (and recomputing its pass from the start once `merge` ran), it
//! waits in the shared folder for the merged file, keeping its engine and its loaded
//! points. No coordinator is needed: a step that finds every shard's partial (or every
//! shard's result, at the end of a pass) makes the merge itself; a lock file lets one
//! step make each merge while the others wait (see [`merge_once`]), so the merges cost
//! the same whatever the shard count. Were two steps to merge at once they would write
//! the same bytes (merges are exact and files are renamed into place), and a step that
//! lost its worker and runs again changes nothing.

use super::{PassEndFile, ShardPlan, merge, pass_dir, read_bin, read_end};
use crate::config::Config;
use crate::run::RunContext;
use pointsieve_core::run::Cancel;
use pointsieve_core::{Error, Result};
use pointsieve_io::Temps;
use std::path::Path;
use std::time::{Duration, Instant};

/// How a following step waits.
#[derive(Debug, Clone, Copy)]
pub struct Follow {
    /// The longest wait for one merged value. Every shard's step must be running for a
    /// merge to be made; past this the step gives up (exit 1) instead of waiting for a
    /// shard that is not.
    pub timeout: Duration,
}

/// The waits of one step.
pub(super) struct Waits {
    follow: Option<Follow>,
    /// Seconds waited in all (the merges this step made included).
    pub(super) seconds: f64,
    /// Seconds of the merges this step made (the serial part of a following run).
    pub(super) merged: f64,
    /// Merges this step made.
    pub(super) merges: usize,
}

/// The run a wait belongs to.
pub(super) type Run<'a> = (&'a Config, &'a Path, &'a ShardPlan);

impl Waits {
    pub(super) fn new(follow: Option<Follow>) -> Waits {
        Waits {
            follow,
            seconds: 0.0,
            merged: 0.0,
            merges: 0,
        }
    }

    pub(super) fn follows(&self) -> bool {
        self.follow.is_some()
    }

    /// The merged value of reduction `key` of `pass` (its file's body), once every
    /// shard's partial is there.
    pub(super) fn reduction(
        &mut self,
        (cfg, shared, plan): Run,
        pass: usize,
        key: &str,
        temps: &Temps,
        cancel: &Cancel,
    ) -> Result<Vec<u8>> {
        let dir = pass_dir(shared, pass);
        let merged = dir.join(format!("reduce-{key}.bin"));
        let parts = dir.join(format!("reduce-{key}"));
        let what = format!("reduction {key} of pass {pass}");
        let mut made = Vec::with_capacity(1);
        let v = self.until(shared, cancel, &what, |look| {
            if let Some(b) = read_bin(&merged, plan, pass, usize::MAX)? {
                return Ok(Some(b));
            }
            if look && all_there(&parts, plan.shards.len()) {
                let t = Instant::now();
                let done = || Ok(read_bin(&merged, plan, pass, usize::MAX)?.is_some());
                let make = || merge(cfg, shared, plan, pass, key, temps);
                match merge_once(&dir, key, done, make)? {
                    Merge::Busy => return Ok(None),
                    Merge::Found => {}
                    Merge::Made => made.push(t.elapsed().as_secs_f64()),
                }
                return read_bin(&merged, plan, pass, usize::MAX);
            }
            Ok(None)
        })?;
        self.count(&made);
        Ok(v)
    }

    /// How pass `pass` ended, once every shard's result is there.
    pub(super) fn end_of_pass(
        &mut self,
        cfg: &Config,
        shared: &Path,
        plan: &ShardPlan,
        pass: usize,
        cx: &RunContext,
    ) -> Result<PassEndFile> {
        let dir = pass_dir(shared, pass);
        let what = format!("the end of pass {pass}");
        let mut made = Vec::with_capacity(1);
        let v = self.until(shared, &cx.cancel, &what, |look| {
            if let Some(e) = read_end(shared, plan, pass)? {
                return Ok(Some(e));
            }
            if look && all_there(&dir, plan.shards.len()) {
                let t = Instant::now();
                let done = || Ok(read_end(shared, plan, pass)?.is_some());
                let end = || merge(cfg, shared, plan, pass, "end", &cx.temps);
                match merge_once(&dir, "end", done, end)? {
                    Merge::Busy => return Ok(None),
                    Merge::Found => {}
                    Merge::Made => made.push(t.elapsed().as_secs_f64()),
                }
                return read_end(shared, plan, pass);
            }
            Ok(None)
        })?;
        self.count(&made);
        Ok(v)
    }

    /// Counts the merges of one wait (their seconds).
    fn count(&mut self, made: &[f64]) {
        self.merges += made.len();
        self.merged += made.iter().sum::<f64>();
    }

    /// Polls `found` until it gives a value: every millisecond at first, then less
    /// often, up to every 20 ms (a step waits for the slowest shard of its pass).
    /// `found(look)` should look for every shard's file (N file tests) only when `look`
    /// is true: on the first poll (the step that writes the last partial merges at
    /// once) and then about once a second (a merger that died is replaced). The other
    /// polls test the merged file alone: N steps testing N files every 20 ms cost
    /// N² tests, most of a 200-shard run's CPU.
    fn until<T>(
        &mut self,
        shared: &Path,
        cancel: &Cancel,
        what: &str,
        mut found: impl FnMut(bool) -> Result<Option<T>>,
    ) -> Result<T> {
        let timeout = self.follow.map_or(Duration::ZERO, |f| f.timeout);
        let t0 = Instant::now();
        let mut delay = Duration::from_millis(1);
        let mut looked = Instant::now();
        let mut look = true;
        loop {
            if look {
                looked = Instant::now();
            }
            if let Some(v) = found(look)? {
                self.seconds += t0.elapsed().as_secs_f64();
                return Ok(v);
            }
            cancel.check()?;
            let pj = shared.join("plan.json");
            if !pj.exists() {
                return Err(Error::bad(
                    pj,
                    format!("removed while this step waited for {what} (the run was given up)"),
                ));
            }
            if t0.elapsed() > timeout {
                return Err(Error::Internal(format!(
                    "waited {} s for {what}: a shard of the run is not running (--follow needs \
                     every shard's step running at once)",
                    timeout.as_secs_f64()
                )));
            }
            std::thread::sleep(delay);
            delay = (delay * 2).min(Duration::from_millis(20));
            look = looked.elapsed() >= Duration::from_secs(1);
        }
    }
}

/// What [`merge_once`] did.
#[derive(Debug, PartialEq)]
enum Merge {
    /// Another step holds the merge's lock: go on waiting.
    Busy,
    /// The merged file was there once the lock was held (its holder made it).
    Found,
    /// This step made the merge.
    Made,
}

/// Makes merge `key` of the pass folder `dir` unless another step is making it: the
/// step that holds the merge's lock file merges, the others go on waiting, so that N
/// steps finding every partial at once do not all make the same merge (its cost would
/// grow with the shard count). The lock is the system's advisory lock, released when
/// its holder dies: a step that lost its worker mid-merge leaves the merge to the next
/// step that polls. Where the folder's file system has no such locks, every step
/// merges, as without the lock (same bytes: merges are exact, files renamed into place).
fn merge_once<M>(
    dir: &Path,
    key: &str,
    done: impl Fn() -> Result<bool>,
    merge: impl FnOnce() -> Result<M>,
) -> Result<Merge> {
    let path = dir.join(pointsieve_io::names::lock_name(&format!("merge-{key}")));
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| Error::io(&path, e))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => return Ok(Merge::Busy),
        // No advisory locks here: merge (a duplicate merge writes the same bytes).
        Err(std::fs::TryLockError::Error(_)) => {}
    }
    // The lock's previous holder may have finished the merge since this step looked.
    if done()? {
        return Ok(Merge::Found);
    }
    merge()?;
    Ok(Merge::Made)
}

/// True when `dir` holds `shard-I.bin` for every shard I.
fn all_there(dir: &Path, shards: usize) -> bool {
    (0..shards).all(|i| dir.join(format!("shard-{i}.bin")).exists())
}
