//! Statistical outlier removal (as PCL, Open3D and PDAL define it): the mean distance
//! to the k nearest neighbours, removed above m + c·σ of all those means.

use super::{Detector, Needs, Rule};
use crate::engine::PassCx;
use pointsieve_core::Result;
use pointsieve_core::detect::{sor_scores, sor_scores_of};
use pointsieve_core::params::SorParams;
use pointsieve_core::stats::Moments;

/// The SOR detector.
pub struct Sor {
    p: SorParams,
    passes: usize,
}

impl Sor {
    /// A detector with validated parameters.
    pub fn new(p: SorParams, passes: usize) -> Sor {
        Sor { p, passes }
    }
}

impl Detector for Sor {
    fn name(&self) -> &'static str {
        "sor"
    }

    fn max_passes(&self) -> usize {
        self.passes
    }

    fn needs(&self) -> Needs {
        Needs::Knn { k: self.p.k }
    }

    fn pass(&mut self, cx: &mut PassCx) -> Result<Rule> {
        let k = self.p.k;
        let alive = cx.report.alive;
        if alive <= k as u64 {
            cx.warn(too_few(cx.pass(), alive, k));
            return Ok(Rule::Stop);
        }
        let m = match cx.own_slots() {
            Some(own) => sor_sweep_own(cx, k, own)?,
            None => sor_sweep(cx, k)?,
        };
        let m = cx.reduce("sor-scores", m)?;
        let (mean, sd) = (m.mean(cx.fp()), m.std_dev(cx.fp()));
        cx.report.mean = mean;
        cx.report.std_dev = sd;
        if mean <= 0.0 {
            // Every score is 0 (the sums are exact): no point can stand out.
            let pass = cx.pass();
            cx.warn(format!(
                "pass {pass}: every point has {k} duplicates (mean k-NN distance 0): nothing could be judged"
            ));
            return Ok(Rule::Stop);
        }
        Ok(Rule::Above(gaussian_threshold(
            mean,
            sd,
            self.p.sigma,
            cx.quantum(),
        )))
    }
}

/// One sweep of SOR scores (mean distance to the k nearest) of every alive point into
/// the score array; returns their moments. Records the halo in the pass report.
pub(crate) fn sor_sweep(cx: &mut PassCx, k: usize) -> Result<Moments> {
    let halo = cx.knn_halo(k);
    cx.report.halo = halo;
    cx.sweep(
        halo,
        |c, idx| sor_scores(c, idx, k),
        |store, state, gid, pos, reach| sor_exact(store, state, gid, pos, reach, k),
    )
}

/// [`sor_sweep`] in a shard: the scores of the owned points only (`own` by slot). SOR
/// judges and counts only those, and the halo's scores would not be certified anyway;
/// computing them cost as much again as the core (a shard loads 1.5-3 times its core).
/// The owned points' scores are the same values, bit for bit.
fn sor_sweep_own(cx: &mut PassCx, k: usize, own: &[u8]) -> Result<Moments> {
    let halo = cx.knn_halo(k);
    cx.report.halo = halo;
    cx.sweep_some(
        halo,
        Some(own),
        None,
        None,
        |c, idx, select| sor_scores_of(c, idx, k, select),
        |store, state, gid, pos, reach| sor_exact_reach(store, state, gid, pos, reach, k),
    )
}

/// [`sor_exact`] and the k-th distance it found (the shard's certificate: the chunk's
/// bound it started from may lie far beyond it, and would ask for a wider load).
pub(crate) fn sor_exact_reach(
    store: &crate::Store,
    state: &[pointsieve_core::ids::PointState],
    gid: pointsieve_core::ids::PointId,
    pos: [f64; 3],
    reach: f64,
    k: usize,
) -> (f64, f64) {
    let nn = store.knn_exact(pos, gid, k, state, reach);
    let score = nn.iter().map(|c| c.0.sqrt()).sum::<f64>() / nn.len().max(1) as f64;
    // Fewer than k found: no bound (never certified).
    let kth = match nn.len() == k {
        true => nn.iter().map(|c| c.0).fold(0.0, f64::max).sqrt(),
        false => f64::INFINITY,
    };
    (score, kth)
}

/// The SOR score of one point by an exact search (`reach`: a bound of its k-th
/// distance, or infinity).
pub(crate) fn sor_exact(
    store: &crate::Store,
    state: &[pointsieve_core::ids::PointState],
    gid: pointsieve_core::ids::PointId,
    pos: [f64; 3],
    reach: f64,
    k: usize,
) -> f64 {
    sor_exact_reach(store, state, gid, pos, reach, k).0
}

/// The warning of a pass with too few points for k-NN.
pub(crate) fn too_few(pass: usize, alive: u64, k: usize) -> String {
    format!(
        "pass {pass}: only {alive} points take part, fewer than k + 1 = {}: nothing could be judged",
        k + 1
    )
}

/// T = m + c·σ, at least half a coordinate step above the mean: a score that close to
/// the mean cannot be told apart from it (rounding noise of 1e-10 m on clouds with no
/// real noise would otherwise be cut).
pub(crate) fn gaussian_threshold(mean: f64, sd: f64, c: f64, quantum: f64) -> f64 {
    (mean + c * sd).max(mean + 0.5 * quantum)
}
