//! The paper's shift score over the global graph (`docs/method.md` §1 steps 3–7).
//!
//! With every point's exact k-NN list in the [`Graph`], the rest of the method needs
//! no spatial queries: ε–k neighbourhoods and their weights come from the lists, the
//! λ/μ steps are sparse products over the whole cloud in store order (neighbours sit in
//! nearby slots, so memory access stays local), and each shift is the displacement along
//! the normal of the smoothed neighbourhood. Nothing here depends on a chunk plan.

use super::sor::{gaussian_threshold, sor_exact, sor_sweep, too_few};
use super::{Detector, Needs, Rule};
use super::{clusters, density};
use crate::Slot;
use crate::engine::{HINT_FACTOR, PassCx};
use crate::graph::{BLOCK, Graph};
use crate::scratch::{GrowVec, Scratch, ScratchVec};
use crate::store::{ChunkLimit, plan_chunks};
use pointsieve_core::Result;
use pointsieve_core::clusters::ClusterRule;
use pointsieve_core::detect::{hood_weights, plane_z_scores, sor_scores_of};
use pointsieve_core::normal::pca_normal;
use pointsieve_core::normal::{plane_parts, plane_z};
use pointsieve_core::params::{ShiftKind, ShiftParams, ShiftRule};
use pointsieve_core::points::dist2;
use pointsieve_core::run::Cancel;
use pointsieve_core::smooth::{Hoods, Pos, step};
use pointsieve_core::stats::Moments;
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

/// What a run of the regions did, for the report.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RegionStats {
    /// Regions computed.
    pub regions: usize,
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
            local: None,
            smoothed: None,
            r: RegionBufs::default(),
        }
    }

    /// Computes the shift of every alive slot of `regions` (each a list of slot runs;
    /// together they must cover every slot once) into `out` (by slot; other slots are
    /// left as they are), from the original positions `orig` (by slot), the graph and
    /// the pass's ε. With `keep`, also keeps the smoothed positions
    /// ([`ShiftWork::smoothed`]).
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &mut self,
        orig: [&[f64]; 3],
        graph: &Graph,
        alive: &[u8],
        eps: f64,
        p: &ShiftParams,
        regions: &[Vec<std::ops::Range<usize>>],
        out: &mut [f64],
        keep: bool,
        cancel: &Cancel,
    ) -> Result<RegionStats> {
        let n = alive.len();
        if self.local.is_none() {
            self.local = Some(self.scratch.alloc::<u32>(n, "region-local.bin")?);
        }
        if keep && self.smoothed.is_none() {
            let f = |name: &str| self.scratch.alloc::<f64>(n, name);
            self.smoothed = Some([
                f("smooth-x-slot.bin")?,
                f("smooth-y-slot.bin")?,
                f("smooth-z-slot.bin")?,
            ]);
        }
        let factors = p.factors();
        let mut stats = RegionStats {
            regions: regions.len(),
            ..RegionStats::default()
        };
        for runs in regions {
            // A region of millions of points takes seconds: a cancelled run stops here.
            cancel.check()?;
            let t0 = std::time::Instant::now();
            let local = self.local.as_mut().expect("allocated above").as_mut_slice();
            let core = self.r.gather(
                runs,
                graph,
                alive,
                orig,
                eps,
                factors.len() + 1,
                local,
                &self.scratch,
            )?;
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
    /// (by slot) is all 0 on entry and marks the collected slots. Returns the core size.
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
        scratch: &Scratch,
    ) -> Result<usize> {
        let k = graph.k;
        self.k = k;
        let lists = graph.lists();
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
        let mut from = 0;
        for _ in 0..hops {
            let to = self.slots.len();
            // The neighbourhoods of the last hop's points, in parallel (neighbour slots
            // first), then their new neighbours numbered in order.
            self.nbr.resize(to * k, scratch)?;
            self.w.resize(to * k, scratch)?;
            self.size.resize(to, scratch)?;
            self.nbr.as_mut_slice()[from * k..to * k]
                .par_chunks_mut(BLOCK * k)
                .zip(self.w.as_mut_slice()[from * k..to * k].par_chunks_mut(BLOCK * k))
                .zip(self.size.as_mut_slice()[from..to].par_chunks_mut(BLOCK))
                .zip(self.slots.as_slice()[from..to].par_chunks(BLOCK))
                .for_each(|(((nbr, w), size), slots)| {
                    let mut d = vec![0.0; k];
                    for (t, &s) in slots.iter().enumerate() {
                        let s = s as usize;
                        let list = lists.of(s);
                        let l = list.len();
                        let ps = [ox[s], oy[s], oz[s]];
                        for (dj, &j) in d.iter_mut().zip(list) {
                            let j = j.index();
                            *dj = dist2(ps, [ox[j], oy[j], oz[j]]).sqrt();
                        }
                        let m = hood_weights(&d[..l], eps, &mut w[t * k..t * k + k]);
                        size[t] = m as u16;
                        for (o, j) in nbr[t * k..t * k + m].iter_mut().zip(list) {
                            *o = j.0;
                        }
                    }
                });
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
        }
        let m = self.slots.len();
        let slots = self.slots.as_slice();
        self.cur.resize(m, scratch)?;
        self.next.resize(m, scratch)?;
        self.cur
            .as_mut_slice()
            .par_iter_mut()
            .zip(slots.par_iter())
            .with_min_len(4096)
            .for_each(|(c, &s)| {
                let s = s as usize;
                *c = [ox[s], oy[s], oz[s]];
            });
        Ok(core)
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
                let p = pos[l];
                let disp = [p[0] - ox[s], p[1] - oy[s], p[2] - oz[s]];
                let full = (disp[0] * disp[0] + disp[1] * disp[1] + disp[2] * disp[2]).sqrt();
                let normal = match shift {
                    ShiftKind::Full => None,
                    ShiftKind::Normal => {
                        let nb = &nbr[l * k..l * k + size[l] as usize];
                        pca_normal(nb.len() + 1, |t| {
                            let j = if t == 0 { l } else { nb[t - 1] as usize };
                            pos[j]
                        })
                    }
                };
                *o = match normal {
                    Some(nv) => (disp[0] * nv[0] + disp[1] * nv[1] + disp[2] * nv[2]).abs(),
                    None => full,
                };
            });
        for (&s, &v) in slots[..core].iter().zip(self.vals.as_slice()) {
            out[s as usize] = v;
        }
        Ok(())
    }
}

/// The shift detector. With [`ShiftRule::Paper`] it is the paper's method (`docs/method.md` §1): passes of (graph
/// brought up to date, ε from its k-th distances, λ/μ smoothing, shifts along the
/// normals, T = m + c·σ) until `passes` or a pass that removes nothing.
///
/// With the default [`ShiftRule::Adaptive`] a run has phases:
/// 1. **clusters**: small detached blobs of the mutual k-NN graph, removed whole;
/// 2. **shift** passes with T = max(m + c·σ, a·ε); the first also removes the density
///    outliers (mean distance to the 16 nearest above its mean + 4σ); later ones cut
///    only while the tail above T is heavier than three times what the fitted Gaussian
///    predicts (a clean but rough surface's own tail is not);
/// 3. **plane** rounds: points whose distance off the plane of their 32 nearest
///    neighbours exceeds 6 times those neighbours' own spread across it, until a round
///    removes nothing (at most 3).
///
/// Every statistic is an exact global merge, so the result is the in-core one.
pub struct Shift {
    p: ShiftParams,
    passes: usize,
    work: ShiftWork,
    /// True until the cluster pass ran (if the rule has one).
    clusters: bool,
    phase: Phase,
    /// ε of the last shift pass (scales the plane test's spread floor).
    eps: f64,
    /// The plane rounds' working arrays by slot: each point's 32nd-neighbour distance
    /// from the round that last computed it, and which points to compute.
    plane: Option<(ScratchVec<f64>, ScratchVec<u8>)>,
    /// True until the first graph sweep ran.
    first: bool,
    /// From the first sweep (lists of 32 over the points alive then), by slot: the
    /// density score (mean distance to the 16 nearest) and an upper bound of the 16th
    /// distance, for the density test of the first shift pass.
    pre_density: Option<(ScratchVec<f64>, ScratchVec<f32>)>,
    /// From the first sweep, by slot: the plane score's parts ([`plane_parts`]) and an
    /// upper bound of the 32nd distance, for the first plane round.
    pre_plane: Option<PrePlane>,
    /// Stored points, and where the arrays of each phase come from.
    slots: usize,
    scratch: Scratch,
}

/// The first sweep's plane parts by slot (see [`Shift::pre_plane`]).
struct PrePlane {
    off: ScratchVec<f64>,
    spread: ScratchVec<f64>,
    reach: ScratchVec<f32>,
}

/// `v` rounded up to an f32 (an upper bound kept in 4 bytes).
fn up32(v: f64) -> f32 {
    let f = v as f32;
    if (f as f64) < v { f.next_up() } else { f }
}

/// Where an adaptive run is.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Clusters,
    Shift(usize),
    Plane(usize),
    Done,
}

/// Neighbours of the density test, and its c.
const DENSITY_K: usize = 16;
const DENSITY_SIGMA: f64 = 4.0;
/// A later shift pass cuts only if more points lie above T than this many times the
/// Gaussian tail 1 − Φ(3) predicts.
const TAIL_FACTOR: f64 = 3.0;
const GAUSS_TAIL_3: f64 = 0.001_349_898_031_630_094_6;
/// Neighbours, threshold and rounds of the plane test.
const PLANE_K: usize = 32;
const PLANE_Z: f64 = 6.0;
const PLANE_ROUNDS: usize = 3;

impl Shift {
    /// A detector with validated parameters for `slots` points; its working arrays come
    /// from `scratch` when the phase that uses them starts (so that the cluster, shift
    /// and plane arrays never exist at once).
    pub fn new(p: ShiftParams, passes: usize, slots: usize, scratch: &Scratch) -> Result<Shift> {
        let work = ShiftWork::new(scratch);
        let clusters = matches!(p.rule, ShiftRule::Adaptive { clusters: true, .. });
        let phase = if clusters {
            Phase::Clusters
        } else {
            Phase::Shift(0)
        };
        Ok(Shift {
            p,
            passes,
            work,
            clusters,
            phase,
            eps: 0.0,
            plane: None,
            first: true,
            pre_density: None,
            pre_plane: None,
            slots,
            scratch: scratch.clone(),
        })
    }

    fn adaptive(&self) -> bool {
        matches!(self.p.rule, ShiftRule::Adaptive { .. })
    }

    /// The phase after the shift passes.
    fn after_shift(&self) -> Phase {
        if self.adaptive() {
            Phase::Plane(0)
        } else {
            Phase::Done
        }
    }

    /// The first graph sweep, with lists of 32: the graph takes the first k of each,
    /// and each list's density score and plane parts are kept ([`Shift::pre_density`],
    /// [`Shift::pre_plane`]), so that the density test and the first plane round
    /// compute again only the points that lost one of their nearest since.
    fn first_sweep(&mut self, cx: &mut PassCx) -> Result<(Moments, u64)> {
        let n = self.slots;
        let sc = &self.scratch;
        let mut dens = sc.alloc::<f64>(n, "density-pre.bin")?;
        let mut dreach = sc.alloc::<f32>(n, "density-pre-reach.bin")?;
        let mut off = sc.alloc::<f64>(n, "plane-pre-off.bin")?;
        let mut spread = sc.alloc::<f64>(n, "plane-pre-spread.bin")?;
        let mut preach = sc.alloc::<f32>(n, "plane-pre-reach.bin")?;
        // The lists are folded as they are found (the graph's first k and a summary
        // kept, not 32 of them), so the graph's chunk plan holds; the halo is the 32
        // nearest's, or most lists would need an exact search.
        let halo = cx.knn_halo(PLANE_K);
        let (d, dr, o, sp, pr) = (
            dens.as_mut_slice(),
            dreach.as_mut_slice(),
            off.as_mut_slice(),
            spread.as_mut_slice(),
            preach.as_mut_slice(),
        );
        let got = cx.update_graph_wide(
            halo,
            PLANE_K,
            |x, dist, pos| {
                let len = dist.len();
                // As `sor_scores` (and `sor_exact`) sum the 16 nearest: in list order.
                let l16 = len.min(DENSITY_K);
                let mut sum = 0.0;
                for &d in &dist[..l16] {
                    sum += d;
                }
                let mean = if l16 > 0 { sum / l16 as f64 } else { 0.0 };
                let r16 = if len >= DENSITY_K {
                    up32(dist[DENSITY_K - 1])
                } else {
                    f32::INFINITY
                };
                let (a, b) = plane_parts(x, len, |t| pos[t]);
                let r32 = if len == PLANE_K {
                    up32(dist[PLANE_K - 1])
                } else {
                    f32::INFINITY
                };
                (mean, r16, a, b, r32)
            },
            |s, (mean, r16, a, b, r32)| {
                d[s] = mean;
                dr[s] = r16;
                o[s] = a;
                sp[s] = b;
                pr[s] = r32;
            },
        );
        let got = got?;
        self.pre_density = Some((dens, dreach));
        self.pre_plane = Some(PrePlane {
            off,
            spread,
            reach: preach,
        });
        Ok(got)
    }

    /// Density outliers of the alive points: mean distance to the 16 nearest above
    /// its mean + 4σ (one SOR sweep into the score array, or, after the first sweep
    /// kept the scores, a sweep of the points that lost one of their 16 nearest since).
    fn density(&mut self, cx: &mut PassCx) -> Result<ScratchVec<Slot>> {
        // The pass's reported halo stays the graph sweep's.
        let halo = cx.report.halo;
        let m = match self.pre_density.take() {
            Some((dens, reach)) => {
                let mut pick = self.scratch.alloc::<u8>(self.slots, "density-pick.bin")?;
                cx.alive_slots(pick.as_mut_slice());
                let (d, score) = (dens.as_slice(), cx.scores_mut());
                for (s, &p) in pick.as_slice().iter().enumerate() {
                    if p != 0 {
                        score[s] = d[s];
                    }
                }
                drop(dens);
                let bits = cx.removed_bits(1, &self.scratch)?;
                let r = reach.as_slice();
                cx.keep_near(bits.as_slice(), |s| r[s] as f64, pick.as_mut_slice());
                let again = pick.as_slice().iter().filter(|&&p| p != 0).count();
                cx.log(&format!(
                    "density: {again} points lost one of their 16 nearest since the first sweep"
                ));
                let h = if cx.goes_direct(pick.as_slice()) {
                    0.0
                } else {
                    cx.knn_halo(DENSITY_K)
                };
                let hint = |s: usize| r[s] as f64 * HINT_FACTOR;
                cx.sweep_some(
                    h,
                    Some(pick.as_slice()),
                    Some(&hint),
                    None,
                    |c, idx, select| sor_scores_of(c, idx, DENSITY_K, select),
                    |store, state, gid, pos, reach| {
                        (sor_exact(store, state, gid, pos, reach, DENSITY_K), reach)
                    },
                )?
            }
            None => sor_sweep(cx, DENSITY_K)?,
        };
        let m = cx.reduce("density", m)?;
        cx.report.halo = halo;
        let t = gaussian_threshold(
            m.mean(cx.fp()),
            m.std_dev(cx.fp()),
            DENSITY_SIGMA,
            cx.quantum(),
        );
        density::outliers(cx, t, DENSITY_K, &self.scratch)
    }

    /// One round of the plane test. The first round computes every alive point; later
    /// ones only the points that may have lost a neighbour in the round before (one
    /// removed within their 32nd-neighbour distance): the others have the same 32
    /// nearest, so the same score, bit for bit, and keep it.
    fn plane(&mut self, cx: &mut PassCx, eps: f64, round: usize) -> Result<Rule> {
        let k = PLANE_K;
        // The spread floor: a coordinate step (exactly coplanar neighbours would make
        // any rounding off the plane infinite), or a tiny fraction of ε without one.
        let floor = cx.quantum().max(1e-9 * eps).max(f64::MIN_POSITIVE);
        if self.plane.is_none() {
            // The shift passes are over: their buffers and the graph go before the plane
            // arrays come.
            self.work.release();
            cx.release_graph()?;
            self.plane = Some((
                self.scratch.alloc::<f64>(self.slots, "plane-reach.bin")?,
                self.scratch.alloc::<u8>(self.slots, "plane-pick.bin")?,
            ));
        }
        let (reach, pick) = self.plane.as_mut().expect("allocated above");
        cx.alive_slots(pick.as_mut_slice());
        // A shard step starts each pass anew (no reach of the round before, and its store
        // holds only the alive points): it computes every alive point, which gives the
        // same scores, as the skip is exact.
        let pre = if round == 0 {
            self.pre_plane.take()
        } else {
            None
        };
        if let Some(pre) = pre {
            // The first sweep's scores, of the 32 nearest then: kept where none of them
            // was removed since (the others are computed below).
            let (o, sp, pr) = (
                pre.off.as_slice(),
                pre.spread.as_slice(),
                pre.reach.as_slice(),
            );
            let (r, score) = (reach.as_mut_slice(), cx.scores_mut());
            for (s, &p) in pick.as_slice().iter().enumerate() {
                if p != 0 {
                    score[s] = o[s] / sp[s].max(floor);
                    r[s] = pr[s] as f64;
                }
            }
            let bits = cx.removed_bits(1, &self.scratch)?;
            cx.keep_near(bits.as_slice(), |s| pr[s] as f64, pick.as_mut_slice());
        } else if round > 0 && !cx.is_shard() {
            let bits = cx.removed_bits(cx.pass() - 1, &self.scratch)?;
            let r = reach.as_slice();
            cx.keep_near(bits.as_slice(), |s| r[s], pick.as_mut_slice());
        }
        let again = pick.as_slice().iter().filter(|&&p| p != 0).count();
        cx.log(&format!("plane round {round}: {again} points to compute"));
        // No halo (reported as 0) when the points are computed by exact searches alone.
        let halo = if cx.goes_direct(pick.as_slice()) {
            0.0
        } else {
            cx.knn_halo(k)
        };
        cx.report.halo = halo;
        // Chunks keep every core point's 32-NN list: plan them for that (planned for
        // the graph's k = 10, the default peaked at 88 MB of heap under 64 MiB).
        cx.plan_for(Needs::Graph { k });
        let m = cx.sweep_some(
            halo,
            Some(pick.as_slice()),
            None,
            Some(reach.as_mut_slice()),
            |c, idx, select| plane_z_scores(c, idx, k, floor, select),
            |store, state, gid, pos, reach| {
                let nn = store.knn_exact(pos, gid, k, state, reach);
                let axes = store.axes();
                let z = plane_z(
                    pos,
                    nn.len(),
                    |t| {
                        let s = nn[t].2.index();
                        [axes[0][s], axes[1][s], axes[2][s]]
                    },
                    floor,
                );
                let r = if nn.len() == k {
                    nn[k - 1].0.sqrt()
                } else {
                    f64::INFINITY
                };
                (z, r)
            },
        )?;
        // Merged (and, in a shard, every owned point's 32 nearest certified) before the
        // rule judges the scores.
        let m = cx.reduce("plane", m)?;
        cx.report.mean = m.mean(cx.fp());
        cx.report.std_dev = m.std_dev(cx.fp());
        cx.report.gaussian_threshold = PLANE_Z;
        Ok(Rule::Above(PLANE_Z))
    }
}

/// The floor of the region buffers the shift computation plans for (a region's points
/// times [`region_bytes_per_point`]). Small regions cost time: their closure of 2N + 1
/// hops is several times their core (loaded/core 8.7–9.3 with about 100k-point regions,
/// 1.4 with 1.5M, on a 2M-point scene).
const REGION_BYTES_MIN: usize = 512 << 20;

/// Region buffer bytes planned per alive point above the floor. The closure does not
/// shrink with the cloud: where noise points fall back to their whole k-NN list, chains
/// of them reach metres in a few hops whatever the density (0.5–5× a region's core at
/// 300M points of the generated 200 m scene with 3M-point regions), so a denser cloud
/// needs regions of more points to keep that band a small part of them. At 8 bytes the
/// buffers stay a tenth of the global arrays (about 85 bytes a point).
const REGION_BYTES_PER_POINT: usize = 8;

/// The region buffers planned for `alive` points: the buffers are scratch arrays (files
/// beyond the heap share), so this is disk, not heap; and only a plan: the closure is
/// found exactly (the hop estimate of [`shift_regions`] is too short where points fall
/// back to their whole list, so buffers exceed it).
fn region_budget(alive: u64) -> usize {
    usize::try_from(alive)
        .unwrap_or(usize::MAX)
        .saturating_mul(REGION_BYTES_PER_POINT)
        .max(REGION_BYTES_MIN)
}

/// The regions of the shift computation: blocks of cells whose alive points plus their
/// `hops`-hop closure (about `hops` ε-neighbourhood radii around the block, an estimate:
/// the closure is found exactly) hold about [`region_budget`] of buffers, or at most the
/// core points of a chunk when a run fixes them (so that tests can make regions small).
fn shift_regions(cx: &PassCx, k: usize, eps: f64, hops: usize) -> Vec<Vec<std::ops::Range<usize>>> {
    /// The planned reach of a hop, as a fraction of ε (most ε–k neighbours lie inside ε;
    /// the fallback lists of isolated points reach much further, so loads exceed it).
    const HOP_REACH: f64 = 0.6;
    let store = cx.store();
    let limit = match cx.fixed_chunk_points() {
        Some(n) => ChunkLimit::Core(n),
        None => ChunkLimit::Loaded(
            (region_budget(cx.report.alive) / region_bytes_per_point(k)) as u64,
            hops as f64 * eps * HOP_REACH,
        ),
    };
    plan_chunks(store, limit)
        .into_iter()
        .map(|b| store.runs(b).filter(|r| !r.is_empty()).collect())
        .collect()
}

/// The steps of [`Shift::pass`] in a graph pass.
impl Shift {
    /// Brings the graph up to date and returns ε from its k-th distances (also kept as
    /// `self.eps` and in the report).
    fn graph_eps(&mut self, cx: &mut PassCx) -> Result<f64> {
        let halo = cx.knn_halo(self.p.k);
        cx.report.halo = halo;
        // Bring the graph up to date (ε from its k-th distances), then the method over
        // the whole graph. The adaptive rule's first sweep also keeps what its density
        // test and first plane round need (a shard step's detector lives for one pass).
        let fuse = self.first && self.adaptive() && !cx.smooth_only() && !cx.is_shard();
        self.first = false;
        let (m1, queries) = if fuse {
            self.first_sweep(cx)?
        } else {
            cx.update_graph(halo)?
        };
        // ε: the mean k-th distance, exact once each list is.
        let m1 = cx.reduce_graph("eps", m1, 0)?;
        cx.report.knn_queries = queries;
        let eps = m1.mean(cx.fp());
        cx.report.eps = eps;
        self.eps = eps;
        cx.log(&format!(
            "graph up to date: {queries} k-NN lists computed, ε {eps:.6}"
        ));
        Ok(eps)
    }

    /// The cluster pass (first, once): blobs go before they bias m and σ.
    fn cluster_pass(&mut self, cx: &mut PassCx) -> Result<Rule> {
        self.clusters = false;
        let mut labels = self.scratch.alloc::<u32>(self.slots, "cluster-label.bin")?;
        let mut sizes = self.scratch.alloc::<u32>(self.slots, "cluster-size.bin")?;
        cx.report.stage = "clusters".into();
        let rule = ClusterRule::default();
        let found = clusters::find(cx, &rule, &mut labels, &mut sizes, &self.scratch)?;
        Ok(Rule::Listed(found))
    }

    /// Fills the scores with the shifts of the `alive` points (over regions of the
    /// graph, at radius `eps`) and returns their merged moments.
    fn shift_scores(&mut self, cx: &mut PassCx, eps: f64, alive: u64) -> Result<Moments> {
        let tr = std::time::Instant::now();
        let regions = shift_regions(cx, self.p.k, eps, self.p.steps() + 1);
        let keep = cx.smooth_only();
        let (p, work) = (&self.p, &mut self.work);
        let (stats, m2) = cx.fill_scores(|store, graph, out, cancel| {
            let (graph, alive) = graph.expect("the engine keeps a graph for Needs::Graph");
            work.run(
                store.axes(),
                graph,
                alive,
                eps,
                p,
                &regions,
                out,
                keep,
                cancel,
            )
        })?;
        if keep {
            cx.keep_smoothed(self.work.smoothed());
        }
        cx.report.regions = stats.regions;
        cx.report.region_loaded = stats.loaded;
        cx.log(&format!(
            "shifts of {alive} points in {} region(s), loaded/alive {:.2} ({:.1} s: closure \
             {:.1}, smoothing {:.1}, shifts {:.1}; {:.2} neighbours a hood)",
            stats.regions,
            stats.loaded as f64 / alive.max(1) as f64,
            tr.elapsed().as_secs_f64(),
            stats.seconds[0],
            stats.seconds[1],
            stats.seconds[2],
            stats.entries as f64 / stats.loaded.max(1) as f64,
        ));
        cx.reduce_graph("shift-scores", m2, self.p.steps() + 1)
    }

    /// The rule of a shift pass over `alive` points from the shifts' moments `m2` (and
    /// the density test's list `dense`, in the adaptive rule's first shift pass).
    fn shift_rule(
        &self,
        cx: &mut PassCx,
        alive: u64,
        eps: f64,
        m2: Moments,
        dense: Option<ScratchVec<Slot>>,
    ) -> Result<Rule> {
        let (mean, sd) = (m2.mean(cx.fp()), m2.std_dev(cx.fp()));
        cx.report.mean = mean;
        cx.report.std_dev = sd;
        let mut t = gaussian_threshold(mean, sd, self.p.sigma, cx.quantum());
        cx.report.gaussian_threshold = t;
        if let ShiftRule::Adaptive { eps_floor, .. } = self.p.rule {
            // A rough clean surface has a wide Gaussian tail of its own: no shift below
            // a·ε (a fraction of the typical k-NN radius) is judged noise.
            t = t.max(eps_floor * eps);
        }
        if cx.smooth_only() {
            cx.report.threshold = t;
            return Ok(Rule::Stop);
        }
        if let Some(dense) = dense {
            return Ok(Rule::AboveOrListed(t, dense));
        }
        if self.adaptive() {
            let own = Moments {
                n: cx.count_above(t),
                ..Moments::default()
            };
            let above = cx.reduce("tail", own)?.n;
            if (above as f64) <= TAIL_FACTOR * GAUSS_TAIL_3 * alive as f64 {
                // The tail is no heavier than a clean surface's: the shift phase ends.
                cx.report.threshold = t;
                cx.report.stage = "shift (tail within 3x the Gaussian's: not cut)".into();
                return Ok(Rule::Skip);
            }
        }
        Ok(Rule::Above(t))
    }
}

impl Detector for Shift {
    fn name(&self) -> &'static str {
        "shift"
    }

    fn needs(&self) -> Needs {
        Needs::Graph { k: self.p.k }
    }

    fn max_passes(&self) -> usize {
        if self.adaptive() {
            self.clusters as usize + self.passes + PLANE_ROUNDS
        } else {
            self.passes
        }
    }

    fn another_pass(&mut self, removed: u64) -> bool {
        self.phase = match self.phase {
            Phase::Clusters => Phase::Shift(0),
            Phase::Shift(i) if removed == 0 || i + 1 >= self.passes => self.after_shift(),
            Phase::Shift(i) => Phase::Shift(i + 1),
            Phase::Plane(i) if removed == 0 || i + 1 >= PLANE_ROUNDS => Phase::Done,
            Phase::Plane(i) => Phase::Plane(i + 1),
            Phase::Done => Phase::Done,
        };
        self.phase != Phase::Done
    }

    fn replay(&mut self, removed: u64, eps: f64) -> bool {
        // The cluster and shift passes set ε (the plane rounds use the last one's).
        if matches!(self.phase, Phase::Clusters | Phase::Shift(_)) {
            self.eps = eps;
        }
        self.another_pass(removed)
    }

    fn pass(&mut self, cx: &mut PassCx) -> Result<Rule> {
        let k = self.p.k;
        let alive = cx.report.alive;
        if alive
            <= k.max(if matches!(self.phase, Phase::Plane(_)) {
                PLANE_K
            } else {
                0
            }) as u64
        {
            cx.warn(too_few(cx.pass(), alive, k));
            return Ok(Rule::Stop);
        }
        if let Phase::Plane(round) = self.phase {
            cx.report.stage = "plane".into();
            return self.plane(cx, self.eps, round);
        }
        let eps = self.graph_eps(cx)?;
        if !cx.smooth_only() && self.clusters && self.phase == Phase::Clusters {
            return self.cluster_pass(cx);
        }
        if eps <= 0.0 {
            let pass = cx.pass();
            cx.warn(format!(
                "pass {pass}: ε = 0 (every point has k duplicates): nothing could be judged"
            ));
            return Ok(Rule::Stop);
        }
        let first = self.phase == Phase::Shift(0);
        // The density test of the adaptive rule's first shift pass is measured on the
        // same points as the shifts (it uses the score array first).
        let dense = if self.adaptive() && first && !cx.smooth_only() {
            Some(self.density(cx)?)
        } else {
            None
        };
        let m2 = self.shift_scores(cx, eps, alive)?;
        self.shift_rule(cx, alive, eps, m2, dense)
    }
}

#[cfg(test)]
mod direct_tests {
    use super::ShiftWork;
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
        let regions: Vec<Vec<std::ops::Range<usize>>> = (0..n)
            .map(|a| std::iter::once(a..a + 1).collect())
            .collect();
        let cancel = pointsieve_core::run::Cancel::new();
        cancel.request();
        let mut out = vec![-1.0; n];
        let pos = [&c.x[..], &c.y[..], &c.z[..]];
        let got = work.run(
            pos, &graph, &alive, 0.5, &p, &regions, &mut out, false, &cancel,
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
        let whole = [std::iter::once(0..n).collect::<Vec<_>>()];
        let pos = [&c.x[..], &c.y[..], &c.z[..]];
        work.run(
            pos,
            &graph,
            &alive,
            eps_engine,
            &p,
            &whole,
            &mut got,
            false,
            &pointsieve_core::run::Cancel::new(),
        )
        .unwrap();
        // Regions of any size, in any order (here: runs of `len` slots, and a region of
        // two runs far apart), give the same bits: each region's closure is exact.
        for len in [1, 2, 5, 13] {
            let mut regions: Vec<Vec<std::ops::Range<usize>>> = (0..n)
                .step_by(len)
                .map(|a| std::iter::once(a..(a + len).min(n)).collect())
                .collect();
            regions.reverse();
            let (a, b) = (regions.remove(0), regions.pop().unwrap());
            regions.push(a.into_iter().chain(b).collect());
            let mut split = vec![-1.0; n];
            work.run(
                pos,
                &graph,
                &alive,
                eps_engine,
                &p,
                &regions,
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
