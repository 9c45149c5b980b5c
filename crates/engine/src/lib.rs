//! # pointsieve-engine
//!
//! The out-of-core engine: it holds the participating points binned in a [`Store`],
//! splits them into chunks with halos, runs a [`Detector`] pass after pass, and keeps
//! the state of every point. It knows no file format (the application feeds it
//! positions and writes the outputs) and none of the arithmetic beyond calling
//! `pointsieve-core`.
//!
//! - [`scratch`]: per-point arrays on the heap or in memory-mapped scratch files, and
//!   the memory budget they report to.
//! - [`store`]: the points by grid cell; exact single-point k-NN; the chunk plan.
//! - [`chunk`]: a loaded chunk (points plus store slots).
//! - [`sweep`]: the loader thread and the bounded channel a sweep runs on.
//! - [`graph`]: every point's exact k-NN list by store slot, kept across passes.
//! - [`detect`]: the detector interface and the detectors (shift, SOR, radius).
//! - [`engine`]: the pass loop.
//!
//! The result is identical for any chunk size and thread count, and equal to the
//! in-core result (one chunk holding the whole cloud).
#![deny(missing_docs)]

pub mod beam;
pub mod chunk;
pub mod detect;
pub mod engine;
pub mod graph;
pub mod report;
pub mod scratch;
pub mod store;
pub mod sweep;

/// Uniform numbers in [0, 1) from a 64-bit LCG: the unit tests' generated clouds.
#[cfg(test)]
pub(crate) fn test_rng(mut s: u64) -> impl FnMut() -> f64 {
    move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    }
}

pub use detect::Detector;
pub use engine::{Engine, EngineOptions};
pub use store::Store;

/// A participating point's place in the store (cell order). Arrays "by slot" are indexed
/// by it; a point's global id is `Store::ids().get(slot)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
#[repr(transparent)]
pub struct Slot(pub u32);

impl Slot {
    /// A point that is not in the store (an exact-search target injected into a chunk).
    pub const NONE: Slot = Slot(u32::MAX);

    /// The slot as an array index.
    #[inline]
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

impl pointsieve_core::smooth::AsIndex for Slot {
    #[inline]
    fn at(self) -> usize {
        self.0 as usize
    }
}
