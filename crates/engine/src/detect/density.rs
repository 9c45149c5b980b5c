//! The density test of the adaptive rule's first shift pass: points whose mean distance
//! to their 16 nearest lies above the cloud's threshold, kept by the local check of
//! [`density_outlier`] when their own neighbours are about as sparse (a sparse tree
//! crown is not noise, however sparse against the ground).

use crate::Slot;
use crate::detect::sor::sor_exact_reach;
use crate::engine::PassCx;
use crate::scratch::{Scratch, ScratchVec};
use pointsieve_core::detect::density_outlier;
use pointsieve_core::error::ShardStop;
use pointsieve_core::{Error, Result};
use rayon::prelude::*;

/// The density outliers among the alive slots this process owns whose density score
/// (the pass's score array, from a sweep with `k` neighbours) lies above `t`, in slot
/// order, as a scratch array from `scratch`.
///
/// A candidate's neighbours are its graph list (the pass's graph, up to date). In a
/// shard a neighbour the shard does not own gets its score by an exact search, which
/// must lie inside the completely loaded box (the halo's swept scores are not
/// certified); otherwise the pass fails with [`ShardStop::Uncertified`].
pub(crate) fn outliers(
    cx: &PassCx,
    t: f64,
    k: usize,
    scratch: &Scratch,
) -> Result<ScratchVec<Slot>> {
    let above = cx.slots_above(t, scratch)?;
    cx.cancel().check()?;
    let (graph, _) = cx.graph().expect("the density test runs on the k-NN graph");
    let (store, state, score) = (cx.store(), cx.state(), cx.scores());
    let (axes, ids) = (store.axes(), store.ids());
    // A neighbour's score, or None if a shard cannot know it exactly.
    let score_of = |j: usize| {
        if cx.owns(j) {
            return Some(score[j]);
        }
        let p = [axes[0][j], axes[1][j], axes[2][j]];
        let (v, kth) = sor_exact_reach(store, state, ids.get(j), p, f64::INFINITY, k);
        cx.holds_ball(p, kth).then_some(v)
    };
    let mut keep = scratch.alloc::<u8>(above.len(), "density-local.bin")?;
    let unsure: usize = keep
        .as_mut_slice()
        .par_iter_mut()
        .zip(above.as_slice().par_iter())
        .map(|(out, s)| {
            let s = s.index();
            let list = graph.of(s);
            let mut sum = 0.0;
            for j in list {
                match score_of(j.index()) {
                    Some(v) => sum += v,
                    None => return 1,
                }
            }
            // No neighbours: only the far test can call it an outlier.
            let around = if list.is_empty() {
                f64::INFINITY
            } else {
                sum / list.len() as f64
            };
            *out = density_outlier(score[s], t, around) as u8;
            0
        })
        .sum();
    if unsure > 0 {
        // No bound on how far the exact searches reach: the step doubles its halo.
        return Err(Error::Shard(ShardStop::Uncertified {
            points: unsure as u64,
            need: 0.0,
            reach: Vec::new(),
        }));
    }
    let (keep, above) = (keep.as_slice(), above.as_slice());
    scratch.indices(
        above.len(),
        |&i| keep[i] != 0,
        |i| above[i],
        "density-outliers.bin",
    )
}
