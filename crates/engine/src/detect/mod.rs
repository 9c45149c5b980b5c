//! The detector interface. A detector declares the neighbourhood it needs, computes a
//! score for every alive point in a pass through the engine's facilities ([`PassCx`]),
//! and returns the rule that judges those scores. The engine's pass loop knows no
//! method: it asks [`build`] for the detector, runs it, and applies its [`Rule`].
//!
//! Adding a detector: a module here with its parameter type (validated in
//! `pointsieve_core::params`), an implementation of [`Detector`], and one arm in
//! [`build`].

pub mod clusters;
mod density;
pub mod radius;
pub mod shift;
pub mod sor;

use crate::engine::PassCx;
use crate::scratch::{Scratch, ScratchVec};
use pointsieve_core::Result;
use pointsieve_core::params::{Method, Params};

/// The neighbourhood a detector needs from the engine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Needs {
    /// Each point's k nearest neighbours, computed per chunk in every pass.
    Knn {
        /// Neighbours per point.
        k: usize,
    },
    /// Every point's exact k-NN list kept in a global graph across passes (the engine
    /// allocates it and keeps it up to date through [`PassCx::update_graph`]).
    Graph {
        /// Neighbours per point.
        k: usize,
    },
    /// The points within a fixed radius.
    Radius {
        /// The radius.
        r: f64,
    },
}

/// How a pass's scores are judged. Lists of slots are scratch arrays: they grow with the
/// cloud's noise.
#[derive(Debug)]
pub enum Rule {
    /// Remove exactly these alive points (a detector that judges groups, not scores),
    /// and go on to the next pass whatever their number.
    Listed(ScratchVec<crate::Slot>),
    /// Remove the alive points whose score is above the threshold, and these.
    AboveOrListed(f64, ScratchVec<crate::Slot>),
    /// Judge nothing in this pass, and go on (a detector's phase ended).
    Skip,
    /// Remove the alive points whose score is above the threshold.
    Above(f64),
    /// Remove the alive points whose score is below the threshold.
    Below(f64),
    /// Judge nothing and stop iterating (degenerate input, or smoothing only).
    Stop,
}

/// One method of finding noise.
pub trait Detector {
    /// The name users give to `--method`.
    fn name(&self) -> &'static str;
    /// The neighbourhood it needs.
    fn needs(&self) -> Needs;
    /// The most passes it may run (the engine's loop bound).
    fn max_passes(&self) -> usize;
    /// Told how many points its last pass removed; returns whether to run another.
    /// By default a pass that removes nothing ends the run, as the method says (`docs/method.md` §1).
    fn another_pass(&mut self, removed: u64) -> bool {
        removed > 0
    }
    /// Brings a new detector to where a run is after an earlier pass (a shard step of a
    /// sharded run that starts at a later pass builds a new detector and replays the
    /// passes before it in order; a step that keeps its engine tells its detector how
    /// each pass ended this way): told that pass's global removed count and its reported
    /// ε (0 if it computed none). Returns what [`Detector::another_pass`] returns; by default it is
    /// `another_pass(removed)`.
    fn replay(&mut self, removed: u64, eps: f64) -> bool {
        let _ = eps;
        self.another_pass(removed)
    }
    /// Computes the score of every alive point into the engine's score array (by slot)
    /// and returns the rule that judges them. Statistics go into `cx.report`.
    fn pass(&mut self, cx: &mut PassCx) -> Result<Rule>;
}

/// The registry: the detector of `params`, with its working arrays for `slots` stored
/// points allocated from `scratch`.
pub fn build(params: &Params, slots: usize, scratch: &Scratch) -> Result<Box<dyn Detector>> {
    let passes = params.passes;
    Ok(match &params.method {
        Method::Shift(p) => Box::new(shift::Shift::new(p.clone(), passes, slots, scratch)?),
        Method::Sor(p) => Box::new(sor::Sor::new(p.clone(), passes)),
        Method::Radius(p) => Box::new(radius::Radius::new(p.clone(), passes)),
    })
}

/// Bytes a loaded chunk needs per point for a detector's neighbourhood (arrays, index,
/// k-NN lists). The graph's per-point arrays are global, not per chunk.
pub fn chunk_bytes_per_point(needs: Needs) -> usize {
    match needs {
        // The graph sweep keeps each chunk's k-NN lists (12 bytes a neighbour) until
        // they are copied into the graph; a plain k-NN sweep (SOR) keeps only their
        // mean and k-th distance.
        Needs::Graph { k } => 120 + 12 * k,
        Needs::Knn { .. } => 170,
        Needs::Radius { .. } => 120,
    }
}

/// Loaded points (core plus halo) a chunk may hold under a memory budget. A chunk being
/// computed holds about [`chunk_bytes_per_point`] per loaded point; the next one is
/// loading meanwhile. Measured peaks were about twice the estimate (BENCHMARKS.md), so a
/// fifth of the budget is planned per chunk.
pub fn max_loaded_points(memory: u64, needs: Needs) -> u64 {
    ((memory as usize / 5) / (chunk_bytes_per_point(needs) + 80)).max(2000) as u64
}
