//! The scores computed on one chunk: k-th neighbour distance (for ε), SOR and radius.
//!
//! Each function takes a loaded [`Points`], computes what it can and reports, for every
//! core point, a score and whether that score is certainly the in-core one. Nothing
//! here knows about files, other chunks or merging. The shift method's smoothing runs
//! over the engine's global k-NN graph instead.

use crate::neighbours::{Index, Knn, knn, knn_summary};
use crate::points::Points;

/// Per-point outcome of a chunk (entries are meaningful for core points only).
#[derive(Debug, Clone, Default)]
pub struct Scores {
    /// The score (k-th distance, shift, mean distance or neighbour count).
    pub value: Vec<f64>,
    /// True where the score equals the in-core result.
    pub valid: Vec<bool>,
    /// Where known, an upper bound of the k-th neighbour distance (the chunk's own
    /// k-th distance: the true k nearest can only be nearer), else infinity. Exact
    /// searches for uncertified points start from it.
    pub reach: Vec<f64>,
}

impl Scores {
    fn new(n: usize) -> Scores {
        Scores {
            value: vec![0.0; n],
            valid: vec![false; n],
            reach: vec![f64::INFINITY; n],
        }
    }
}

/// Distance to the k-th neighbour of every core point (for the global ε, and SOR's halo).
/// `valid` is false where the k-NN could not be certified or the point has < k neighbours.
pub fn kth_distance(chunk: &Points, index: &Index, k: usize) -> (Scores, Knn) {
    let knn = knn(chunk, index, k, &chunk.core);
    let n = chunk.len();
    let mut s = Scores::new(n);
    for i in 0..n {
        if chunk.core[i] {
            if let Some(d) = knn.kth(i) {
                s.value[i] = d;
                s.reach[i] = d;
            }
            s.valid[i] = knn.certified[i];
        }
    }
    (s, knn)
}

/// The density test's local check (the adaptive rule's first shift pass). A point whose
/// density score (mean distance to its 16 nearest) lies above the cloud's threshold `t`
/// is a density outlier only if it is also sparse against its own neighbours: its score
/// above [`DENSITY_LOCAL`] times their mean score `around`, or above [`DENSITY_FAR`]
/// times `t` (outliers far out in the air have other outliers as neighbours, as sparse
/// as themselves). The sparse fringe of a tree crown is above the cloud's threshold when
/// the crown is sparser than the ground, but no sparser than the crown around it
/// (issue 29: 93–100 % of what the default removed from clean generated scenes).
pub fn density_outlier(score: f64, t: f64, around: f64) -> bool {
    score > t && (score > DENSITY_FAR * t || score > DENSITY_LOCAL * around)
}

/// [`density_outlier`]'s factor over the neighbours' mean score (chosen on
/// `benches/eval_clusters.py`'s tune seeds 1–3: 1.2 kept 13–20 % of the clean removals,
/// 2.0 lost 4–14 outliers a real tile).
pub const DENSITY_LOCAL: f64 = 1.5;

/// [`density_outlier`]'s factor over the cloud's threshold beyond which no local check
/// is made.
pub const DENSITY_FAR: f64 = 2.0;

/// SOR score: mean distance to the k neighbours of every core point.
pub fn sor_scores(chunk: &Points, index: &Index, k: usize) -> Scores {
    sor_scores_of(chunk, index, k, &chunk.core)
}

/// [`sor_scores`] of the `select`ed points only.
pub fn sor_scores_of(chunk: &Points, index: &Index, k: usize, select: &[bool]) -> Scores {
    let nn = knn_summary(chunk, index, k, select);
    let n = chunk.len();
    let mut s = Scores::new(n);
    for i in 0..n {
        if select[i] && nn.len[i] > 0 {
            s.value[i] = nn.mean[i];
            s.valid[i] = nn.certified[i];
            s.reach[i] = nn.kth[i];
        }
    }
    s
}

/// Radius score: number of other points within `r`.
pub fn radius_scores(chunk: &Points, index: &Index, r: f64) -> Scores {
    let n = chunk.len();
    let mut s = Scores::new(n);
    let mut tmp = Vec::new();
    for i in 0..n {
        if chunk.core[i] {
            s.value[i] = index.count_within(i, r, &mut tmp) as f64;
            s.valid[i] = chunk.region.is_everything() || chunk.region.clearance(chunk.pos(i)) > r;
            // The count reads every point within r: a sharded run certifies it by r.
            s.reach[i] = r;
        }
    }
    s
}

/// Inverse-distance weights of one ε–k neighbourhood (`docs/method.md` §1 steps 3–4), from the
/// sorted distances `d` of a k-NN list: the prefix within `eps`, or the whole list for
/// an isolated point (empty prefix). Writes the normalised weights into `w` and
/// returns the neighbourhood size.
pub fn hood_weights(d: &[f64], eps: f64, w: &mut [f64]) -> usize {
    let delta = 1e-9 * eps;
    let inside = d.iter().take_while(|&&x| x <= eps).count();
    let m = if inside == 0 { d.len() } else { inside };
    let mut total = 0.0;
    for (slot, &dist) in w[..m].iter_mut().zip(d) {
        *slot = 1.0 / dist.max(delta);
        total += *slot;
    }
    for slot in w[..m].iter_mut() {
        *slot /= total;
    }
    m
}

/// The plane z-score ([`crate::normal::plane_z`]) over its k nearest neighbours of every
/// `select`ed point. `reach` holds the k-th distance (an upper bound for exact searches).
pub fn plane_z_scores(
    chunk: &Points,
    index: &Index,
    k: usize,
    floor: f64,
    select: &[bool],
) -> Scores {
    let nn = knn(chunk, index, k, select);
    let n = chunk.len();
    let mut s = Scores::new(n);
    for i in 0..n {
        if select[i] {
            let l = nn.of(i);
            s.value[i] =
                crate::normal::plane_z(chunk.pos(i), l.len(), |t| chunk.pos(l[t] as usize), floor);
            s.valid[i] = nn.certified[i];
            if let Some(d) = nn.kth(i) {
                s.reach[i] = d;
            }
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_density_outlier_is_sparse_against_its_own_neighbours_too() {
        let t = 1.0;
        assert!(!density_outlier(0.9, t, 0.1), "below the cloud's threshold");
        assert!(density_outlier(1.2, t, 0.7), "sparser than its neighbours");
        assert!(!density_outlier(1.2, t, 1.0), "as sparse as its neighbours");
        assert!(
            density_outlier(2.1, t, 2.0),
            "far beyond the cloud's threshold"
        );
        assert!(
            !density_outlier(1.5, t, f64::INFINITY),
            "no neighbours: only the far test"
        );
    }
}
