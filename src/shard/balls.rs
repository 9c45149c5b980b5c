//! Balls instead of a wider box (SOR): a shard step hands the engine its core box plus
//! a small halo (the *near* halo, about a k-th neighbour distance of the dense surface)
//! and, for each core point whose k nearest reach beyond that box (sparse noise, mostly),
//! every point within its k-th distance among the loaded points (an upper bound of the
//! true one). The step holds the points of a wider box (the plan's first halo) to
//! select them from, so no input is read again unless a ball leaves that box.
//!
//! Why: one noise point near a face used to widen the whole box to its k-th distance
//! (18 units on the 2M scene, against 0.3 for the surface), so small shards computed
//! 17 times their core. A ball holds about k points. Exactness is unchanged: a ball's
//! centre is certified only if its k-th distance among the points the engine got is
//! strictly inside its ball (`ShardView::ball`), and the box's points as before.

use super::step::Loaded;
use pointsieve_core::points::{Region, dist2};
use std::collections::HashMap;

/// Radii of the balls, by the global id of their centre.
pub(super) type Balls = HashMap<u64, f64>;

/// The points a shard step hands the engine, in global id order.
pub(super) struct Subset {
    pub(super) pos: Vec<[f64; 3]>,
    pub(super) gid: Vec<u64>,
    pub(super) core: Vec<bool>,
    /// By point: its ball's radius (0 for none).
    pub(super) ball: Vec<f64>,
}

/// Most cells of the index over the held points.
const MAX_CELLS: usize = 1 << 20;

/// The held points in `near` and in every ball about a held centre.
pub(super) fn select(l: &Loaded, near: &Region, balls: &Balls) -> Subset {
    let n = l.pos.len();
    let mut take: Vec<bool> = l.pos.iter().map(|&p| near.contains(p)).collect();
    // Each held point's ball radius, looked up once.
    let radius: Vec<Option<f64>> = l.gid.iter().map(|g| balls.get(g).copied()).collect();
    if radius.iter().any(Option::is_some) {
        let index = CellIndex::new(&l.pos);
        for (i, r) in radius
            .iter()
            .enumerate()
            .filter_map(|(i, r)| r.map(|r| (i, r)))
        {
            let c = l.pos[i];
            index.within(c, r, |j| {
                if dist2(c, l.pos[j]) <= r * r {
                    take[j] = true;
                }
            });
        }
    }
    let mut s = Subset {
        pos: Vec::new(),
        gid: Vec::new(),
        core: Vec::new(),
        ball: Vec::new(),
    };
    for i in (0..n).filter(|&i| take[i]) {
        s.pos.push(l.pos[i]);
        s.gid.push(l.gid[i]);
        s.core.push(l.core[i]);
        s.ball.push(radius[i].unwrap_or(0.0));
    }
    s
}

/// The held points binned in a uniform grid (compressed rows), for ball queries.
struct CellIndex {
    lo: [f64; 3],
    cell: f64,
    dims: [usize; 3],
    start: Vec<u32>,
    ids: Vec<u32>,
}

impl CellIndex {
    fn new(pos: &[[f64; 3]]) -> CellIndex {
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in pos {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let ext = [0, 1, 2].map(|a| (hi[a] - lo[a]).max(0.0));
        // About 8 points a cell, at most MAX_CELLS cells.
        let vol = (ext[0] * ext[1] * ext[2]).max(f64::MIN_POSITIVE);
        let want = (pos.len() / 8).clamp(1, MAX_CELLS) as f64;
        let mut cell = (vol / want)
            .cbrt()
            .max(ext.iter().cloned().fold(0.0, f64::max) * 1e-6);
        // NaN or 0 (one point, or every point at one place): any cell will do.
        if cell.is_nan() || cell <= 0.0 {
            cell = 1.0;
        }
        let mut dims = ext.map(|e| ((e / cell).floor() as usize + 1).max(1));
        while dims.iter().product::<usize>() > MAX_CELLS {
            cell *= 2.0;
            dims = ext.map(|e| ((e / cell).floor() as usize + 1).max(1));
        }
        let mut ix = CellIndex {
            lo,
            cell,
            dims,
            start: vec![0; dims.iter().product::<usize>() + 1],
            ids: vec![0; pos.len()],
        };
        let cells: Vec<usize> = pos.iter().map(|&p| ix.index(ix.coord(p))).collect();
        for &c in &cells {
            ix.start[c + 1] += 1;
        }
        for c in 0..ix.start.len() - 1 {
            ix.start[c + 1] += ix.start[c];
        }
        let mut at = ix.start.clone();
        for (i, &c) in cells.iter().enumerate() {
            ix.ids[at[c] as usize] = i as u32;
            at[c] += 1;
        }
        ix
    }

    fn coord(&self, p: [f64; 3]) -> [usize; 3] {
        [0, 1, 2]
            .map(|a| (((p[a] - self.lo[a]) / self.cell).max(0.0) as usize).min(self.dims[a] - 1))
    }

    fn index(&self, c: [usize; 3]) -> usize {
        (c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0]
    }

    /// Calls `f` with every point in the cells meeting the cube of half-edge `r` about `c`.
    fn within(&self, c: [f64; 3], r: f64, mut f: impl FnMut(usize)) {
        let a = self.coord(c.map(|v| v - r));
        let b = self.coord(c.map(|v| v + r));
        for z in a[2]..=b[2] {
            for y in a[1]..=b[1] {
                let row = self.index([0, y, z]);
                let (s, e) = (self.start[row + a[0]], self.start[row + b[0] + 1]);
                for &j in &self.ids[s as usize..e as usize] {
                    f(j as usize);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_index_finds_every_point_of_a_ball() {
        let pos: Vec<[f64; 3]> = (0..2000)
            .map(|i| {
                let t = i as f64;
                [(t * 0.37) % 10.0, (t * 0.91) % 7.0, (t * 0.13) % 3.0]
            })
            .collect();
        let ix = CellIndex::new(&pos);
        for (c, r) in [
            ([5.0, 3.0, 1.0], 1.5),
            ([0.0, 0.0, 0.0], 4.0),
            (pos[1234], 0.2), // about a point: never empty
        ] {
            let mut got = Vec::new();
            ix.within(c, r, |j| {
                if dist2(c, pos[j]) <= r * r {
                    got.push(j);
                }
            });
            got.sort();
            let want: Vec<usize> = (0..pos.len())
                .filter(|&j| dist2(c, pos[j]) <= r * r)
                .collect();
            assert_eq!(got, want);
            assert!(!want.is_empty());
        }
    }
}
