//! What a pass reports (serialised into the run's JSON report by the application).

use serde::Serialize;

/// Statistics of one pass.
#[derive(Debug, Clone, Default, Serialize)]
pub struct PassReport {
    /// Pass number, from 1.
    pub pass: usize,
    /// What the pass judged: the detector's name, or "clusters" for the cluster pass.
    pub stage: String,
    /// Points taking part at the start of the pass.
    pub alive: u64,
    /// ε (mean k-th neighbour distance); 0 for sor and radius.
    pub eps: f64,
    /// Mean m of the scores.
    pub mean: f64,
    /// Population standard deviation σ of the scores.
    pub std_dev: f64,
    /// Threshold T applied (for radius: the minimum neighbour count).
    pub threshold: f64,
    /// The Gaussian part m + c·σ of the threshold (equal to T unless a floor such as
    /// the adaptive rule's a·ε lifted it).
    pub gaussian_threshold: f64,
    /// Points removed in this pass.
    pub removed: u64,
    /// Chunks processed.
    pub chunks: usize,
    /// Points loaded over all chunks of the pass, core and halo: divided by the points
    /// taking part, the chunking overhead.
    pub loaded: u64,
    /// Halo width of the chunk sweep (the k-NN sweep; the shift method's smoothing runs
    /// over the global graph and needs none).
    pub halo: f64,
    /// k-NN lists computed in this pass (shift: every point in pass 1, afterwards only
    /// those that lost a neighbour; sor and radius: 0, not tracked).
    pub knn_queries: u64,
    /// Shift method: regions its smoothing was computed in, and the points they held
    /// (each region's core plus its closure of 2N + 1 neighbourhood hops; divided by
    /// the alive points, the regions' overhead). 0 for the other methods.
    pub regions: usize,
    /// See `regions`.
    pub region_loaded: u64,
    /// Wall time of the pass.
    pub seconds: f64,
    /// Histogram of the scores judged in this pass (shift and sor).
    pub histogram: Option<Histogram>,
}

/// A histogram of scores with equal bins over `[lo, hi)`.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Histogram {
    /// Lower edge of the first bin.
    pub lo: f64,
    /// Upper edge of the last bin.
    pub hi: f64,
    /// Points per bin.
    pub counts: Vec<u64>,
    /// Points at or above `hi`.
    pub overflow: u64,
}
