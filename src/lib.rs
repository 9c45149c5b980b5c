//! # pointsieve
//!
//! Removes noise and outliers from large point clouds (LAS/LAZ) with bounded memory,
//! by the method of *Denoising point cloud* (2011): smooth a copy of the cloud with a
//! low-pass filter (λ/μ), measure how far each point moved along its normal, fit a
//! Gaussian to those shifts and remove the points beyond m + c·σ; repeat.
//!
//! Data flow, one module per step:
//!
//! - [`io`]: LAS/LAZ/PLY in (streamed) and out (records copied byte for byte).
//! - [`store`]: the participating points binned by grid cell, heap or scratch file.
//! - [`chunk`]: a loaded chunk (core + halo) and the region it certainly covers.
//! - [`neighbours`]: k-NN with the (distance, id) tie-break, over a k-d tree of its own
//!   that answers the queries of a leaf together.
//! - [`method`]: k-th distance, SOR and radius scores on one chunk.
//! - [`graph`]: every point's exact k-NN list by store slot, kept across passes.
//! - [`shift`], [`smooth`], [`normal`]: the paper's shift over the graph: λ/μ (or
//!   Laplacian) smoothing, PCA normals.
//! - [`stats`]: exact, order-independent merging of ε, m and σ.
//! - [`pipeline`]: passes over chunks, certification, masks.
//! - [`output`]: one output per input, in the format its extension names.
//! - [`report`]: summary, JSON report, truth scores. [`synth`]: test clouds with truth.
//!
//! The result is identical for any chunk size and thread count, and equal to the
//! in-core result (one chunk holding the whole cloud).
#![deny(missing_docs)]
// Per-axis loops over [f64; 3] read better indexed than zipped.
#![allow(clippy::needless_range_loop)]

pub mod chunk;
pub mod config;
pub mod error;
pub mod graph;
pub mod info;
pub mod io;
pub mod method;
pub mod neighbours;
pub mod normal;
pub mod output;
pub mod pipeline;
pub mod report;
pub mod shift;
pub mod smooth;
pub mod stats;
pub mod store;
pub mod synth;

pub use config::Config;
pub use error::{Error, Result};

use std::sync::atomic::{AtomicBool, Ordering};

/// Receives progress of long work (the CLI draws bars; the library never prints).
pub trait Progress: Sync {
    /// A new stage with `total` units of work.
    fn stage(&self, name: &str, total: u64);
    /// `n` more units done.
    fn inc(&self, n: u64);
    /// The current stage is done.
    fn finish(&self);
}

/// Progress that goes nowhere.
pub struct NoProgress;

impl Progress for NoProgress {
    fn stage(&self, _: &str, _: u64) {}
    fn inc(&self, _: u64) {}
    fn finish(&self) {}
}

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Asks a running job to stop at the next chunk or block (from a signal handler).
pub fn request_interrupt() {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Fails with [`Error::Interrupted`] once an interrupt was requested.
pub fn check_interrupt() -> Result<()> {
    if INTERRUPTED.load(Ordering::Relaxed) {
        Err(Error::Interrupted)
    } else {
        Ok(())
    }
}
