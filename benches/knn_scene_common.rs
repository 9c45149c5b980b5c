//! Shared by the `knn_scene` criterion group (benches/kernels.rs) and the interleaved
//! whole-search timing (benches/knn_lean.rs): reading a scene, Morton order, the kiddo 6
//! tree types and the lean kiddo query loop.

use kiddo::leaf_strategies::{VecOfArenas, VecOfArrays};
use kiddo::{Eytzinger, KdTree};
use pointsieve::core::ids::PointId;
use pointsieve::core::neighbours::Knn;
use pointsieve::core::points::Points;
use pointsieve::io::las::LasInput;
use rayon::prelude::*;

/// kiddo 6 trees: immutable (VecOfArenas leaves; `ImmutableKdTree` is the B = 32 one)
/// and mutable (VecOfArrays leaves; `MutableKdTree` is the B = 32 one), bucket 16 or 32.
pub type Imm16 = KdTree<f64, u32, Eytzinger, VecOfArenas<f64, u32, 3, 16>, 3, 16>;
pub type Imm32 = KdTree<f64, u32, Eytzinger, VecOfArenas<f64, u32, 3, 32>, 3, 32>;
pub type Mut16 = KdTree<f64, u32, Eytzinger, VecOfArrays<f64, u32, 3, 16>, 3, 16>;
pub type Mut32 = KdTree<f64, u32, Eytzinger, VecOfArrays<f64, u32, 3, 32>, 3, 32>;

/// All points of a LAS file at their absolute coordinates (as the pipeline reads them).
pub fn read_las(path: &str) -> Points {
    let f = LasInput::open(std::path::Path::new(path)).expect("open scene");
    let h = f.header.clone();
    let rl = h.record_len as usize;
    let (mut x, mut y, mut z) = (Vec::new(), Vec::new(), Vec::new());
    f.for_each_block(|_, b| {
        for r in b.chunks_exact(rl) {
            let v = h.format.xyz(r);
            let p = [0, 1, 2].map(|a| v[a] as f64 * h.scale[a] + h.offset[a]);
            x.push(p[0]);
            y.push(p[1]);
            z.push(p[2]);
        }
        Ok(())
    })
    .expect("read scene");
    let n = x.len();
    Points::whole(x, y, z, (0..n as u64).map(PointId).collect())
}

/// Morton key of a point with 21 bits per axis over the box `[lo, hi]`.
pub fn morton_key(p: &[f64; 3], lo: &[f64; 3], hi: &[f64; 3]) -> u64 {
    fn spread(mut x: u64) -> u64 {
        x &= 0x1f_ffff;
        x = (x | (x << 32)) & 0x1f00000000ffff;
        x = (x | (x << 16)) & 0x1f0000ff0000ff;
        x = (x | (x << 8)) & 0x100f00f00f00f00f;
        x = (x | (x << 4)) & 0x10c30c30c30c30c3;
        (x | (x << 2)) & 0x1249249249249249
    }
    let q = |a: usize| (((p[a] - lo[a]) / (hi[a] - lo[a]).max(1e-300)) * 2097151.0) as u64;
    spread(q(0)) | (spread(q(1)) << 1) | (spread(q(2)) << 2)
}

/// The set's points as `[f64; 3]` in Morton order, with their indices in the set.
pub fn morton_sorted(c: &Points) -> (Vec<[f64; 3]>, Vec<u32>) {
    let pts: Vec<[f64; 3]> = (0..c.len()).map(|i| c.pos(i)).collect();
    let lo = pts
        .iter()
        .fold([f64::INFINITY; 3], |m, p| [0, 1, 2].map(|a| m[a].min(p[a])));
    let hi = pts.iter().fold([f64::NEG_INFINITY; 3], |m, p| {
        [0, 1, 2].map(|a| m[a].max(p[a]))
    });
    let mut keyed: Vec<(u64, u32)> = pts
        .par_iter()
        .enumerate()
        .map(|(i, p)| (morton_key(p, &lo, &hi), i as u32))
        .collect();
    keyed.par_sort_unstable();
    let perm: Vec<u32> = keyed.iter().map(|e| e.1).collect();
    (perm.iter().map(|&i| pts[i as usize]).collect(), perm)
}

/// Flat k-NN lists from a kiddo tree (`tree`), for points `pts` (Morton order):
/// `nearest_n(k + 1)`, SquaredEuclidean, sorted by distance as kiddo returns them, the
/// first result (the point itself, or a duplicate at distance 0) dropped; neighbour
/// items and squared distances written into preallocated n × k arrays, 4,096 queries
/// per rayon task, one reusable traversal scratch per task. kiddo's `execute` returns
/// a `Vec` per query: that allocation is the API's, and the only one per query.
#[macro_export]
macro_rules! kiddo_lists {
    ($tree:expr, $pts:expr, $k:expr, $idx:expr, $d2:expr) => {{
        use kiddo::SquaredEuclidean;
        use rayon::prelude::*;
        use std::num::NonZeroUsize;
        let tree = $tree;
        let k: usize = $k;
        let nk = NonZeroUsize::new(k + 1).unwrap();
        $idx.par_chunks_mut(4096 * k)
            .zip($d2.par_chunks_mut(4096 * k))
            .zip($pts.par_chunks(4096))
            .for_each(|((idx, d2), pts)| {
                let mut scratch = tree.create_scratch::<SquaredEuclidean<f64>>();
                for (j, p) in pts.iter().enumerate() {
                    let r = tree
                        .query(p)
                        .nearest_n::<SquaredEuclidean<f64>>(nk)
                        .with_scratch(&mut scratch)
                        .execute();
                    for (s, e) in r.iter().skip(1).enumerate() {
                        idx[j * k + s] = e.item;
                        d2[j * k + s] = e.distance;
                    }
                }
            });
    }};
}

/// Largest relative difference between the own tree's k-NN distances and kiddo's for
/// the same points (kiddo's lists map back through `perm`): the two searches must
/// agree on the distances (their tie orders differ: kiddo has no id tie-break).
pub fn max_rel_diff(own: &Knn, perm: &[u32], d2: &[f64], k: usize) -> f64 {
    perm.par_iter()
        .enumerate()
        .map(|(j, &i)| {
            let o = own.dists(i as usize);
            (0..k)
                .map(|s| {
                    let a = o[s];
                    let b = d2[j * k + s].sqrt();
                    (a - b).abs() / a.abs().max(1e-12)
                })
                .fold(0.0, f64::max)
        })
        .reduce(|| 0.0, f64::max)
}

/// What SOR needs from a kiddo tree, as `knn_summary` gives it: per point (Morton
/// order) the mean distance to the k neighbours after the first result, and the k-th
/// distance, into preallocated n-arrays; no n × k lists.
#[macro_export]
macro_rules! kiddo_summary {
    ($tree:expr, $pts:expr, $k:expr, $mean:expr, $kth:expr) => {{
        use kiddo::SquaredEuclidean;
        use rayon::prelude::*;
        use std::num::NonZeroUsize;
        let tree = $tree;
        let k: usize = $k;
        let nk = NonZeroUsize::new(k + 1).unwrap();
        $mean
            .par_chunks_mut(4096)
            .zip($kth.par_chunks_mut(4096))
            .zip($pts.par_chunks(4096))
            .for_each(|((mean, kth), pts)| {
                let mut scratch = tree.create_scratch::<SquaredEuclidean<f64>>();
                for (j, p) in pts.iter().enumerate() {
                    let r = tree
                        .query(p)
                        .nearest_n::<SquaredEuclidean<f64>>(nk)
                        .with_scratch(&mut scratch)
                        .execute();
                    let mut s = 0.0;
                    for e in r.iter().skip(1) {
                        s += e.distance.sqrt();
                    }
                    mean[j] = s / (r.len() - 1) as f64;
                    kth[j] = r.last().map(|e| e.distance.sqrt()).unwrap_or(f64::INFINITY);
                }
            });
    }};
}
