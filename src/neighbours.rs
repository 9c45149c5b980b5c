//! k-nearest neighbours with an exact, global tie-break — the one module that knows kiddo.
//!
//! Real lidar has many duplicate coordinates and many equal distances (quantised
//! coordinates), so "the k nearest" is only well defined with a tie-break: we order
//! candidates by (squared distance, global id). Duplicates are collapsed into unique
//! positions first, so a cloud of a million identical points costs O(k) per query
//! instead of O(n). kiddo answers "which unique positions are nearest"; this module
//! expands them into points and settles ties at the cut-off distance exactly.

use crate::chunk::{Chunk, dist2};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use std::num::NonZeroUsize;

/// Relative slack when asking kiddo for candidates near a cut-off: kiddo may evaluate
/// distances in another order (SIMD), so its values can differ from ours by an ulp.
const SLACK: f64 = 1e-12;

/// Spatial index over the unique positions of a chunk.
pub struct Index {
    tree: Option<ImmutableKdTree<f64, 3>>,
    uniq: Vec<[f64; 3]>,
    /// `members[start[u]..start[u + 1]]` are the chunk indices at unique position u, by id.
    start: Vec<u32>,
    members: Vec<u32>,
    /// Unique position of each chunk point.
    of_point: Vec<u32>,
}

/// Interleaves the low 21 bits of three integers (a Morton / Z-order code).
fn morton3(v: [u64; 3]) -> u64 {
    fn spread(mut x: u64) -> u64 {
        x &= 0x1f_ffff;
        x = (x | (x << 32)) & 0x1f00000000ffff;
        x = (x | (x << 16)) & 0x1f0000ff0000ff;
        x = (x | (x << 8)) & 0x100f00f00f00f00f;
        x = (x | (x << 4)) & 0x10c30c30c30c30c3;
        (x | (x << 2)) & 0x1249249249249249
    }
    spread(v[0]) | (spread(v[1]) << 1) | (spread(v[2]) << 2)
}

/// One neighbour candidate: squared distance, global id, chunk index.
type Cand = (f64, u64, u32);

impl Index {
    /// Builds the index over all points of the chunk.
    pub fn build(chunk: &Chunk) -> Index {
        let n = chunk.len();
        // Morton order (then exact position, then id): identical positions end up
        // adjacent for deduplication, and queries walked in this order touch the tree
        // with good locality (about 2x faster than file order on shuffled input).
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for i in 0..n {
            let p = chunk.pos(i);
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let scale = [0, 1, 2].map(|a| {
            let e = hi[a] - lo[a];
            if e > 0.0 { 2097151.0 / e } else { 0.0 }
        });
        let code: Vec<u64> = (0..n)
            .map(|i| {
                let p = chunk.pos(i);
                morton3([0, 1, 2].map(|a| ((p[a] - lo[a]) * scale[a]) as u64))
            })
            .collect();
        let mut order: Vec<u32> = (0..n as u32).collect();
        order.par_sort_unstable_by(|&a, &b| {
            let (a, b) = (a as usize, b as usize);
            code[a]
                .cmp(&code[b])
                .then(chunk.x[a].total_cmp(&chunk.x[b]))
                .then(chunk.y[a].total_cmp(&chunk.y[b]))
                .then(chunk.z[a].total_cmp(&chunk.z[b]))
                .then(chunk.id[a].cmp(&chunk.id[b]))
        });
        let mut uniq = Vec::new();
        let mut start = Vec::new();
        let mut of_point = vec![0u32; n];
        for (slot, &i) in order.iter().enumerate() {
            let p = chunk.pos(i as usize);
            if uniq.last() != Some(&p) {
                uniq.push(p);
                start.push(slot as u32);
            }
            of_point[i as usize] = (uniq.len() - 1) as u32;
        }
        start.push(n as u32);
        let tree = if uniq.is_empty() {
            None
        } else {
            Some(
                ImmutableKdTree::new_from_slice(&uniq)
                    .expect("u32 indices: chunks are < 4G points"),
            )
        };
        Index {
            tree,
            uniq,
            start,
            members: order,
            of_point,
        }
    }

    /// Chunk indices in Morton order (the order queries should be made in).
    pub fn order(&self) -> &[u32] {
        &self.members
    }

    fn members_of(&self, u: usize) -> &[u32] {
        &self.members[self.start[u] as usize..self.start[u + 1] as usize]
    }

    /// Unique positions with squared distance ≤ `r2` from `q` (by our own metric).
    fn within(&self, q: [f64; 3], r2: f64, out: &mut Vec<(f64, u32)>) {
        out.clear();
        if let Some(tree) = &self.tree {
            let res = tree
                .query(&q)
                .within::<SquaredEuclidean<f64>>(r2 * (1.0 + SLACK) + f64::MIN_POSITIVE)
                .execute();
            for r in res {
                let d = dist2(q, self.uniq[r.item as usize]);
                if d <= r2 {
                    out.push((d, r.item));
                }
            }
        }
    }

    /// The k nearest other points of chunk point `i`, ordered by (distance, id), into
    /// `out` (squared distances). Fewer than k if the chunk holds fewer other points.
    pub fn knn(
        &self,
        chunk: &Chunk,
        i: usize,
        k: usize,
        out: &mut Vec<Cand>,
        tmp: &mut Vec<(f64, u32)>,
    ) {
        out.clear();
        let u0 = self.of_point[i] as usize;
        let me = chunk.id[i];
        for &j in self.members_of(u0) {
            if j as usize != i {
                out.push((0.0, chunk.id[j as usize], j));
                if out.len() == k {
                    return;
                }
            }
        }
        let need = k - out.len();
        let Some(tree) = &self.tree else { return };
        let q = self.uniq[u0];
        let total = self.uniq.len();
        // Self, the `need` nearest others, and one more: if that one is clearly
        // farther than the cut-off, nothing unreturned can tie with it.
        let want = (need + 2).min(total);
        let res = tree
            .query(&q)
            .nearest_n::<SquaredEuclidean<f64>>(NonZeroUsize::new(want).unwrap())
            .execute();
        tmp.clear();
        tmp.extend(
            res.iter()
                .filter(|r| r.item as usize != u0)
                .map(|r| (dist2(q, self.uniq[r.item as usize]), r.item)),
        );
        tmp.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        // Cut-off: the distance at which the cumulative multiplicity reaches `need`.
        let mut cum = 0usize;
        let mut cut = None;
        for &(d, u) in tmp.iter() {
            cum += self.members_of(u as usize).len();
            if cum >= need {
                cut = Some(d);
                break;
            }
        }
        let Some(cut) = cut else {
            // Fewer points than k in the whole chunk: take them all.
            for &(d, u) in tmp.iter() {
                for &j in self.members_of(u as usize) {
                    out.push((d, chunk.id[j as usize], j));
                }
            }
            out.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            return;
        };
        let last = tmp.last().map(|t| t.0).unwrap_or(0.0);
        // Unreturned positions are at least as far as `last` by kiddo's metric, which
        // differs from ours by an ulp or so: widen only when `last` may tie with `cut`.
        if want < total && last * (1.0 - 4.0 * SLACK) <= cut {
            // More unique positions may tie with the cut-off: fetch all of them.
            let mut wide = Vec::new();
            self.within(q, cut, &mut wide);
            wide.retain(|&(_, u)| u as usize != u0);
            *tmp = wide;
        }
        let base = out.len();
        for &(d, u) in tmp.iter() {
            if d <= cut {
                for &j in self.members_of(u as usize) {
                    out.push((d, chunk.id[j as usize], j));
                }
            }
        }
        out[base..].sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        out.truncate(k);
        debug_assert!(out.iter().all(|c| c.1 != me));
    }

    /// Number of other points within distance `r` of chunk point `i` (inclusive).
    pub fn count_within(&self, i: usize, r: f64, tmp: &mut Vec<(f64, u32)>) -> usize {
        let u0 = self.of_point[i] as usize;
        self.within(self.uniq[u0], r * r, tmp);
        tmp.iter()
            .map(|&(_, u)| self.members_of(u as usize).len())
            .sum::<usize>()
            - 1
    }
}

/// k-NN lists of the selected points of a chunk, flat: point i owns slots `i*k..i*k+len[i]`.
#[derive(Debug, Clone, Default)]
pub struct Knn {
    /// Neighbours per point (the k asked for).
    pub k: usize,
    /// Chunk indices of the neighbours, ordered by (distance, id).
    pub idx: Vec<u32>,
    /// Distances (not squared) to the neighbours.
    pub dist: Vec<f64>,
    /// How many neighbours point i has (k, fewer in tiny chunks, 0 if not selected).
    pub len: Vec<u32>,
    /// True where the list is certainly the global k-NN (fully inside the loaded region).
    pub certified: Vec<bool>,
}

impl Knn {
    /// Neighbour indices of point i.
    #[inline]
    pub fn of(&self, i: usize) -> &[u32] {
        &self.idx[i * self.k..i * self.k + self.len[i] as usize]
    }

    /// Neighbour distances of point i.
    #[inline]
    pub fn dists(&self, i: usize) -> &[f64] {
        &self.dist[i * self.k..i * self.k + self.len[i] as usize]
    }

    /// Distance to the farthest (k-th) neighbour, if point i has k neighbours.
    #[inline]
    pub fn kth(&self, i: usize) -> Option<f64> {
        (self.len[i] as usize == self.k && self.k > 0).then(|| self.dist[i * self.k + self.k - 1])
    }
}

/// One query block's answers: list lengths, (neighbour, distance) pairs, certified flags.
type BlockResult = (Vec<u32>, Vec<(u32, f64)>, Vec<bool>);

/// Computes the k-NN of every chunk point with `select[i]`, in parallel.
///
/// A list is certified when its k-th neighbour lies strictly inside the completely
/// loaded region (so no unloaded point can be nearer), when the point is pinned, or
/// when the chunk holds the whole cloud.
pub fn knn(chunk: &Chunk, index: &Index, k: usize, select: &[bool]) -> Knn {
    let n = chunk.len();
    let whole = chunk.region.is_everything();
    const BLOCK: usize = 1024;
    // Queries run in Morton order; each block returns its results, scattered after.
    let results: Vec<BlockResult> = index
        .order()
        .par_chunks(BLOCK)
        .map(|slots| {
            let mut out = Vec::with_capacity(k + 8);
            let mut tmp = Vec::with_capacity(k + 8);
            let mut lens = Vec::with_capacity(slots.len());
            let mut nb = Vec::with_capacity(slots.len() * k);
            let mut cert = Vec::with_capacity(slots.len());
            for &i in slots {
                let i = i as usize;
                if !select[i] {
                    lens.push(0);
                    cert.push(false);
                    continue;
                }
                index.knn(chunk, i, k, &mut out, &mut tmp);
                lens.push(out.len() as u32);
                nb.extend(out.iter().map(|c| (c.2, c.0.sqrt())));
                cert.push(
                    whole
                        || chunk.pinned[i]
                        || (out.len() == k
                            && k > 0
                            && out[k - 1].0.sqrt() < chunk.region.clearance(chunk.pos(i))),
                );
            }
            (lens, nb, cert)
        })
        .collect();
    let mut idx = vec![0u32; n * k];
    let mut dist = vec![0f64; n * k];
    let mut len = vec![0u32; n];
    let mut certified = vec![false; n];
    for (slots, (lens, nb, cert)) in index.order().chunks(BLOCK).zip(results) {
        let mut at = 0;
        for ((&i, &l), &c) in slots.iter().zip(&lens).zip(&cert) {
            let i = i as usize;
            len[i] = l;
            certified[i] = c;
            for s in 0..l as usize {
                idx[i * k + s] = nb[at + s].0;
                dist[i * k + s] = nb[at + s].1;
            }
            at += l as usize;
        }
    }
    Knn {
        k,
        idx,
        dist,
        len,
        certified,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(s: &mut u64) -> f64 {
        *s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*s >> 11) as f64 / (1u64 << 53) as f64
    }

    fn brute(chunk: &Chunk, i: usize, k: usize) -> Vec<(f64, u64)> {
        let mut all: Vec<(f64, u64)> = (0..chunk.len())
            .filter(|&j| j != i)
            .map(|j| (dist2(chunk.pos(i), chunk.pos(j)), chunk.id[j]))
            .collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        all.truncate(k);
        all
    }

    /// Random cloud on a coarse lattice: many duplicates and many equal distances.
    fn lattice_cloud(n: usize, seed: u64, grid: f64) -> Chunk {
        let mut s = seed;
        let mut c = Chunk::with_region(crate::chunk::Region::everything());
        let mut ids: Vec<u64> = (0..n as u64).map(|i| i * 7 + 3).collect();
        // Ids not in coordinate order, so the tie-break is actually exercised.
        for i in (1..n).rev() {
            let j = (lcg(&mut s) * (i + 1) as f64) as usize;
            ids.swap(i, j);
        }
        for &id in &ids {
            let p = [
                (lcg(&mut s) * grid).floor(),
                (lcg(&mut s) * grid).floor(),
                (lcg(&mut s) * 2.0).floor(),
            ];
            c.push(p, id, 0, true);
        }
        c
    }

    #[test]
    fn knn_matches_brute_force_with_duplicates_and_ties() {
        for (n, grid, k) in [(300, 6.0, 10), (500, 20.0, 16), (50, 2.0, 30), (8, 3.0, 10)] {
            let c = lattice_cloud(n, n as u64, grid);
            let index = Index::build(&c);
            let sel = vec![true; c.len()];
            let knn = knn(&c, &index, k, &sel);
            for i in 0..c.len() {
                let want = brute(&c, i, k);
                let got: Vec<(f64, u64)> = knn
                    .of(i)
                    .iter()
                    .zip(knn.dists(i))
                    .map(|(&j, &d)| (d * d, c.id[j as usize]))
                    .collect();
                assert_eq!(got.len(), want.len());
                for (g, w) in got.iter().zip(&want) {
                    assert_eq!(g.1, w.1, "point {i}: got {got:?} want {want:?}");
                    assert!((g.0 - w.0).abs() <= 1e-12 * (1.0 + w.0));
                }
                assert!(knn.certified[i]);
            }
        }
    }

    #[test]
    fn all_identical_points_are_fast_and_ordered_by_id() {
        let mut c = Chunk::with_region(crate::chunk::Region::everything());
        for i in 0..200_000u64 {
            c.push([1.0, 2.0, 3.0], 199_999 - i, 0, true);
        }
        let index = Index::build(&c);
        let knn = knn(&c, &index, 10, &vec![true; c.len()]);
        // Point with id 0 is the last pushed; its neighbours are ids 1..=10.
        let i = c.len() - 1;
        let ids: Vec<u64> = knn.of(i).iter().map(|&j| c.id[j as usize]).collect();
        assert_eq!(ids, (1..=10).collect::<Vec<u64>>());
        assert_eq!(knn.kth(i), Some(0.0));
    }

    #[test]
    fn certification_uses_the_region() {
        let mut c = Chunk::with_region(crate::chunk::Region::new(
            [0.0; 3],
            [10.0, 10.0, 10.0],
            [-100.0; 3],
            [100.0; 3],
        ));
        for a in 0..10 {
            for b in 0..10 {
                c.push(
                    [a as f64 + 0.5, b as f64 + 0.5, 5.0],
                    (a * 10 + b) as u64,
                    0,
                    true,
                );
            }
        }
        let index = Index::build(&c);
        let knn = knn(&c, &index, 4, &vec![true; c.len()]);
        // Centre point: 4 neighbours at distance 1, clearance 4.5: certified.
        assert!(knn.certified[55]);
        // Corner point: clearance 0.5 < 1: not certified.
        assert!(!knn.certified[0]);
    }

    #[test]
    fn count_within_counts_duplicates() {
        let mut c = Chunk::with_region(crate::chunk::Region::everything());
        for i in 0..5 {
            c.push([0.0, 0.0, 0.0], i, 0, true);
        }
        c.push([1.0, 0.0, 0.0], 9, 0, true);
        c.push([3.0, 0.0, 0.0], 10, 0, true);
        let index = Index::build(&c);
        let mut tmp = Vec::new();
        assert_eq!(index.count_within(0, 1.0, &mut tmp), 5);
        assert_eq!(index.count_within(6, 1.0, &mut tmp), 0);
    }
}
