//! The shift method's regions: smoothing, normals and shifts over the graph, one region
//! (a block of cells and its closure of 2N + 1 hops) at a time, or over every slot at
//! once for a cloud that is one region.

use crate::graph::{BLOCK, Graph};
use crate::scratch::{GrowVec, Scratch, ScratchVec};
use crate::store::{CellBox, Store};
use pointsieve_core::Result;
use pointsieve_core::detect::hood_weights;
use pointsieve_core::normal::pca_normal;
use pointsieve_core::params::{ShiftKind, ShiftParams};
use pointsieve_core::points::dist2;
use pointsieve_core::run::Cancel;
use pointsieve_core::smooth::{Hoods, Pos, step};
use rayon::prelude::*;

/// The shift method's smoothing, normals and shifts, computed region by region.
///
/// A shift depends on the positions its 2N smoothing steps and its normal reach: the
/// points within 2N + 1 hops along the ε–k neighbourhoods. So a region's core points
/// (the store slots of a block of cells) are computed exactly from a local copy of that
/// closure, found hop by hop: step s is computed for the points within 2N + 1 − s hops
/// of the core, whose neighbourhoods were all computed at step s − 1. Weights, positions
/// and neighbour indices exist only for the region being computed (scratch buffers reused
/// region after region, planned at 8 bytes a point and at least 512 MiB), not for the whole cloud: what stays global
/// is one u32 per slot (the slot's place in the current region). Every value is
/// computed by the same operations in the same order as over the whole cloud at once, so
/// the result is the same bit for bit whatever the regions.
pub struct ShiftWork {
    scratch: Scratch,
    /// Local points a region's closure may hold before the region is halved (None: no
    /// bound), see [`ShiftWork::bound_closures`].
    cap: Option<usize>,
    /// By slot: 1 + the slot's index in the region being computed, 0 outside it.
    local: Option<ScratchVec<u32>>,
    /// Smoothed positions by slot, kept only for a smoothing-only run.
    smoothed: Option<[ScratchVec<f64>; 3]>,
    r: RegionBufs,
}

/// One region's working buffers, by local index (core points first, then each hop).
struct RegionBufs {
    /// Entries per neighbourhood (the graph's k).
    k: usize,
    /// Store slot of each local point.
    slots: GrowVec<u32>,
    /// `ends[h]`: local points within h hops of the core.
    ends: Vec<usize>,
    /// ε–k neighbourhoods (local indices, stride k), sizes and weights, for the points
    /// within 2N hops (the outermost hop is read, never computed).
    nbr: GrowVec<u32>,
    size: GrowVec<u16>,
    w: GrowVec<f64>,
    /// Positions before and after a step, packed.
    cur: GrowVec<Pos>,
    next: GrowVec<Pos>,
    /// The core points' shifts.
    vals: GrowVec<f64>,
}

impl Default for RegionBufs {
    fn default() -> RegionBufs {
        RegionBufs {
            k: 0,
            slots: GrowVec::new("region-slot"),
            ends: Vec::new(),
            nbr: GrowVec::new("region-nbr"),
            size: GrowVec::new("region-size"),
            w: GrowVec::new("region-w"),
            cur: GrowVec::new("region-a"),
            next: GrowVec::new("region-b"),
            vals: GrowVec::new("region-shift"),
        }
    }
}

/// A region to compute: the store slots of its core as runs, and, when it is a block of
/// the store's cells, that block (so that it can be halved in space when its closure is
/// too large).
#[derive(Debug, Clone, PartialEq)]
pub struct Region {
    /// Slot runs of the core (alive slots in them are the core points).
    pub runs: Vec<std::ops::Range<usize>>,
    /// The block of cells the runs are, if they are one.
    pub cells: Option<CellBox>,
}

impl Region {
    /// A region of slot runs that is no block of cells (halved by slot count).
    pub fn of_runs(runs: impl IntoIterator<Item = std::ops::Range<usize>>) -> Region {
        Region {
            runs: runs.into_iter().filter(|r| !r.is_empty()).collect(),
            cells: None,
        }
    }

    /// The store's slots of the cells of `b`.
    pub fn of_cells(store: &Store, b: CellBox) -> Region {
        Region {
            runs: store.runs(b).filter(|r| !r.is_empty()).collect(),
            cells: Some(b),
        }
    }

    /// Two regions that together are this one: a block of cells is cut across its
    /// longest axis at the median of its points (as the chunk planner cuts), other runs
    /// at half their slots. None for a single slot or a single cell.
    fn halve(&self, store: Option<&Store>) -> Option<(Region, Region)> {
        if let (Some(b), Some(store)) = (self.cells, store) {
            let axis = (0..3).max_by_key(|&a| (b.hi[a] - b.lo[a], std::cmp::Reverse(a)))?;
            if b.hi[axis] - b.lo[axis] >= 2 {
                let count = |v: usize| {
                    let mut slab = b;
                    (slab.lo[axis], slab.hi[axis]) = (v, v + 1);
                    store.runs(slab).map(|r| r.len()).sum::<usize>()
                };
                let slabs: Vec<usize> = (b.lo[axis]..b.hi[axis]).map(count).collect();
                let total: usize = slabs.iter().sum();
                let mut acc = 0;
                let mut cut = b.hi[axis] - 1;
                for (i, &n) in slabs.iter().enumerate() {
                    acc += n;
                    if acc * 2 >= total {
                        cut = (b.lo[axis] + i + 1).clamp(b.lo[axis] + 1, b.hi[axis] - 1);
                        break;
                    }
                }
                let (mut l, mut r) = (b, b);
                l.hi[axis] = cut;
                r.lo[axis] = cut;
                return Some((Region::of_cells(store, l), Region::of_cells(store, r)));
            }
        }
        let total: usize = self.runs.iter().map(|r| r.len()).sum();
        if total < 2 {
            return None;
        }
        let (mut left, mut right) = (Vec::new(), Vec::new());
        let mut acc = 0;
        for r in &self.runs {
            let cut = (total / 2).saturating_sub(acc).min(r.len());
            left.push(r.start..r.start + cut);
            right.push(r.start + cut..r.end);
            acc += r.len();
        }
        Some((Region::of_runs(left), Region::of_runs(right)))
    }
}

/// A region is halved when its closure would exceed the bound only if its core holds at
/// least this fraction of the bound: a smaller core's closure is mostly its hops, which
/// halving the core shrinks little (and the halves' closures overlap).
const MIN_SPLIT_CORE: usize = 8;

/// What a run of the regions did, for the report.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RegionStats {
    /// Regions computed.
    pub regions: usize,
    /// Regions halved because their closure exceeded the bound.
    pub halved: usize,
    /// The most local points one region held.
    pub largest: usize,
    /// Local points (core plus its 2N + 1 hops), summed over the regions.
    pub loaded: u64,
    /// Seconds spent finding the closures, smoothing, and computing the shifts.
    pub seconds: [f64; 3],
    /// Neighbourhood entries of the smoothed points, summed over the regions.
    pub entries: u64,
}

/// Bytes a region's buffers take per local point with lists of `k`: slot, neighbours,
/// weights, size, two position buffers.
pub fn region_bytes_per_point(k: usize) -> usize {
    4 + 12 * k + 2 + 48
}

impl ShiftWork {
    /// Working state whose arrays come from `scratch` when the first run needs them.
    pub fn new(scratch: &Scratch) -> ShiftWork {
        ShiftWork {
            scratch: scratch.clone(),
            cap: None,
            local: None,
            smoothed: None,
            r: RegionBufs::default(),
        }
    }

    /// Bounds the local points of a region's closure: a region whose closure grows past
    /// `cap` points (while its core holds at least an eighth of that) is
    /// given up and computed as two halves instead, so that the region buffers stay
    /// within about `cap` times [`region_bytes_per_point`] however far the hops reach.
    /// The shifts do not depend on the regions.
    pub fn bound_closures(&mut self, cap: Option<usize>) {
        self.cap = cap;
    }

    /// Computes the shift of every alive slot of `regions` (together they must cover
    /// every slot once) into `out` (by slot; other slots are left as they are), from the
    /// original positions `orig` (by slot), the graph and the pass's ε. `store`, if
    /// given, is the one the regions' cells are of (to halve a region in space). With
    /// `keep`, also keeps the smoothed positions ([`ShiftWork::smoothed`]).
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &mut self,
        orig: [&[f64]; 3],
        graph: &Graph,
        alive: &[u8],
        eps: f64,
        p: &ShiftParams,
        regions: &[Region],
        store: Option<&Store>,
        out: &mut [f64],
        keep: bool,
        cancel: &Cancel,
    ) -> Result<RegionStats> {
        let n = alive.len();
        if keep && self.smoothed.is_none() {
            let f = |name: &str| self.scratch.alloc::<f64>(n, name);
            self.smoothed = Some([
                f("smooth-x-slot.bin")?,
                f("smooth-y-slot.bin")?,
                f("smooth-z-slot.bin")?,
            ]);
        }
        let factors = p.factors();
        let covered: usize = regions.iter().flat_map(|r| &r.runs).map(|r| r.len()).sum();
        if regions.len() == 1 && covered == n {
            return self.run_whole(orig, graph, alive, eps, &factors, p.shift, out, cancel);
        }
        if self.local.is_none() {
            self.local = Some(self.scratch.alloc::<u32>(n, "region-local.bin")?);
        }
        let mut stats = RegionStats::default();
        // Regions still to compute, the next last (a halved region's halves go back on).
        let mut todo: Vec<Region> = regions.iter().rev().cloned().collect();
        while let Some(region) = todo.pop() {
            // A region of millions of points takes seconds: a cancelled run stops here.
            cancel.check()?;
            let t0 = std::time::Instant::now();
            let local = self.local.as_mut().expect("allocated above").as_mut_slice();
            let bound = self.cap.map(|cap| (cap, region.halve(store)));
            let gathered = self.r.gather(
                &region.runs,
                graph,
                alive,
                orig,
                eps,
                factors.len() + 1,
                local,
                bound.as_ref().and_then(|(cap, h)| h.as_ref().map(|_| *cap)),
                &self.scratch,
            );
            let core = match gathered {
                Ok(Some(core)) => core,
                Ok(None) => {
                    // Past the bound: the marks go, and the halves are computed instead.
                    for &s in self.r.slots.as_slice() {
                        local[s as usize] = 0;
                    }
                    let (a, b) = bound
                        .and_then(|(_, h)| h)
                        .expect("only a halvable region stops");
                    todo.push(b);
                    todo.push(a);
                    stats.halved += 1;
                    stats.seconds[0] += t0.elapsed().as_secs_f64();
                    continue;
                }
                Err(e) => return Err(e),
            };
            stats.regions += 1;
            stats.largest = stats.largest.max(self.r.slots.len());
            stats.loaded += self.r.slots.len() as u64;
            let hooded = self.r.ends[self.r.ends.len() - 2];
            stats.entries += self.r.size.as_slice()[..hooded]
                .iter()
                .map(|&m| m as u64)
                .sum::<u64>();
            let t1 = std::time::Instant::now();
            self.r.smooth(&factors, cancel)?;
            let t2 = std::time::Instant::now();
            self.r.shifts(core, orig, p.shift, out, &self.scratch)?;
            stats.seconds[0] += (t1 - t0).as_secs_f64();
            stats.seconds[1] += (t2 - t1).as_secs_f64();
            stats.seconds[2] += t2.elapsed().as_secs_f64();
            if let Some(sm) = self.smoothed.as_mut() {
                let r = &self.r;
                for a in 0..3 {
                    let o = sm[a].as_mut_slice();
                    for (&s, p) in r.slots.as_slice()[..core].iter().zip(r.cur.as_slice()) {
                        o[s as usize] = p[a];
                    }
                }
            }
            // Clear this region's marks (only its own slots were set).
            for &s in self.r.slots.as_slice() {
                local[s as usize] = 0;
            }
        }
        Ok(stats)
    }

    /// [`ShiftWork::run`] for one region that is every slot: its closure is itself, so
    /// its local index is the slot. The buffers are then by slot, the neighbourhoods are
    /// the graph's own rows (no local copy of them, no map from slot to local index, no
    /// list of slots), and the shifts go straight into `out`. Removed slots have no
    /// neighbourhood (they keep their position and are read by no alive point). The
    /// same operations in the same order as a region's: the same bits.
    #[allow(clippy::too_many_arguments)]
    fn run_whole(
        &mut self,
        orig: [&[f64]; 3],
        graph: &Graph,
        alive: &[u8],
        eps: f64,
        factors: &[f64],
        shift: ShiftKind,
        out: &mut [f64],
        cancel: &Cancel,
    ) -> Result<RegionStats> {
        cancel.check()?;
        let t0 = std::time::Instant::now();
        let (n, k, sc) = (alive.len(), graph.k, &self.scratch);
        let r = &mut self.r;
        r.k = k;
        r.w.resize(n * k, sc)?;
        r.size.resize(n, sc)?;
        r.cur.resize(n, sc)?;
        r.next.resize(n, sc)?;
        hoods_of(
            graph,
            alive,
            orig,
            eps,
            0,
            r.w.as_mut_slice(),
            r.size.as_mut_slice(),
            None,
        );
        let [ox, oy, oz] = orig;
        r.cur
            .as_mut_slice()
            .par_iter_mut()
            .enumerate()
            .with_min_len(4096)
            .for_each(|(s, c)| *c = [ox[s], oy[s], oz[s]]);
        let t1 = std::time::Instant::now();
        let rows = graph.lists().rows();
        for &f in factors {
            cancel.check()?;
            let hoods = Hoods {
                stride: k,
                size: r.size.as_slice(),
                idx: rows,
                w: r.w.as_slice(),
            };
            step(r.cur.as_slice(), r.next.as_mut_slice(), &hoods, f);
            std::mem::swap(&mut r.cur, &mut r.next);
        }
        let t2 = std::time::Instant::now();
        let (pos, size) = (r.cur.as_slice(), r.size.as_slice());
        out.par_chunks_mut(BLOCK).enumerate().for_each(|(b, out)| {
            for (t, o) in out.iter_mut().enumerate() {
                let s = b * BLOCK + t;
                if alive[s] != 0 {
                    let nb = &rows[s * k..s * k + size[s] as usize];
                    let o0 = [ox[s], oy[s], oz[s]];
                    *o = shift_of(s, o0, nb.len(), |t| nb[t].index(), pos, shift);
                }
            }
        });
        if let Some(sm) = self.smoothed.as_mut() {
            for (a, o) in sm.iter_mut().enumerate() {
                for (s, (o, p)) in o.as_mut_slice().iter_mut().zip(pos).enumerate() {
                    if alive[s] != 0 {
                        *o = p[a];
                    }
                }
            }
        }
        let alive_n = alive.iter().filter(|&&a| a != 0).count();
        Ok(RegionStats {
            regions: 1,
            halved: 0,
            largest: alive_n,
            loaded: alive_n as u64,
            seconds: [
                (t1 - t0).as_secs_f64(),
                (t2 - t1).as_secs_f64(),
                t2.elapsed().as_secs_f64(),
            ],
            entries: size.iter().map(|&m| m as u64).sum(),
        })
    }

    /// Smoothed positions by slot, of the last run with `keep`.
    pub fn smoothed(&self) -> Option<[&[f64]; 3]> {
        self.smoothed
            .as_ref()
            .map(|s| [s[0].as_slice(), s[1].as_slice(), s[2].as_slice()])
    }

    /// Drops the working arrays (a later run allocates them again).
    pub fn release(&mut self) {
        self.local = None;
        self.smoothed = None;
        self.r = RegionBufs::default();
    }
}

impl RegionBufs {
    /// Collects the alive slots of `runs` (the core) and the points within `hops` hops
    /// of them along the ε–k neighbourhoods, with the neighbourhoods and weights of all
    /// but the outermost hop, and copies their original positions into `cur`. `local`
    /// (by slot) is all 0 on entry and marks the collected slots. Returns the core size,
    /// or None, with the slots collected so far marked, once more than `cap` points are
    /// collected while the core holds at least a [`MIN_SPLIT_CORE`]th of `cap`.
    #[allow(clippy::too_many_arguments)]
    fn gather(
        &mut self,
        runs: &[std::ops::Range<usize>],
        graph: &Graph,
        alive: &[u8],
        orig: [&[f64]; 3],
        eps: f64,
        hops: usize,
        local: &mut [u32],
        cap: Option<usize>,
        scratch: &Scratch,
    ) -> Result<Option<usize>> {
        let k = graph.k;
        self.k = k;
        let [ox, oy, oz] = orig;
        self.slots.clear();
        self.ends.clear();
        for s in runs.iter().cloned().flatten() {
            if alive[s] != 0 {
                self.slots.push(s as u32, scratch)?;
                local[s] = self.slots.len() as u32;
            }
        }
        let core = self.slots.len();
        self.ends.push(core);
        let cap = cap.filter(|&c| core.saturating_mul(MIN_SPLIT_CORE) >= c);
        let mut from = 0;
        for _ in 0..hops {
            let to = self.slots.len();
            // The neighbourhoods of the last hop's points, in parallel (neighbour slots
            // first), then their new neighbours numbered in order.
            self.nbr.resize(to * k, scratch)?;
            self.w.resize(to * k, scratch)?;
            self.size.resize(to, scratch)?;
            hoods_of(
                graph,
                alive,
                orig,
                eps,
                from,
                &mut self.w.as_mut_slice()[from * k..to * k],
                &mut self.size.as_mut_slice()[from..to],
                Some((
                    &self.slots.as_slice()[from..to],
                    &mut self.nbr.as_mut_slice()[from * k..to * k],
                )),
            );
            for t in from..to {
                let m = self.size.as_slice()[t] as usize;
                for e in t * k..t * k + m {
                    let j = self.nbr.as_slice()[e] as usize;
                    debug_assert!(alive[j] != 0, "an alive list holds a removed point");
                    if local[j] == 0 {
                        self.slots.push(j as u32, scratch)?;
                        local[j] = self.slots.len() as u32;
                    }
                    self.nbr.as_mut_slice()[e] = local[j] - 1;
                }
            }
            self.ends.push(self.slots.len());
            from = to;
            if cap.is_some_and(|c| self.slots.len() > c) {
                return Ok(None);
            }
        }
        let m = self.slots.len();
        let slots = self.slots.as_slice();
        self.cur.resize(m, scratch)?;
        // The first step computes the points within hops − 1 of the core, the later ones
        // fewer: the outermost hop is read from `cur` only, so `next` needs no room for it
        // (the buffers swap at each step; both hold whatever the next step reads).
        self.next.resize(self.ends[self.ends.len() - 2], scratch)?;
        self.cur
            .as_mut_slice()
            .par_iter_mut()
            .zip(slots.par_iter())
            .with_min_len(4096)
            .for_each(|(c, &s)| {
                let s = s as usize;
                *c = [ox[s], oy[s], oz[s]];
            });
        Ok(Some(core))
    }

    /// The smoothing steps: step s computes the points within hops − s of the core.
    fn smooth(&mut self, factors: &[f64], cancel: &Cancel) -> Result<()> {
        let (hops, k) = (self.ends.len() - 1, self.k);
        for (s, &f) in factors.iter().enumerate() {
            cancel.check()?;
            let upto = self.ends[hops - 1 - s];
            let hoods = Hoods {
                stride: k,
                size: self.size.as_slice(),
                idx: self.nbr.as_slice(),
                w: self.w.as_slice(),
            };
            step(
                self.cur.as_slice(),
                &mut self.next.as_mut_slice()[..upto],
                &hoods,
                f,
            );
            std::mem::swap(&mut self.cur, &mut self.next);
        }
        Ok(())
    }

    /// The shifts of the core points into `out` (by slot): the displacement along the
    /// normal of the smoothed neighbourhood.
    fn shifts(
        &mut self,
        core: usize,
        orig: [&[f64]; 3],
        shift: ShiftKind,
        out: &mut [f64],
        scratch: &Scratch,
    ) -> Result<()> {
        let [ox, oy, oz] = orig;
        let pos = self.cur.as_slice();
        let k = self.k;
        let (nbr, size, slots) = (
            self.nbr.as_slice(),
            self.size.as_slice(),
            self.slots.as_slice(),
        );
        self.vals.resize(core, scratch)?;
        self.vals
            .as_mut_slice()
            .par_iter_mut()
            .enumerate()
            .with_min_len(4096)
            .for_each(|(l, o)| {
                let s = slots[l] as usize;
                let nb = &nbr[l * k..l * k + size[l] as usize];
                *o = shift_of(
                    l,
                    [ox[s], oy[s], oz[s]],
                    nb.len(),
                    |t| nb[t] as usize,
                    pos,
                    shift,
                );
            });
        for (&s, &v) in slots[..core].iter().zip(self.vals.as_slice()) {
            out[s as usize] = v;
        }
        Ok(())
    }
}

/// The ε–k neighbourhoods and their weights (stride k) and sizes of the points `from..`:
/// the alive slots `from..` themselves, or, with `local`, the slots it lists, whose
/// neighbour slots it also fills in (stride k). A removed slot gets size 0.
#[allow(clippy::too_many_arguments)]
fn hoods_of(
    graph: &Graph,
    alive: &[u8],
    orig: [&[f64]; 3],
    eps: f64,
    from: usize,
    w: &mut [f64],
    size: &mut [u16],
    local: Option<(&[u32], &mut [u32])>,
) {
    let (k, lists) = (graph.k, graph.lists());
    let [ox, oy, oz] = orig;
    // Neighbourhood t (0-based from `from`): its slot, and where its neighbour slots go.
    let one = |s: usize, d: &mut [f64], w: &mut [f64], nbr: Option<&mut [u32]>| -> u16 {
        if alive[s] == 0 {
            return 0;
        }
        let list = lists.of(s);
        let l = list.len();
        let ps = [ox[s], oy[s], oz[s]];
        for (dj, &j) in d.iter_mut().zip(list) {
            let j = j.index();
            *dj = dist2(ps, [ox[j], oy[j], oz[j]]).sqrt();
        }
        let m = hood_weights(&d[..l], eps, w);
        if let Some(nbr) = nbr {
            for (o, j) in nbr[..m].iter_mut().zip(list) {
                *o = j.0;
            }
        }
        m as u16
    };
    let blocks = w.par_chunks_mut(BLOCK * k).zip(size.par_chunks_mut(BLOCK));
    match local {
        Some((slots, nbr)) => blocks
            .zip(slots.par_chunks(BLOCK))
            .zip(nbr.par_chunks_mut(BLOCK * k))
            .for_each(|(((w, size), slots), nbr)| {
                let mut d = vec![0.0; k];
                for (t, &s) in slots.iter().enumerate() {
                    let row = t * k..t * k + k;
                    size[t] = one(s as usize, &mut d, &mut w[row.clone()], Some(&mut nbr[row]));
                }
            }),
        None => blocks.enumerate().for_each(|(b, (w, size))| {
            let mut d = vec![0.0; k];
            for (t, m) in size.iter_mut().enumerate() {
                *m = one(from + b * BLOCK + t, &mut d, &mut w[t * k..t * k + k], None);
            }
        }),
    }
}

/// The shift of local point `l` from its original position `o`: the displacement of
/// its smoothed position `pos[l]`, along the normal of the smoothed neighbourhood (`l`
/// and its `m` neighbours `nb(0..m)`) with [`ShiftKind::Normal`], whole with
/// [`ShiftKind::Full`] or when the neighbourhood has no normal.
fn shift_of(
    l: usize,
    o: Pos,
    m: usize,
    nb: impl Fn(usize) -> usize,
    pos: &[Pos],
    shift: ShiftKind,
) -> f64 {
    let p = pos[l];
    let disp = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
    let full = (disp[0] * disp[0] + disp[1] * disp[1] + disp[2] * disp[2]).sqrt();
    let normal = match shift {
        ShiftKind::Full => None,
        ShiftKind::Normal => pca_normal(m + 1, |t| {
            let j = if t == 0 { l } else { nb(t - 1) };
            pos[j]
        }),
    };
    match normal {
        Some(nv) => (disp[0] * nv[0] + disp[1] * nv[1] + disp[2] * nv[2]).abs(),
        None => full,
    }
}

#[cfg(test)]
mod direct_tests {
    use super::{Region, ShiftWork};
    use crate::graph::Graph;
    use crate::scratch::Scratch;
    use pointsieve_core::detect::kth_distance;
    use pointsieve_core::ids::PointId;
    use pointsieve_core::neighbours::Index;
    use pointsieve_core::params::ShiftParams;
    use pointsieve_core::points::Points;

    /// A small bumpy plane with two outliers, ids deliberately not in order.
    fn tiny() -> Points {
        let mut x = Vec::new();
        let mut y = Vec::new();
        let mut z = Vec::new();
        for i in 0..7 {
            for j in 0..6 {
                x.push(i as f64 * 0.5 + 0.03 * ((i * j) % 3) as f64);
                y.push(j as f64 * 0.5);
                z.push(0.02 * ((i + 2 * j) % 4) as f64);
            }
        }
        x.push(1.5);
        y.push(1.2);
        z.push(1.0); // outlier above the plane
        x.push(9.0);
        y.push(9.0);
        z.push(3.0); // far isolated outlier
        let n = x.len();
        let id = (0..n as u64).map(|i| PointId((i * 17) % 101)).collect();
        Points::whole(x, y, z, id)
    }

    /// Independent smallest-eigenvector: analytic eigenvalues of the 3×3 covariance,
    /// then the null space of (C − λI) by the largest cross product of its rows.
    /// `None` when the middle eigenvalue is ≤ 1e-9 of the largest (collinear points).
    fn normal_analytic(c: [[f64; 3]; 3]) -> Option<[f64; 3]> {
        let p1 = c[0][1].powi(2) + c[0][2].powi(2) + c[1][2].powi(2);
        let q = (c[0][0] + c[1][1] + c[2][2]) / 3.0;
        let p2 = (c[0][0] - q).powi(2) + (c[1][1] - q).powi(2) + (c[2][2] - q).powi(2) + 2.0 * p1;
        let p = (p2 / 6.0).sqrt();
        let mut b = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                b[i][j] = (c[i][j] - if i == j { q } else { 0.0 }) / p;
            }
        }
        let det = b[0][0] * (b[1][1] * b[2][2] - b[1][2] * b[2][1])
            - b[0][1] * (b[1][0] * b[2][2] - b[1][2] * b[2][0])
            + b[0][2] * (b[1][0] * b[2][1] - b[1][1] * b[2][0]);
        let r = (det / 2.0).clamp(-1.0, 1.0);
        let phi = r.acos() / 3.0;
        let l_min = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
        let l_max = q + 2.0 * p * phi.cos();
        let l_mid = 3.0 * q - l_min - l_max;
        if l_mid <= 1e-9 * l_max {
            return None;
        }
        let m: Vec<[f64; 3]> = (0..3)
            .map(|i| [0, 1, 2].map(|j| c[i][j] - if i == j { l_min } else { 0.0 }))
            .collect();
        let cross = |a: [f64; 3], b: [f64; 3]| {
            [
                a[1] * b[2] - a[2] * b[1],
                a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0],
            ]
        };
        let cands = [cross(m[0], m[1]), cross(m[0], m[2]), cross(m[1], m[2])];
        let best = cands
            .iter()
            .max_by(|a, b| {
                let na: f64 = a.iter().map(|v| v * v).sum();
                let nb: f64 = b.iter().map(|v| v * v).sum();
                na.total_cmp(&nb)
            })
            .unwrap();
        let n = best.iter().map(|v| v * v).sum::<f64>().sqrt();
        Some(best.map(|v| v / n))
    }

    /// The global graph of `c`: every point's k-NN list from one in-core index.
    fn graph_of(c: &Points, k: usize) -> Graph {
        let index = Index::build(c);
        let (_, knn) = kth_distance(c, &index, k);
        let mut graph = Graph::new(c.len(), k, &Scratch::heap()).unwrap();
        for i in 0..c.len() {
            graph.set(i, knn.of(i).iter().map(|&j| crate::Slot(j)));
        }
        graph
    }

    /// Regression: a 300M-point run kept computing for about a minute after SIGTERM,
    /// inside the regions (no cancel check there). A cancelled run now stops at the next
    /// region or smoothing step, before writing any score.
    #[test]
    fn a_cancelled_run_stops_before_its_regions() {
        let c = tiny();
        let n = c.len();
        let k = 6;
        let p = ShiftParams {
            k,
            ..ShiftParams::paper()
        };
        let graph = graph_of(&c, k);
        let alive = vec![1u8; n];
        let mut work = ShiftWork::new(&Scratch::heap());
        let regions: Vec<Region> = (0..n)
            .map(|a| Region::of_runs(std::iter::once(a..a + 1)))
            .collect();
        let cancel = pointsieve_core::run::Cancel::new();
        cancel.request();
        let mut out = vec![-1.0; n];
        let pos = [&c.x[..], &c.y[..], &c.z[..]];
        let got = work.run(
            pos, &graph, &alive, 0.5, &p, &regions, None, &mut out, false, &cancel,
        );
        assert!(
            matches!(got, Err(pointsieve_core::Error::Interrupted)),
            "{got:?}"
        );
        assert!(out.iter().all(|&v| v == -1.0), "no score was written");
    }

    #[test]
    fn one_pass_matches_a_direct_computation() {
        let c = tiny();
        let n = c.len();
        let k = 6;
        let p = ShiftParams {
            k,
            ..ShiftParams::paper()
        };
        // Brute-force k-NN with (distance, id) order.
        let nn: Vec<Vec<(f64, usize)>> = (0..n)
            .map(|i| {
                let mut v: Vec<(f64, PointId, usize)> = (0..n)
                    .filter(|&j| j != i)
                    .map(|j| {
                        (
                            pointsieve_core::points::dist2(c.pos(i), c.pos(j)).sqrt(),
                            c.id[j],
                            j,
                        )
                    })
                    .collect();
                v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                v.into_iter().take(k).map(|(d, _, j)| (d, j)).collect()
            })
            .collect();
        let eps: f64 = nn.iter().map(|l| l[k - 1].0).sum::<f64>() / n as f64;
        let index = Index::build(&c);
        let (kth, _) = kth_distance(&c, &index, k);
        let eps_engine: f64 = kth.value.iter().sum::<f64>() / n as f64;
        assert!((eps - eps_engine).abs() < 1e-12);
        // ε–k neighbourhoods with fallback, weights, λ/μ smoothing.
        let hood: Vec<Vec<(f64, usize)>> = nn
            .iter()
            .map(|l| {
                let inside: Vec<(f64, usize)> = l.iter().copied().filter(|e| e.0 <= eps).collect();
                if inside.is_empty() { l.clone() } else { inside }
            })
            .collect();
        assert!(hood[n - 1].len() == k, "far outlier falls back to its k-NN");
        let w: Vec<Vec<f64>> = hood
            .iter()
            .map(|h| {
                let phi: Vec<f64> = h.iter().map(|e| 1.0 / e.0.max(1e-9 * eps)).collect();
                let s: f64 = phi.iter().sum();
                phi.iter().map(|f| f / s).collect()
            })
            .collect();
        let mut x: Vec<[f64; 3]> = (0..n).map(|i| c.pos(i)).collect();
        for _ in 0..p.iterations {
            for f in [p.lambda, p.mu] {
                let prev = x.clone();
                for i in 0..n {
                    let mut d = [0.0; 3];
                    for (e, wij) in hood[i].iter().zip(&w[i]) {
                        for a in 0..3 {
                            d[a] += wij * (prev[e.1][a] - prev[i][a]);
                        }
                    }
                    for a in 0..3 {
                        x[i][a] = prev[i][a] + f * d[a];
                    }
                }
            }
        }
        let shifts: Vec<f64> = (0..n)
            .map(|i| {
                let set: Vec<[f64; 3]> = std::iter::once(x[i])
                    .chain(hood[i].iter().map(|e| x[e.1]))
                    .collect();
                let disp = [0, 1, 2].map(|a| x[i][a] - c.pos(i)[a]);
                if set.len() < 3 {
                    return disp.iter().map(|v| v * v).sum::<f64>().sqrt();
                }
                let m = set.len() as f64;
                let mean = [0, 1, 2].map(|a| set.iter().map(|q| q[a]).sum::<f64>() / m);
                let mut cov = [[0.0; 3]; 3];
                for q in &set {
                    for r in 0..3 {
                        for s in 0..3 {
                            cov[r][s] += (q[r] - mean[r]) * (q[s] - mean[s]);
                        }
                    }
                }
                match normal_analytic(cov) {
                    Some(nv) => (disp[0] * nv[0] + disp[1] * nv[1] + disp[2] * nv[2]).abs(),
                    None => disp.iter().map(|v| v * v).sum::<f64>().sqrt(),
                }
            })
            .collect();
        // The engine's path: the whole chunk's k-NN into a graph, then the shift method.
        let graph = graph_of(&c, k);
        let alive = vec![1u8; n];
        let mut work = ShiftWork::new(&Scratch::heap());
        let mut got = vec![0.0; n];
        let whole = [Region::of_runs(std::iter::once(0..n))];
        let pos = [&c.x[..], &c.y[..], &c.z[..]];
        work.run(
            pos,
            &graph,
            &alive,
            eps_engine,
            &p,
            &whole,
            None,
            &mut got,
            false,
            &pointsieve_core::run::Cancel::new(),
        )
        .unwrap();
        // Regions of any size, in any order (here: runs of `len` slots, and a region of
        // two runs far apart), give the same bits: each region's closure is exact.
        for len in [1, 2, 5, 13] {
            let mut regions: Vec<Region> = (0..n)
                .step_by(len)
                .map(|a| Region::of_runs(std::iter::once(a..(a + len).min(n))))
                .collect();
            regions.reverse();
            let (a, b) = (regions.remove(0), regions.pop().unwrap());
            regions.push(Region::of_runs(a.runs.into_iter().chain(b.runs)));
            let mut split = vec![-1.0; n];
            work.run(
                pos,
                &graph,
                &alive,
                eps_engine,
                &p,
                &regions,
                None,
                &mut split,
                false,
                &pointsieve_core::run::Cancel::new(),
            )
            .unwrap();
            assert_eq!(
                split.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "regions of {len} slots"
            );
        }
        // A bound on the closures halves the regions until each closure fits (or its core
        // is too small to halve): the same bits. (Two regions: one region of every slot
        // is computed by slot, where no closure is gathered.)
        let two = [
            Region::of_runs(std::iter::once(0..n - 1)),
            Region::of_runs(std::iter::once(n - 1..n)),
        ];
        for cap in [n / 2, 20, 6] {
            work.bound_closures(Some(cap));
            let mut bounded = vec![-1.0; n];
            let stats = work
                .run(
                    pos,
                    &graph,
                    &alive,
                    eps_engine,
                    &p,
                    &two,
                    None,
                    &mut bounded,
                    false,
                    &pointsieve_core::run::Cancel::new(),
                )
                .unwrap();
            assert!(
                stats.halved > 0 && stats.regions > 1,
                "cap {cap}: {stats:?}"
            );
            assert_eq!(
                stats.regions,
                stats.halved + 2,
                "each halving adds one region"
            );
            assert_eq!(
                bounded.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "closures bounded at {cap}"
            );
        }
        work.bound_closures(None);
        for i in 0..n {
            assert!(
                (got[i] - shifts[i]).abs() < 1e-9,
                "point {i}: engine {} direct {}",
                got[i],
                shifts[i]
            );
        }
        let m = shifts.iter().sum::<f64>() / n as f64;
        let sd = (shifts.iter().map(|s| (s - m).powi(2)).sum::<f64>() / n as f64).sqrt();
        let t = m + p.sigma * sd;
        let removed: Vec<usize> = (0..n).filter(|&i| shifts[i] > t).collect();
        // Both outliers are caught by the threshold, and the engine's statistics agree.
        assert!(
            removed.contains(&(n - 1)) && removed.contains(&(n - 2)),
            "{removed:?}"
        );
        let fp = pointsieve_core::stats::FixedPoint::for_extent(15.0);
        let mut mo = pointsieve_core::stats::Moments::default();
        got.iter().for_each(|&v| mo.push(fp.quantise(v)));
        assert!((mo.mean(&fp) - m).abs() < 1e-9);
        assert!((mo.std_dev(&fp) - sd).abs() < 1e-9);
    }
}
