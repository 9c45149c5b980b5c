//! The k-NN floor: read a LAS/LAZ file, build one kiddo tree over all points, run one
//! k-nearest query per point (in parallel), nothing else. `pointsieve --method sor`
//! cannot be faster than this; the goal is to stay within 1.3× of it.
//!
//! Usage: `cargo run --release --example knn_floor -- FILE.las [k] [--sorted]`
//! (`--sorted` queries in Morton order of the points instead of file order).

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use pointsieve::io::las::LasInput;
use rayon::prelude::*;
use std::num::NonZeroUsize;
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let path = std::path::PathBuf::from(args.get(1).expect("usage: knn_floor FILE [k] [--sorted]"));
    let k: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(16);
    let sorted = args.iter().any(|a| a == "--sorted");
    let t0 = Instant::now();
    let f = LasInput::open(&path).expect("open");
    let h = f.header.clone();
    let mut pts: Vec<[f64; 3]> = Vec::with_capacity(h.count as usize);
    let rl = h.record_len as usize;
    f.for_each_block(|_, b| {
        for r in b.chunks_exact(rl) {
            let v = h.format.xyz(r);
            pts.push([0, 1, 2].map(|a| v[a] as f64 * h.scale[a] + h.offset[a] - h.bounds.0[a]));
        }
        Ok(())
    })
    .expect("read");
    let t_read = t0.elapsed();
    if sorted {
        let lo = pts
            .iter()
            .fold([f64::INFINITY; 3], |m, p| [0, 1, 2].map(|a| m[a].min(p[a])));
        let hi = pts.iter().fold([f64::NEG_INFINITY; 3], |m, p| {
            [0, 1, 2].map(|a| m[a].max(p[a]))
        });
        let key = |p: &[f64; 3]| {
            let q = |a: usize| (((p[a] - lo[a]) / (hi[a] - lo[a]).max(1e-9)) * 1023.0) as u64;
            let spread = |mut v: u64| {
                v &= 0x3ff;
                v = (v | (v << 16)) & 0x030000ff;
                v = (v | (v << 8)) & 0x0300f00f;
                v = (v | (v << 4)) & 0x030c30c3;
                (v | (v << 2)) & 0x09249249
            };
            spread(q(0)) | (spread(q(1)) << 1) | (spread(q(2)) << 2)
        };
        pts.par_sort_by_key(key);
    }
    let t1 = Instant::now();
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(&pts).expect("tree");
    let t_build = t1.elapsed();
    let t2 = Instant::now();
    let nk = NonZeroUsize::new(k + 1).unwrap();
    let sum: f64 = pts
        .par_iter()
        .map(|p| {
            let r = tree
                .query(p)
                .nearest_n::<SquaredEuclidean<f64>>(nk)
                .execute();
            r.last().map(|x| x.distance.sqrt()).unwrap_or(0.0)
        })
        .sum();
    let t_query = t2.elapsed();
    println!(
        "points {} k {k} sorted {sorted}: read {:.3}s build {:.3}s query {:.3}s total {:.3}s (mean k-th distance {:.4})",
        pts.len(),
        t_read.as_secs_f64(),
        t_build.as_secs_f64(),
        t_query.as_secs_f64(),
        t0.elapsed().as_secs_f64(),
        sum / pts.len().max(1) as f64
    );
}
