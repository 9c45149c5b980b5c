//! The binned point store: every participating point once, in grid-cell order.
//!
//! After ingest, coordinates are kept as f64 about one global origin (the cloud's
//! minimum corner) together with their global ids, sorted by cell of a uniform grid.
//! A chunk (core cells plus a halo box) is then a set of contiguous runs of the
//! store, and an exact k-NN for a single point is a ring search over cells. The
//! arrays live on the heap for small clouds and in memory-mapped scratch files for
//! large ones, so their size does not count against the heap budget.

use crate::Slot;
use crate::chunk::Chunk;
use crate::scratch::{Scratch, ScratchVec};
use pointsieve_core::Result;
use pointsieve_core::ids::{PointId, PointState};
use pointsieve_core::points::{Region, dist2};
use rayon::prelude::*;

/// A uniform grid of cubic cells over the cloud's bounds (global coordinates).
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    /// Lower corner of the bounds in global coordinates: 0 for a whole cloud; a shard of
    /// a sharded run bins its loaded points over their own bounds, in the same frame.
    pub lo: [f64; 3],
    /// Upper corner of the bounds in global coordinates.
    pub extent: [f64; 3],
    /// Cell edge length.
    pub cell: f64,
    /// Cells per axis.
    pub dims: [usize; 3],
}

impl Grid {
    /// About `target` cells over `extent`; flat axes get one cell.
    pub fn new(extent: [f64; 3], target: usize) -> Grid {
        let target = target.max(1) as f64;
        let mut live: Vec<usize> = (0..3).filter(|&a| extent[a] > 0.0).collect();
        let mut cell = 1.0;
        loop {
            if live.is_empty() {
                break;
            }
            let prod: f64 = live.iter().map(|&a| extent[a]).product();
            cell = (prod / target).powf(1.0 / live.len() as f64);
            let before = live.len();
            live.retain(|&a| extent[a] >= cell);
            if live.len() == before {
                break;
            }
        }
        if !(cell.is_finite() && cell > 0.0) {
            cell = 1.0;
        }
        let dims = [0, 1, 2].map(|a| ((extent[a] / cell).floor() as usize + 1).clamp(1, 1 << 20));
        Grid {
            lo: [0.0; 3],
            extent,
            cell,
            dims,
        }
    }

    /// About `target` cells over the box `[lo, hi]` (global coordinates).
    pub fn over(lo: [f64; 3], hi: [f64; 3], target: usize) -> Grid {
        let mut g = Grid::new([0, 1, 2].map(|a| (hi[a] - lo[a]).max(0.0)), target);
        g.lo = lo;
        g.extent = hi;
        g
    }

    /// Global coordinate of the lower face of cell `c` on axis `a`.
    #[inline]
    pub fn face(&self, a: usize, c: usize) -> f64 {
        self.lo[a] + c as f64 * self.cell
    }

    /// Total number of cells.
    pub fn cells(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// Cell coordinate of a value on axis `a` (clamped into the grid).
    #[inline]
    pub fn coord(&self, a: usize, v: f64) -> usize {
        // `v - 0.0` is `v`: a whole cloud's grid bins as it did before grids had a corner.
        let c = ((v - self.lo[a]) / self.cell).floor();
        if c <= 0.0 {
            0
        } else {
            (c as usize).min(self.dims[a] - 1)
        }
    }

    /// Linear index of a cell (x fastest, so x-runs are contiguous in the store).
    #[inline]
    pub fn index(&self, c: [usize; 3]) -> usize {
        (c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0]
    }

    /// Linear cell index of a point.
    #[inline]
    pub fn cell_of(&self, p: [f64; 3]) -> usize {
        self.index([
            self.coord(0, p[0]),
            self.coord(1, p[1]),
            self.coord(2, p[2]),
        ])
    }
}

/// Store bytes one window of the scatter in [`Store::build`] writes: small enough that
/// the windows being filled (one a thread) stay a small part of the page cache, whose
/// dirty pages the kernel starts writing back at about a tenth of RAM. At 300M points,
/// windows of 2 GiB two at a time placed a point in 1.4-1.8 µs (scatter 246 s), 256 MiB
/// ones in 96 s; a serial 2 GiB window ran with 200-360 MB/s written back. Each window
/// reads the cell array again (4 bytes a point).
const SCATTER_WINDOW_BYTES: usize = 256 << 20;

/// The participating points binned by cell.
pub struct Store {
    /// The grid.
    pub grid: Grid,
    /// `start[c]..start[c+1]`: the store slots of cell c. A mapped scratch array beyond
    /// 1 MiB (up to 2^24 cells, 128 MB: on the heap it made the heap grow with the
    /// cloud, 23 MB at 2M points and 38 MB at 300M with SOR).
    start: ScratchVec<u64>,
    x: ScratchVec<f64>,
    y: ScratchVec<f64>,
    z: ScratchVec<f64>,
    id: IdVec,
}

/// The global ids by slot as kept: u32 when every id of the run is below `u32::MAX`
/// (ids are record numbers, so the point count decides at build time: 4 bytes a point
/// less), u64 otherwise.
enum IdVec {
    Narrow(ScratchVec<u32>),
    Wide(ScratchVec<PointId>),
}

/// The global ids by slot ([`Store::ids`]). [`Ids::get`] reads one; a loop over many
/// matches the width once and runs on the typed slice (both are [`StoredId`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Ids<'a> {
    /// Every id of the run is below `u32::MAX`.
    Narrow(&'a [u32]),
    /// Some id is not.
    Wide(&'a [PointId]),
}

/// A global id as the store keeps it.
pub trait StoredId: Copy + Send + Sync {
    /// The id.
    fn id(self) -> PointId;
    /// The id of record `g` (which must fit).
    fn of_index(g: usize) -> Self;
}

impl StoredId for u32 {
    #[inline]
    fn id(self) -> PointId {
        PointId(self as u64)
    }
    #[inline]
    fn of_index(g: usize) -> u32 {
        g as u32
    }
}

impl StoredId for PointId {
    #[inline]
    fn id(self) -> PointId {
        self
    }
    #[inline]
    fn of_index(g: usize) -> PointId {
        PointId(g as u64)
    }
}

/// Runs `$body` with `$v` bound to the typed slice of an [`Ids`] (`&[u32]` or
/// `&[PointId]`, read with `StoredId::id`): the width is matched once, not per element.
macro_rules! with_ids {
    ($ids:expr, $v:ident => $body:expr) => {
        match $ids {
            $crate::store::Ids::Narrow($v) => $body,
            $crate::store::Ids::Wide($v) => $body,
        }
    };
}
pub(crate) use with_ids;

impl<'a> Ids<'a> {
    /// The id of slot `s`.
    #[inline]
    pub fn get(&self, s: usize) -> PointId {
        match self {
            Ids::Narrow(v) => PointId(v[s] as u64),
            Ids::Wide(v) => v[s],
        }
    }

    /// Number of slots.
    pub fn len(&self) -> usize {
        with_ids!(self, v => v.len())
    }

    /// True if there is no slot.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The ids in slot order.
    pub fn iter(&self) -> IdIter<'a> {
        match *self {
            Ids::Narrow(v) => IdIter::Narrow(v.iter()),
            Ids::Wide(v) => IdIter::Wide(v.iter()),
        }
    }
}

/// The ids of an [`Ids`] in slot order ([`Ids::iter`]; `fold`, and so `for_each`,
/// `count` and `sum`, match the width once).
#[derive(Debug, Clone)]
pub enum IdIter<'a> {
    /// Over u32 ids.
    Narrow(std::slice::Iter<'a, u32>),
    /// Over u64 ids.
    Wide(std::slice::Iter<'a, PointId>),
}

impl Iterator for IdIter<'_> {
    type Item = PointId;

    #[inline]
    fn next(&mut self) -> Option<PointId> {
        match self {
            IdIter::Narrow(i) => i.next().map(|&g| g.id()),
            IdIter::Wide(i) => i.next().copied(),
        }
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        match self {
            IdIter::Narrow(i) => i.size_hint(),
            IdIter::Wide(i) => i.size_hint(),
        }
    }

    fn fold<B, F: FnMut(B, PointId) -> B>(self, init: B, f: F) -> B {
        match self {
            IdIter::Narrow(i) => i.map(|&g| g.id()).fold(init, f),
            IdIter::Wide(i) => i.copied().fold(init, f),
        }
    }
}

impl ExactSizeIterator for IdIter<'_> {}

/// An axis-aligned block of cells, half-open `[lo, hi)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CellBox {
    /// First cell per axis.
    pub lo: [usize; 3],
    /// One past the last cell per axis.
    pub hi: [usize; 3],
}

impl Store {
    /// Bins the points `pos(gid)` that take part (`state[gid]` is not ignored).
    pub fn build(
        grid: Grid,
        n: usize,
        pos: impl Fn(usize) -> [f64; 3] + Sync,
        state: &[PointState],
        scratch: &Scratch,
    ) -> Result<Store> {
        let wide = n > u32::MAX as usize;
        let id_bytes = if wide { 8 } else { 4 };
        let window = SCATTER_WINDOW_BYTES / (24 + id_bytes);
        Store::build_with(grid, n, pos, state, scratch, wide, window)
    }

    /// [`Store::build`], its ids kept as u64 if `wide` (they must be if n > `u32::MAX`;
    /// tests ask for it at any n), writing windows of at most `window` slots (or one
    /// cell).
    ///
    /// A counting sort by cell: one pass counts each cell's points and notes each point's
    /// cell (in parallel, a count array per block of ids), a second scatters them. The
    /// scatter is split into windows of whole cells, each a contiguous range of slots
    /// that one task fills by reading every point's cell and placing those of its cells:
    /// one scatter over a store bigger than the page cache left to it wrote random pages
    /// of all of it (300M points: 9.6 GB of store beside 7.2 GB of coordinates, 353 s),
    /// and windows side by side use every core. A cell's points take its slots in id
    /// order, so the slots are the same for any window and thread count.
    pub(crate) fn build_with(
        grid: Grid,
        n: usize,
        pos: impl Fn(usize) -> [f64; 3] + Sync,
        state: &[PointState],
        scratch: &Scratch,
        wide: bool,
        window: usize,
    ) -> Result<Store> {
        assert!(
            wide || n <= u32::MAX as usize,
            "ids beyond u32 need wide ids"
        );
        let cells = grid.cells();
        if cells >= u32::MAX as usize {
            return Err(pointsieve_core::Error::Internal(format!(
                "a grid of {cells} cells is too fine to bin"
            )));
        }
        let threads = rayon::current_num_threads().max(1);
        let mut start_v = scratch.alloc_mapped::<u64>(cells + 1, "store-cells.bin")?;
        let start = start_v.as_mut_slice();
        // Each point's cell (u32::MAX: takes no part), so that the scatter's windows read
        // 4 bytes a point instead of decoding every point again.
        let mut cell_v = scratch.alloc_mapped::<u32>(n, "store-cell-of.bin")?;
        let cell_of = cell_v.as_mut_slice();
        count_cells(&grid, &pos, state, threads, start, cell_of, scratch)?;
        let cell_of = &*cell_of;
        for c in 0..cells {
            start[c + 1] += start[c];
        }
        let start = &*start;
        let m = start[cells] as usize;
        let mut x = scratch.alloc::<f64>(m, "store-x.bin")?;
        let mut y = scratch.alloc::<f64>(m, "store-y.bin")?;
        let mut z = scratch.alloc::<f64>(m, "store-z.bin")?;
        // Ids are record numbers below n.
        let mut id = if wide {
            IdVec::Wide(scratch.alloc::<PointId>(m, "store-id.bin")?)
        } else {
            IdVec::Narrow(scratch.alloc::<u32>(m, "store-id.bin")?)
        };
        // At least one window a thread, so that a store within one window still uses
        // every core.
        let window = window.min(m.div_ceil(threads)).max(1);
        let windows = cell_windows(start, window);
        let axes = [x.as_mut_slice(), y.as_mut_slice(), z.as_mut_slice()];
        let cx = PlaceCx {
            start,
            cell_of,
            pos: &pos,
            scratch,
        };
        match &mut id {
            IdVec::Narrow(v) => cx.place_all(&windows, axes, v.as_mut_slice())?,
            IdVec::Wide(v) => cx.place_all(&windows, axes, v.as_mut_slice())?,
        }
        drop(cell_v);
        Ok(Store {
            grid,
            start: start_v,
            x,
            y,
            z,
            id,
        })
    }

    /// Coordinates by slot, per axis.
    pub fn axes(&self) -> [&[f64]; 3] {
        [self.x.as_slice(), self.y.as_slice(), self.z.as_slice()]
    }

    /// Global id by slot.
    pub fn ids(&self) -> Ids<'_> {
        match &self.id {
            IdVec::Narrow(v) => Ids::Narrow(v.as_slice()),
            IdVec::Wide(v) => Ids::Wide(v.as_slice()),
        }
    }

    /// Number of stored points.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True if no point takes part.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Points in cell c.
    pub fn cell_count(&self, c: usize) -> u64 {
        let start = self.start.as_slice();
        start[c + 1] - start[c]
    }

    /// Heap bytes held.
    pub fn heap_bytes(&self) -> usize {
        self.start.heap_bytes()
            + self.x.heap_bytes()
            + self.y.heap_bytes()
            + self.z.heap_bytes()
            + match &self.id {
                IdVec::Narrow(v) => v.heap_bytes(),
                IdVec::Wide(v) => v.heap_bytes(),
            }
    }

    /// The store slots of the cells in `b`, as one contiguous run per (y, z) row of
    /// cells (cells are stored x fastest).
    pub fn runs(&self, b: CellBox) -> impl Iterator<Item = std::ops::Range<usize>> + '_ {
        let g = &self.grid;
        let rows =
            (b.lo[2]..b.hi[2]).flat_map(move |cz| (b.lo[1]..b.hi[1]).map(move |cy| (cy, cz)));
        rows.filter(move |_| b.lo[0] < b.hi[0])
            .map(move |(cy, cz)| {
                let start = self.start.as_slice();
                start[g.index([b.lo[0], cy, cz])] as usize
                    ..start[g.index([b.hi[0] - 1, cy, cz]) + 1] as usize
            })
    }

    /// Points in the cells of `b`.
    fn count(&self, b: CellBox) -> u64 {
        self.runs(b).map(|r| r.len() as u64).sum()
    }

    /// True if `pred(slot)` holds for some slot in the cells of `b`.
    pub fn any_in_core(&self, b: &CellBox, pred: impl Fn(usize) -> bool) -> bool {
        self.runs(*b).any(|mut r| r.any(&pred))
    }

    /// Calls `f(slot)` for every store slot in cells overlapping `[lo, hi]`.
    fn for_slots_in_box(&self, lo: [f64; 3], hi: [f64; 3], mut f: impl FnMut(usize)) {
        let g = &self.grid;
        let cells = CellBox {
            lo: [0, 1, 2].map(|a| g.coord(a, lo[a])),
            hi: [0, 1, 2].map(|a| g.coord(a, hi[a]) + 1),
        };
        self.runs(cells).flatten().for_each(&mut f);
    }

    /// Loads the alive points of the core cells plus every alive point within `halo`
    /// of the core box. Core membership is by cell, so each point is core exactly once.
    pub fn load(&self, core: CellBox, halo: f64, state: &[PointState]) -> Chunk {
        let g = &self.grid;
        let lo = [0, 1, 2].map(|a| g.face(a, core.lo[a]) - halo);
        let hi = [0, 1, 2].map(|a| g.face(a, core.hi[a]) + halo);
        let mut chunk = Chunk::with_region(Region::new(lo, hi, g.lo, g.extent));
        let (xs, ys, zs) = (self.x.as_slice(), self.y.as_slice(), self.z.as_slice());
        with_ids!(self.ids(), ids => self.for_slots_in_box(lo, hi, |s| {
            // Position first: the state lookup is a random access, and most points of
            // the halo cells lie outside the box.
            let p = [xs[s], ys[s], zs[s]];
            if !chunk.region.contains(p) {
                return;
            }
            let gid = ids[s].id();
            if state[gid.index()].is_alive() {
                let c = [g.coord(0, p[0]), g.coord(1, p[1]), g.coord(2, p[2])];
                let is_core = (0..3).all(|a| c[a] >= core.lo[a] && c[a] < core.hi[a]);
                chunk.push(p, gid, Slot(s as u32), is_core);
            }
        }));
        chunk
    }

    /// Loads the alive points inside `[lo, hi]`; the `targets` are made core and pinned
    /// (their exact k-NN is known to lie inside the box), and added if outside it.
    /// `targets` must be sorted by id.
    pub fn load_box(
        &self,
        lo: [f64; 3],
        hi: [f64; 3],
        state: &[PointState],
        targets: &[(PointId, [f64; 3])],
    ) -> Chunk {
        let g = &self.grid;
        let mut chunk = Chunk::with_region(Region::new(lo, hi, g.lo, g.extent));
        let (xs, ys, zs, ids) = (
            self.x.as_slice(),
            self.y.as_slice(),
            self.z.as_slice(),
            self.ids(),
        );
        let mut found = vec![false; targets.len()];
        self.for_slots_in_box(lo, hi, |s| {
            let p = [xs[s], ys[s], zs[s]];
            if !chunk.region.contains(p) {
                return;
            }
            let gid = ids.get(s);
            if state[gid.index()].is_alive() {
                let t = targets.binary_search_by_key(&gid, |t| t.0).ok();
                chunk.push(p, gid, Slot(s as u32), t.is_some());
                if let Some(t) = t {
                    found[t] = true;
                    *chunk.pinned.last_mut().unwrap() = true;
                }
            }
        });
        for (t, &f) in targets.iter().zip(&found) {
            if !f {
                chunk.push(t.1, t.0, Slot::NONE, true);
                *chunk.pinned.last_mut().unwrap() = true;
            }
        }
        chunk
    }

    /// Exact k-NN of the point `gid` at `p` over all alive points, ordered by
    /// (distance, id). Returns (squared distance, id, slot).
    ///
    /// `reach` is an upper bound of the k-th distance, or infinity: a chunk's list of
    /// k alive points is one, since the true k nearest can only be nearer. With a bound,
    /// only the cells within it are read; without one (or when it spans many cells), a
    /// ring search over grid cells grows until it is certain. A `reach` that is only a
    /// guess also gives the exact list: when fewer than k points lie within it, the ring
    /// search runs after all.
    pub fn knn_exact(
        &self,
        p: [f64; 3],
        gid: PointId,
        k: usize,
        state: &[PointState],
        reach: f64,
    ) -> Vec<(f64, PointId, Slot)> {
        let mut best: Vec<(f64, PointId, Slot)> = Vec::with_capacity(k + 1);
        if k == 0 {
            return best;
        }
        if reach.is_finite() && self.ball_search(p, gid, k, state, reach, &mut best) == Some(true) {
            return best;
        }
        // No bound, one that spans many cells, or a guess that fell short (a direct
        // search's hint): search unbounded.
        best.clear();
        if !self.ring_search(p, gid, k, state, true, &mut best) {
            best.clear();
            self.ring_search(p, gid, k, state, false, &mut best);
        }
        best
    }

    /// The alive points within `reach` of `p` (see [`Store::knn_exact`]) offered to
    /// `best`, if the cells within it are at most [`BOUNDED_CELLS`] (else `None`, and
    /// nothing offered). True when `best` then holds k points: every point within the
    /// bound was seen, so these are the k nearest.
    fn ball_search(
        &self,
        p: [f64; 3],
        gid: PointId,
        k: usize,
        state: &[PointState],
        reach: f64,
        best: &mut Vec<(f64, PointId, Slot)>,
    ) -> Option<bool> {
        let g = &self.grid;
        // Squared bound a little above the chunk's own squared distance (`reach` is
        // its rounded square root); the box a little wider than that.
        let bound2 = reach * reach * (1.0 + 1e-9);
        let b = reach * (1.0 + 1e-6) + 1e-9 * g.cell;
        let cells = CellBox {
            lo: [0, 1, 2].map(|a| g.coord(a, p[a] - b)),
            hi: [0, 1, 2].map(|a| g.coord(a, p[a] + b) + 1),
        };
        let n_cells: usize = (0..3).map(|a| cells.hi[a] - cells.lo[a]).product();
        if n_cells > BOUNDED_CELLS {
            return None;
        }
        self.offer_ball(cells, p, gid, k, state, bound2, best);
        Some(best.len() == k)
    }

    /// The k nearest alive points of `p` into `best` (empty on entry), by rings of grid
    /// cells about its cell until no unvisited cell can hold a nearer one. With
    /// `shortcut`, once the rings hold k points but are not yet certain, the search
    /// ends as a [`Store::ball_search`] within the k-th distance found (an upper bound
    /// of the true one), which reads fewer cells than the next ring; false if that
    /// fell short (it cannot, but then `best` is to be cleared and searched again
    /// without it).
    fn ring_search(
        &self,
        p: [f64; 3],
        gid: PointId,
        k: usize,
        state: &[PointState],
        shortcut: bool,
        best: &mut Vec<(f64, PointId, Slot)>,
    ) -> bool {
        let g = &self.grid;
        let c = [g.coord(0, p[0]), g.coord(1, p[1]), g.coord(2, p[2])];
        let max_r = g.dims.iter().copied().max().unwrap_or(1);
        for r in 0..=max_r {
            // Cells at Chebyshev distance exactly r from c.
            let lo = [0, 1, 2].map(|a| c[a].saturating_sub(r));
            let hi = [0, 1, 2].map(|a| (c[a] + r).min(g.dims[a] - 1));
            for cz in lo[2]..=hi[2] {
                for cy in lo[1]..=hi[1] {
                    for cx in lo[0]..=hi[0] {
                        let ring = [cx, cy, cz]
                            .iter()
                            .zip(&c)
                            .map(|(&q, &o)| q.abs_diff(o))
                            .max()
                            .unwrap();
                        if ring != r {
                            continue;
                        }
                        let ci = g.index([cx, cy, cz]);
                        let slots = self.start.as_slice()[ci] as usize
                            ..self.start.as_slice()[ci + 1] as usize;
                        self.offer_slots(slots, p, gid, k, state, f64::INFINITY, best);
                    }
                }
            }
            if best.len() == k {
                // Every unvisited cell is at least this far from p.
                let mut reach = f64::INFINITY;
                for a in 0..3 {
                    if c[a] > r {
                        reach = reach.min(p[a] - g.face(a, c[a] - r));
                    }
                    if c[a] + r + 1 < g.dims[a] {
                        reach = reach.min(g.face(a, c[a] + r + 1) - p[a]);
                    }
                }
                let kth = best[k - 1].0.sqrt();
                if reach.is_infinite() || kth < reach * (1.0 - 1e-9) {
                    break;
                }
                if shortcut {
                    let mut ball = Vec::with_capacity(k + 1);
                    match self.ball_search(p, gid, k, state, kth, &mut ball) {
                        Some(true) => {
                            *best = ball;
                            return true;
                        }
                        // Short within a true bound: not possible, but never wrong.
                        Some(false) => return false,
                        None => {}
                    }
                }
            }
        }
        true
    }

    /// Offers the alive points of the cells of `cells` (at most [`BOUNDED_CELLS`]) that
    /// may lie within squared distance `bound2` of `p` (see [`Store::offer_slots`]): a
    /// row of cells is read only over the x-cells that its y and z gaps to `p` leave
    /// within the bound. The rows are read nearest first, and once `best` is full its
    /// last distance is the bound: the list fills with near points, and the far rows
    /// are trimmed to it or skipped. Skipping cells changes nothing: their points would
    /// fail the bound in `offer_slots`.
    #[allow(clippy::too_many_arguments)]
    fn offer_ball(
        &self,
        cells: CellBox,
        p: [f64; 3],
        gid: PointId,
        k: usize,
        state: &[PointState],
        bound2: f64,
        best: &mut Vec<(f64, PointId, Slot)>,
    ) {
        let g = &self.grid;
        let start = self.start.as_slice();
        // A lower bound of |p[a] - v| for any v binned in cell c: the gap to the cell's
        // faces less a margin far above the rounding of the binning (edge cells are
        // open outwards, as the binning clamps into them).
        let margin = 1e-6 * g.cell;
        let gap = |a: usize, c: usize| {
            let below = if c > 0 { g.face(a, c) - p[a] } else { 0.0 };
            let above = if c + 1 < g.dims[a] {
                p[a] - g.face(a, c + 1)
            } else {
                0.0
            };
            (below.max(above) - margin).max(0.0)
        };
        // The rows within the bound, by their squared y-z gap (a row is a cell's y and
        // z; at most BOUNDED_CELLS of them, on the stack).
        let mut rows = [(0f64, 0u32, 0u32); BOUNDED_CELLS];
        let mut n = 0;
        for cz in cells.lo[2]..cells.hi[2] {
            let gz = gap(2, cz);
            for cy in cells.lo[1]..cells.hi[1] {
                let gy = gap(1, cy);
                let g2 = gy * gy + gz * gz;
                if g2 <= bound2 {
                    rows[n] = (g2, cy as u32, cz as u32);
                    n += 1;
                }
            }
        }
        let rows = &mut rows[..n];
        rows.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        for &(g2, cy, cz) in rows.iter() {
            let lim = if best.len() == k {
                best[k - 1].0.min(bound2)
            } else {
                bound2
            };
            let rest = lim - g2;
            if rest < 0.0 {
                // The rows after it are farther still.
                break;
            }
            let (cy, cz) = (cy as usize, cz as usize);
            let rx = rest.sqrt() * (1.0 + 1e-6) + margin;
            let lo = g.coord(0, p[0] - rx).max(cells.lo[0]);
            let hi = (g.coord(0, p[0] + rx) + 1).min(cells.hi[0]);
            if lo < hi {
                let slots = start[g.index([lo, cy, cz])] as usize
                    ..start[g.index([hi - 1, cy, cz]) + 1] as usize;
                self.offer_slots(slots, p, gid, k, state, bound2, best);
            }
        }
    }

    /// Offers the alive points of store `slots` (other than `gid`, within squared
    /// distance `bound2`) to the sorted list `best` of the k nearest.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn offer_slots(
        &self,
        slots: std::ops::Range<usize>,
        p: [f64; 3],
        gid: PointId,
        k: usize,
        state: &[PointState],
        bound2: f64,
        best: &mut Vec<(f64, PointId, Slot)>,
    ) {
        /// Distances computed together (a loop the compiler vectorises) before the
        /// rare candidates are offered.
        const BATCH: usize = 16;
        let mut base = slots.start;
        let xs = &self.x.as_slice()[slots.clone()];
        let ys = &self.y.as_slice()[slots.clone()];
        let zs = &self.z.as_slice()[slots];
        // Nothing beyond the list's last distance can enter a full list.
        let mut lim = if best.len() == k {
            best[k - 1].0.min(bound2)
        } else {
            bound2
        };
        let mut d = [0f64; BATCH];
        with_ids!(self.ids(), ids => {
            for ((xb, yb), zb) in xs.chunks(BATCH).zip(ys.chunks(BATCH)).zip(zs.chunks(BATCH)) {
                let m = xb.len();
                for j in 0..m {
                    d[j] = dist2(p, [xb[j], yb[j], zb[j]]);
                }
                for (j, &dj) in d[..m].iter().enumerate() {
                    if dj > lim {
                        continue;
                    }
                    let s = base + j;
                    let id = ids[s].id();
                    if best.len() == k {
                        let w = best[k - 1];
                        if (dj, id) >= (w.0, w.1) {
                            continue;
                        }
                    }
                    // The state lookup is a random access: only for the few candidates
                    // that could enter the list.
                    if id == gid || !state[id.index()].is_alive() {
                        continue;
                    }
                    if best.len() == k {
                        best.pop();
                    }
                    let at = best.partition_point(|b| (b.0, b.1) < (dj, id));
                    best.insert(at, (dj, id, Slot(s as u32)));
                    if best.len() == k {
                        lim = best[k - 1].0.min(bound2);
                    }
                }
                base += m;
            }
        });
    }
}

/// Counts the points that take part in each cell into `out[c + 1]` (`out` holds
/// `cells + 1` zeros) and writes each point's cell into `cell_of` (by id; `u32::MAX`
/// for a point that takes no part). Blocks of ids are counted in parallel, each into
/// its own array (scratch, beyond the first block), and summed.
fn count_cells(
    grid: &Grid,
    pos: &(impl Fn(usize) -> [f64; 3] + Sync),
    state: &[PointState],
    threads: usize,
    out: &mut [u64],
    cell_of: &mut [u32],
    scratch: &Scratch,
) -> Result<()> {
    let n = cell_of.len();
    let count = |first: usize, cells_of: &mut [u32], counts: &mut [u64]| {
        for (i, co) in cells_of.iter_mut().enumerate() {
            let g = first + i;
            *co = if state[g].takes_part() {
                let c = grid.cell_of(pos(g));
                counts[c] += 1;
                c as u32
            } else {
                u32::MAX
            };
        }
    };
    // Blocks of at least 2^16 ids: a count array per block costs 8 bytes a cell.
    let blocks = threads.min(n.div_ceil(1 << 16)).max(1);
    let per = n.div_ceil(blocks).max(1);
    let cells = grid.cells();
    let (first, rest) = out.split_at_mut(1);
    debug_assert_eq!(first, [0]);
    let mut extra = (1..blocks)
        .map(|b| scratch.alloc_mapped::<u64>(cells, &format!("store-count-{b}.bin")))
        .collect::<Result<Vec<_>>>()?;
    let mut parts = cell_of.chunks_mut(per);
    let head = parts.next().unwrap_or_default();
    rayon::scope(|sc| {
        for (b, (counts, part)) in extra.iter_mut().zip(parts).enumerate() {
            sc.spawn(move |_| count((b + 1) * per, part, counts.as_mut_slice()));
        }
        count(0, head, rest);
    });
    for counts in &extra {
        for (o, &c) in rest.iter_mut().zip(counts.as_slice()) {
            *o += c;
        }
    }
    Ok(())
}

/// The windows of the scatter: consecutive ranges of whole cells holding at most
/// `window` slots each (or a single cell that holds more).
fn cell_windows(start: &[u64], window: usize) -> Vec<std::ops::Range<usize>> {
    let cells = start.len() - 1;
    let mut out = Vec::new();
    let mut lo = 0;
    while lo < cells {
        let mut hi = lo + 1;
        while hi < cells && (start[hi + 1] - start[lo]) as usize <= window {
            hi += 1;
        }
        out.push(lo..hi);
        lo = hi;
    }
    out
}

/// What the scatter of [`Store::build`] reads: each cell's first slot, each point's
/// cell, and the points.
struct PlaceCx<'a, P> {
    start: &'a [u64],
    cell_of: &'a [u32],
    pos: &'a P,
    scratch: &'a Scratch,
}

impl<P: Fn(usize) -> [f64; 3] + Sync> PlaceCx<'_, P> {
    /// Fills the windows (cell ranges) in parallel, each into its own slice of the store.
    fn place_all<T: StoredId>(
        &self,
        windows: &[std::ops::Range<usize>],
        axes: [&mut [f64]; 3],
        ids: &mut [T],
    ) -> Result<()> {
        let [mut xs, mut ys, mut zs] = axes;
        let mut ids = ids;
        let mut parts = Vec::with_capacity(windows.len());
        for w in windows {
            let len = (self.start[w.end] - self.start[w.start]) as usize;
            let (a, xr) = std::mem::take(&mut xs).split_at_mut(len);
            let (b, yr) = std::mem::take(&mut ys).split_at_mut(len);
            let (c, zr) = std::mem::take(&mut zs).split_at_mut(len);
            let (d, ir) = std::mem::take(&mut ids).split_at_mut(len);
            (xs, ys, zs, ids) = (xr, yr, zr, ir);
            parts.push((w.clone(), [a, b, c], d));
        }
        parts
            .into_par_iter()
            .enumerate()
            .try_for_each(|(i, (cells, axes, ids))| self.place(i, cells, axes, ids))
    }

    /// Writes the positions and ids of the points of `cells` into their slots, counted
    /// from the window's first slot.
    fn place<T: StoredId>(
        &self,
        i: usize,
        cells: std::ops::Range<usize>,
        axes: [&mut [f64]; 3],
        ids: &mut [T],
    ) -> Result<()> {
        let mut rank_v = self
            .scratch
            .alloc_mapped::<u64>(cells.len(), &format!("store-rank-{i}.bin"))?;
        let rank = rank_v.as_mut_slice();
        let base = self.start[cells.start];
        let (lo, hi) = (cells.start as u32, cells.end as u32);
        let [xs, ys, zs] = axes;
        for (g, &c) in self.cell_of.iter().enumerate() {
            // u32::MAX (no part) is never below `hi`.
            if c < lo || c >= hi {
                continue;
            }
            let c = c as usize;
            let p = (self.pos)(g);
            let r = &mut rank[c - cells.start];
            let s = (self.start[c] - base + *r) as usize;
            *r += 1;
            xs[s] = p[0];
            ys[s] = p[1];
            zs[s] = p[2];
            ids[s] = T::of_index(g);
        }
        Ok(())
    }
}

/// Cells a bounded exact search may read before it becomes a ring search instead.
/// Rows are read nearest first and trimmed to the list once it is full, so a wide box
/// costs little more than the ball within the true k-th distance, while a ring search
/// first reads every ring up to it: 512 was faster than 64 on the 2M-point scene (the
/// paper's rule -3 % CPU, BENCHMARKS §7, branch speed4).
const BOUNDED_CELLS: usize = 512;

/// How big a chunk may be.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ChunkLimit {
    /// At most this many core points (`--chunk-points`).
    Core(u64),
    /// At most this many loaded points (core plus a halo of the given width): what the
    /// memory budget bounds.
    Loaded(u64, f64),
}

/// Splits the grid into blocks within `limit` (a k-d split on cell counts, along the
/// longest axis at the count median). Single cells are never split.
pub fn plan_chunks(store: &Store, limit: ChunkLimit) -> Vec<CellBox> {
    let g = &store.grid;
    let mut out = Vec::new();
    let mut stack = vec![CellBox {
        lo: [0; 3],
        hi: g.dims,
    }];
    // Points in the slab axis == v of box b.
    let count = |b: &CellBox, axis: usize, v: usize| -> u64 {
        let mut slab = *b;
        slab.lo[axis] = v;
        slab.hi[axis] = v + 1;
        store.count(slab)
    };
    // Points a load of box b takes: its cells, plus the slice of the surrounding cells
    // within `halo` (about halo / (hc · cell) of them, hc rings of cells being read).
    // Counting whole cells would make chunks tiny when cells are large (big clouds at a
    // capped grid).
    let loaded = |b: &CellBox, halo: f64| -> u64 {
        let total = store.count(*b);
        let hc = (halo / g.cell).ceil().clamp(1.0, 1e9) as usize;
        let n = store.count(CellBox {
            lo: [0, 1, 2].map(|a| b.lo[a].saturating_sub(hc)),
            hi: [0, 1, 2].map(|a| (b.hi[a] + hc).min(g.dims[a])),
        });
        let frac = (halo / (hc as f64 * g.cell)).min(1.0);
        total + ((n - total) as f64 * frac).ceil() as u64
    };
    // The median cut of box b along `axis` (in cells), if b is more than one cell wide.
    let median_cut = |b: &CellBox, axis: usize| -> Option<usize> {
        if b.hi[axis] - b.lo[axis] < 2 {
            return None;
        }
        let slabs: Vec<u64> = (b.lo[axis]..b.hi[axis])
            .map(|v| count(b, axis, v))
            .collect();
        let total: u64 = slabs.iter().sum();
        let mut acc = 0;
        let mut cut = b.lo[axis] + 1;
        for (i, &s) in slabs.iter().enumerate() {
            acc += s;
            if acc * 2 >= total {
                cut = (b.lo[axis] + i + 1).clamp(b.lo[axis] + 1, b.hi[axis] - 1);
                break;
            }
        }
        Some(cut)
    };
    let halves = |b: &CellBox, axis: usize, cut: usize| {
        let mut left = *b;
        let mut right = *b;
        left.hi[axis] = cut;
        right.lo[axis] = cut;
        (left, right)
    };
    while let Some(b) = stack.pop() {
        let total = store.count(b);
        if total == 0 {
            continue;
        }
        let fits = match limit {
            ChunkLimit::Core(t) => total <= t,
            ChunkLimit::Loaded(t, halo) => loaded(&b, halo) <= t,
        };
        if fits || b.hi.iter().zip(&b.lo).all(|(h, l)| h - l == 1) {
            out.push(b);
            continue;
        }
        // Split at the count median along the axis whose halves load the fewest points
        // in all. (The longest axis alone cut airborne scenes into horizontal layers,
        // each loading the dense ground beside it as halo.) Ties: the longest axis.
        let halo = match limit {
            ChunkLimit::Loaded(_, h) => h,
            ChunkLimit::Core(_) => 0.0,
        };
        let (axis, cut) = (0..3)
            .filter_map(|a| median_cut(&b, a).map(|cut| (a, cut)))
            .min_by_key(|&(a, cut)| {
                let (l, r) = halves(&b, a, cut);
                let cost = loaded(&l, halo) + loaded(&r, halo);
                (cost, std::cmp::Reverse(b.hi[a] - b.lo[a]))
            })
            .expect("a box wider than one cell has a split");
        let (left, right) = halves(&b, axis, cut);
        // Push right first so chunks come out in ascending order (deterministic plan).
        stack.push(right);
        stack.push(left);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scratch::Scratch;

    fn cloud(n: usize) -> Vec<[f64; 3]> {
        let mut r = crate::test_rng(12345);
        (0..n)
            .map(|_| [r() * 100.0, r() * 50.0, r() * 3.0])
            .collect()
    }

    #[test]
    fn any_scatter_window_bins_the_same_slots() {
        let pts = cloud(5000);
        let mut state = vec![PointState::ALIVE; pts.len()];
        state[11] = PointState::IGNORED; // ignored points take no slot
        let build = |window| {
            let grid = Grid::new([100.0, 50.0, 3.0], 300);
            Store::build_with(
                grid,
                pts.len(),
                |g| pts[g],
                &state,
                &Scratch::heap(),
                false,
                window,
            )
            .unwrap()
        };
        let one = build(usize::MAX);
        assert_eq!(one.len(), pts.len() - 1);
        for window in [1, 7, 1000, 4998, 4999] {
            let w = build(window);
            assert_eq!(w.ids(), one.ids(), "window {window}");
            assert_eq!(w.axes(), one.axes(), "window {window}");
        }
    }

    #[test]
    fn exact_knn_matches_brute_force() {
        let pts = cloud(3000);
        let mut state = vec![PointState::ALIVE; pts.len()];
        state[7] = PointState::removed_in(3); // removed points are skipped
        let ext = [100.0, 50.0, 3.0];
        let grid = Grid::new(ext, 200);
        let store = Store::build(grid, pts.len(), |g| pts[g], &state, &Scratch::heap()).unwrap();
        for q in [0usize, 10, 1500, 2999] {
            let mut want: Vec<(f64, u64)> = (0..pts.len())
                .filter(|&j| j != q && state[j].is_alive())
                .map(|j| (dist2(pts[q], pts[j]), j as u64))
                .collect();
            want.sort_by(|a, b| a.partial_cmp(b).unwrap());
            want.truncate(12);
            let want: Vec<u64> = want.iter().map(|w| w.1).collect();
            // Unbounded (ring search), bounded by the exact k-th distance (the tightest
            // bound: its ties must survive) and by looser bounds.
            let kth = dist2(pts[q], pts[want[11] as usize]).sqrt();
            // A guess below it (as a direct search's hint may be) falls back to the
            // ring search.
            for reach in [f64::INFINITY, kth, kth * 1.5, kth * 40.0, kth * 0.5] {
                let got = store.knn_exact(pts[q], PointId(q as u64), 12, &state, reach);
                assert_eq!(
                    got.iter().map(|g| g.1.0).collect::<Vec<_>>(),
                    want,
                    "reach {reach}"
                );
            }
        }
        // A far point outside the data's bulk still finds its neighbours.
        let got = store.knn_exact(
            [99.9, 49.9, 2.9],
            PointId(u64::MAX),
            5,
            &state,
            f64::INFINITY,
        );
        assert_eq!(got.len(), 5);
    }

    /// Bounded searches (the ball read nearest row first, trimmed to the list's last
    /// distance once full) against brute force by (distance, id), on a coarse lattice:
    /// many duplicates and many ties at the k-th distance, removed points, bounds at
    /// the exact k-th distance (its ties must survive) and above it.
    #[test]
    fn ball_search_keeps_ties_on_a_lattice() {
        let mut r = crate::test_rng(777);
        let pts: Vec<[f64; 3]> = (0..6000)
            .map(|_| {
                [
                    (r() * 40.0).floor() * 0.5,
                    (r() * 20.0).floor() * 0.5,
                    (r() * 4.0).floor() * 0.5,
                ]
            })
            .collect();
        let mut state = vec![PointState::ALIVE; pts.len()];
        for i in (0..pts.len()).step_by(7) {
            state[i] = PointState::removed_in(2);
        }
        let grid = Grid::new([20.0, 10.0, 2.0], 40);
        let store = Store::build(grid, pts.len(), |g| pts[g], &state, &Scratch::heap()).unwrap();
        for k in [1, 5, 16, 32] {
            for q in (0..pts.len()).step_by(29) {
                let mut want: Vec<(f64, u64)> = (0..pts.len())
                    .filter(|&j| j != q && state[j].is_alive())
                    .map(|j| (dist2(pts[q], pts[j]), j as u64))
                    .collect();
                want.sort_by(|a, b| a.partial_cmp(b).unwrap());
                want.truncate(k);
                let kth = want[k - 1].0.sqrt();
                let want: Vec<u64> = want.iter().map(|w| w.1).collect();
                for reach in [kth, kth * 1.25, kth * 3.0] {
                    let got = store.knn_exact(pts[q], PointId(q as u64), k, &state, reach);
                    let got: Vec<u64> = got.iter().map(|g| g.1.0).collect();
                    assert_eq!(got, want, "k {k}, point {q}, reach {reach}");
                }
            }
        }
    }

    /// The ring search's shortcut (a ball within the k-th distance found) gives the
    /// lists of the plain ring search, on a cloud with duplicates and removed points,
    /// for k below and above a cell's count.
    #[test]
    fn ring_shortcut_gives_the_ring_lists() {
        let mut pts = cloud(4000);
        for i in 0..400 {
            pts[3000 + i] = pts[i % 37];
        }
        let mut state = vec![PointState::ALIVE; pts.len()];
        for i in (0..pts.len()).step_by(11) {
            state[i] = PointState::removed_in(2);
        }
        let grid = Grid::new([100.0, 50.0, 3.0], 400);
        let store = Store::build(grid, pts.len(), |g| pts[g], &state, &Scratch::heap()).unwrap();
        for k in [1, 5, 32, 100] {
            for q in (0..pts.len()).step_by(13) {
                let got = store.knn_exact(pts[q], PointId(q as u64), k, &state, f64::INFINITY);
                let mut plain = Vec::new();
                store.ring_search(pts[q], PointId(q as u64), k, &state, false, &mut plain);
                assert_eq!(got, plain, "k {k}, point {q}");
                assert_eq!(got.len(), k);
            }
        }
    }

    /// Ids kept as u32 (what a run below 4G points gets) and as u64 (beyond): the same
    /// ids, loads and exact searches, and 4 bytes a point less.
    #[test]
    fn narrow_and_wide_ids_give_the_same_store() {
        let pts = cloud(4000);
        let mut state = vec![PointState::ALIVE; pts.len()];
        state[11] = PointState::IGNORED;
        state[12] = PointState::removed_in(1);
        let grid = || Grid::new([100.0, 50.0, 3.0], 300);
        let build = |wide| {
            Store::build_with(
                grid(),
                pts.len(),
                |g| pts[g],
                &state,
                &Scratch::heap(),
                wide,
                1000,
            )
            .unwrap()
        };
        let (narrow, wide) = (build(false), build(true));
        assert!(matches!(narrow.ids(), Ids::Narrow(_)));
        assert!(matches!(wide.ids(), Ids::Wide(_)));
        let built = Store::build(grid(), pts.len(), |g| pts[g], &state, &Scratch::heap()).unwrap();
        assert!(matches!(built.ids(), Ids::Narrow(_)));
        let m = narrow.len();
        assert_eq!(m, pts.len() - 1);
        assert_eq!(wide.heap_bytes() - narrow.heap_bytes(), 4 * m);
        let ids: Vec<PointId> = narrow.ids().iter().collect();
        assert_eq!(ids, wide.ids().iter().collect::<Vec<_>>());
        assert_eq!(ids.len(), narrow.ids().len());
        assert!((0..m).all(|s| narrow.ids().get(s) == ids[s] && wide.ids().get(s) == ids[s]));
        // Every id but the ignored one, once; the iterator's fold agrees with next().
        let mut sorted = ids.clone();
        sorted.sort();
        assert!(
            sorted
                .iter()
                .map(|g| g.0)
                .eq((0..4000u64).filter(|&g| g != 11))
        );
        let sum = |st: &Store| st.ids().iter().map(|g| g.0).sum::<u64>();
        assert_eq!(sum(&narrow), (0..4000u64).sum::<u64>() - 11);
        assert_eq!(sum(&wide), sum(&narrow));
        for q in [0usize, 777, 3999] {
            let a = narrow.knn_exact(pts[q], PointId(q as u64), 9, &state, f64::INFINITY);
            let b = wide.knn_exact(pts[q], PointId(q as u64), 9, &state, f64::INFINITY);
            assert_eq!(a, b);
            assert!(a.iter().all(|e| e.1 != PointId(12) && e.1 != PointId(11)));
        }
        for b in plan_chunks(&narrow, ChunkLimit::Core(500)) {
            let (x, y) = (narrow.load(b, 1.5, &state), wide.load(b, 1.5, &state));
            assert_eq!((&x.id, &x.slot, &x.core), (&y.id, &y.slot, &y.core));
        }
        let targets = [(PointId(5), pts[5])];
        let (x, y) = (
            narrow.load_box([10.0, 10.0, 0.0], [30.0, 20.0, 3.0], &state, &targets),
            wide.load_box([10.0, 10.0, 0.0], [30.0, 20.0, 3.0], &state, &targets),
        );
        assert!(x.len() > 10);
        assert_eq!((&x.id, &x.slot, &x.pinned), (&y.id, &y.slot, &y.pinned));
    }

    #[test]
    fn plan_covers_every_point_once() {
        let pts = cloud(5000);
        let state = vec![PointState::ALIVE; pts.len()];
        let store = Store::build(
            Grid::new([100.0, 50.0, 3.0], 500),
            pts.len(),
            |g| pts[g],
            &state,
            &Scratch::heap(),
        )
        .unwrap();
        let plan = plan_chunks(&store, ChunkLimit::Core(700));
        assert!(plan.len() >= 8);
        let mut seen = vec![0u8; pts.len()];
        for b in &plan {
            let c = store.load(*b, 2.0, &state);
            let cores = c.core.iter().filter(|&&x| x).count();
            assert!(cores <= 700 || b.hi.iter().zip(&b.lo).all(|(h, l)| h - l == 1));
            for i in 0..c.len() {
                if c.core[i] {
                    seen[c.id[i].index()] += 1;
                }
            }
        }
        assert!(seen.iter().all(|&s| s == 1));
    }
}
