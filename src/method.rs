//! The detectors on one chunk: shift (the paper), SOR and radius.
//!
//! Each function takes a loaded [`Chunk`], computes what it can and reports, for every
//! core point, a score and whether that score is certainly the in-core one. Global
//! numbers (ε, the threshold) come in as arguments; nothing here knows about files,
//! other chunks or merging.

use crate::chunk::Chunk;
use crate::config::{Params, ShiftKind};
use crate::neighbours::{Index, Knn, knn};
use crate::normal::pca_normal;
use crate::smooth::{Positions, Weights, smooth};

/// Per-point outcome of a chunk (entries are meaningful for core points only).
#[derive(Debug, Clone, Default)]
pub struct Scores {
    /// The score (k-th distance, shift, mean distance or neighbour count).
    pub value: Vec<f64>,
    /// True where the score equals the in-core result.
    pub valid: Vec<bool>,
    /// Smoothed positions (shift method only, when asked for).
    pub smoothed: Option<Positions>,
}

/// Distance to the k-th neighbour of every core point (for the global ε, and SOR's halo).
/// `valid` is false where the k-NN could not be certified or the point has < k neighbours.
pub fn kth_distance(chunk: &Chunk, index: &Index, k: usize) -> (Scores, Knn) {
    let knn = knn(chunk, index, k, &chunk.core);
    let n = chunk.len();
    let mut s = Scores {
        value: vec![0.0; n],
        valid: vec![false; n],
        smoothed: None,
    };
    for i in 0..n {
        if chunk.core[i] {
            if let Some(d) = knn.kth(i) {
                s.value[i] = d;
            }
            s.valid[i] = knn.certified[i];
        }
    }
    (s, knn)
}

/// SOR score: mean distance to the k neighbours, from a k-NN computed for the core.
pub fn sor_scores(chunk: &Chunk, knn: &Knn) -> Scores {
    let n = chunk.len();
    let mut s = Scores {
        value: vec![0.0; n],
        valid: vec![false; n],
        smoothed: None,
    };
    for i in 0..n {
        if chunk.core[i] && knn.len[i] > 0 {
            let d = knn.dists(i);
            s.value[i] = d.iter().sum::<f64>() / d.len() as f64;
            s.valid[i] = knn.certified[i];
        }
    }
    s
}

/// Radius score: number of other points within `r`.
pub fn radius_scores(chunk: &Chunk, index: &Index, r: f64) -> Scores {
    let n = chunk.len();
    let mut s = Scores {
        value: vec![0.0; n],
        valid: vec![false; n],
        smoothed: None,
    };
    let mut tmp = Vec::new();
    for i in 0..n {
        if chunk.core[i] {
            s.value[i] = index.count_within(i, r, &mut tmp) as f64;
            s.valid[i] = chunk.region.is_everything() || chunk.region.clearance(chunk.pos(i)) > r;
        }
    }
    s
}

/// The ε–k neighbourhoods with inverse-distance weights (SPEC §1 steps 3–4).
///
/// N_i is the prefix of the sorted k-NN list within ε; an isolated point (empty prefix)
/// falls back to its whole k-NN list. Also returns, per point, whether that
/// neighbourhood is certainly the in-core one.
pub fn neighbourhoods(chunk: &Chunk, knn: &Knn, eps: f64) -> (Weights, Vec<bool>) {
    let n = chunk.len();
    let k = knn.k;
    let delta = 1e-9 * eps;
    let mut w = Weights {
        stride: k,
        len: vec![0; n],
        idx: knn.idx.clone(),
        w: vec![0.0; n * k],
    };
    let mut ok = vec![false; n];
    for i in 0..n {
        let d = knn.dists(i);
        let inside = d.iter().take_while(|&&x| x <= eps).count();
        let isolated = inside == 0;
        let m = if isolated { d.len() } else { inside };
        w.len[i] = m as u32;
        let ws = &mut w.w[i * k..i * k + m];
        let mut total = 0.0;
        for (slot, &dist) in ws.iter_mut().zip(d) {
            *slot = 1.0 / dist.max(delta);
            total += *slot;
        }
        for slot in ws.iter_mut() {
            *slot /= total;
        }
        // Complete within ε ⇒ the ε-part of the list is exact; an isolated point also
        // needs its whole k-NN exact.
        let complete_eps = chunk.region.clearance(chunk.pos(i)) > eps;
        ok[i] = knn.certified[i] || (complete_eps && !isolated);
        if knn.len[i] == 0 {
            ok[i] = knn.certified[i];
        }
    }
    (w, ok)
}

/// The paper's shift score of every core point (SPEC §1 steps 1–7).
///
/// `keep_smoothed` returns the smoothed positions too (for `--mode smooth`).
pub fn shift_scores(
    chunk: &Chunk,
    index: &Index,
    eps: f64,
    p: &Params,
    keep_smoothed: bool,
) -> Scores {
    let n = chunk.len();
    let all = vec![true; n];
    let knn = knn(chunk, index, p.k, &all);
    let (wts, ok) = neighbourhoods(chunk, &knn, eps);
    let mut pos = Positions {
        x: chunk.x.clone(),
        y: chunk.y.clone(),
        z: chunk.z.clone(),
        valid: ok,
    };
    smooth(&mut pos, &wts, &p.factors());
    let mut s = Scores {
        value: vec![0.0; n],
        valid: vec![false; n],
        smoothed: None,
    };
    for i in 0..n {
        if !chunk.core[i] {
            continue;
        }
        let nb = wts.of(i);
        let disp = [
            pos.x[i] - chunk.x[i],
            pos.y[i] - chunk.y[i],
            pos.z[i] - chunk.z[i],
        ];
        let full = (disp[0] * disp[0] + disp[1] * disp[1] + disp[2] * disp[2]).sqrt();
        let normal = match p.shift {
            ShiftKind::Full => None,
            ShiftKind::Normal => pca_normal(nb.len() + 1, |t| {
                let j = if t == 0 { i } else { nb[t - 1] as usize };
                [pos.x[j], pos.y[j], pos.z[j]]
            }),
        };
        s.value[i] = match normal {
            Some(nv) => (disp[0] * nv[0] + disp[1] * nv[1] + disp[2] * nv[2]).abs(),
            None => full,
        };
        s.valid[i] = pos.valid[i] && nb.iter().all(|&j| pos.valid[j as usize]);
    }
    if keep_smoothed {
        s.smoothed = Some(pos);
    }
    s
}
