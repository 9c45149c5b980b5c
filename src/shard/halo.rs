//! A first halo per shard from the plan's cell counts, large enough that no core point's
//! k nearest of the first pass lie beyond it, so that a step seldom computes a pass only
//! to find it must reload wider.
//!
//! For a cell, the smallest ring R of cells around it (Chebyshev distance in cells)
//! holding k + 1 points bounds the k-th neighbour distance of every point in it by
//! (R + 1)·cell·√3: each of those points is less than R + 1 cells away on every axis. A
//! core point `depth` whole cells inside its shard's nearest inner face then reaches at
//! most that bound minus depth·cell beyond it. Only speed depends on the halo (a step
//! whose points reach further still widens it), so a cell whose ring would be too wide
//! to search cheaply simply gives no bound.

use pointsieve_engine::store::Grid;

use super::PlanShard;

/// Widest ring searched for a cell's k + 1 points.
const MAX_RING: usize = 6;

/// The first halo of each shard: the bound described in the module documentation
/// (times `reach`, the lists' hops a value depends on), at least `floor`; `floor` for a
/// shard holding a cell without a bound.
pub(super) fn first_halos(
    grid: &Grid,
    counts: &[u64],
    shards: &[PlanShard],
    k: usize,
    reach: f64,
    floor: f64,
) -> Vec<f64> {
    shards
        .iter()
        .map(|sh| shard_halo(grid, counts, sh, k, reach).map_or(floor, |h| h.max(floor)))
        .collect()
}

fn shard_halo(grid: &Grid, counts: &[u64], sh: &PlanShard, k: usize, reach: f64) -> Option<f64> {
    let d = grid.dims;
    let mut halo = 0.0f64;
    for z in sh.lo[2]..sh.hi[2] {
        for y in sh.lo[1]..sh.hi[1] {
            for x in sh.lo[0]..sh.hi[0] {
                let c = [x, y, z];
                if counts[grid.index(c)] == 0 {
                    continue;
                }
                // Whole cells between the cell and the nearest inner face (faces on the
                // grid's border are open: nothing lies beyond them).
                let depth = (0..3)
                    .flat_map(|a| {
                        let lo = (sh.lo[a] > 0).then(|| c[a] - sh.lo[a]);
                        let hi = (sh.hi[a] < d[a]).then(|| sh.hi[a] - 1 - c[a]);
                        lo.into_iter().chain(hi)
                    })
                    .min();
                let Some(depth) = depth else { continue };
                let r = ring(grid, counts, c, k as u64 + 1)?;
                let reach_out = (r + 1) as f64 * grid.cell * 3f64.sqrt() * reach;
                halo = halo.max(reach_out - depth as f64 * grid.cell);
            }
        }
    }
    Some(halo * 1.01)
}

/// The smallest ring around cell `c` whose cells hold `want` points, up to [`MAX_RING`].
fn ring(grid: &Grid, counts: &[u64], c: [usize; 3], want: u64) -> Option<usize> {
    let d = grid.dims;
    let mut have = 0u64;
    for r in 0..=MAX_RING {
        // The shell at Chebyshev distance exactly r.
        let lo = c.map(|v| v.saturating_sub(r));
        let hi = [0, 1, 2].map(|a| (c[a] + r).min(d[a] - 1));
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                for x in lo[0]..=hi[0] {
                    let q = [x, y, z];
                    let cheb = (0..3).map(|a| q[a].abs_diff(c[a])).max().unwrap_or(0);
                    if cheb == r {
                        have += counts[grid.index(q)];
                    }
                }
            }
        }
        if have >= want {
            return Some(r);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(dims: [usize; 3]) -> Grid {
        Grid {
            lo: [0.0; 3],
            extent: dims.map(|v| v as f64),
            cell: 1.0,
            dims,
        }
    }

    #[test]
    fn a_dense_cell_needs_no_ring_and_a_sparse_one_does() {
        let g = grid([5, 5, 1]);
        let mut counts = vec![0u64; 25];
        counts[g.index([2, 2, 0])] = 11;
        assert_eq!(ring(&g, &counts, [2, 2, 0], 11), Some(0));
        counts[g.index([2, 2, 0])] = 1;
        counts[g.index([4, 4, 0])] = 10;
        assert_eq!(ring(&g, &counts, [2, 2, 0], 11), Some(2));
        assert_eq!(ring(&g, &counts, [2, 2, 0], 12), None);
    }

    #[test]
    fn halo_is_the_bound_less_the_depth_and_open_faces_need_none() {
        let g = grid([4, 1, 1]);
        let counts = vec![20u64; 4];
        let left = PlanShard {
            lo: [0, 0, 0],
            hi: [2, 1, 1],
            points: 40,
            halo: 0.0,
        };
        // Cell 1 touches the inner face at x = 2: (0 + 1)·√3 − 0; cell 0 is one deeper.
        let h = shard_halo(&g, &counts, &left, 10, 1.0).unwrap();
        assert!((h - 3f64.sqrt() * 1.01).abs() < 1e-12, "{h}");
        let all = PlanShard {
            lo: [0, 0, 0],
            hi: [4, 1, 1],
            points: 80,
            halo: 0.0,
        };
        assert_eq!(shard_halo(&g, &counts, &all, 10, 1.0), Some(0.0));
        assert_eq!(first_halos(&g, &counts, &[all], 10, 1.0, 0.5), vec![0.5]);
    }
}
