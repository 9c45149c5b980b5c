//! The paper's shift score over the global graph (`docs/method.md` §1 steps 3–7).
//!
//! With every point's exact k-NN list in the [`Graph`](crate::graph::Graph), the rest of the method needs
//! no spatial queries: ε–k neighbourhoods and their weights come from the lists, the
//! λ/μ steps are sparse products over the whole cloud in store order (neighbours sit in
//! nearby slots, so memory access stays local), and each shift is the displacement along
//! the normal of the smoothed neighbourhood. Nothing here depends on a chunk plan.

use super::sor::{gaussian_threshold, sor_exact, sor_sweep, too_few};
use super::{Detector, Needs, Rule};
use super::{clusters, density};
use crate::Slot;
use crate::engine::{HINT_FACTOR, PassCx};
use crate::scratch::{Scratch, ScratchVec};
use crate::store::{ChunkLimit, plan_chunks};
use pointsieve_core::Result;
use pointsieve_core::clusters::ClusterRule;
use pointsieve_core::detect::{plane_z_scores, sor_scores_of};
use pointsieve_core::normal::{plane_parts, plane_z};
use pointsieve_core::params::{ShiftParams, ShiftRule};
use pointsieve_core::stats::Moments;

mod regions;
pub use regions::{Region, RegionStats, ShiftWork, region_bytes_per_point};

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
    /// The plane round whose 32nd-neighbour distances `plane` holds: a round computes
    /// only the points that may have lost a neighbour since the round before if this
    /// detector ran that round (a shard step's new detector did not: it computes every
    /// point; a following step's kept engine did).
    plane_done: Option<usize>,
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
            plane_done: None,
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
        // A new detector (a shard step's, after a pass on another engine) has no reach
        // of the round before: it computes every alive point, which gives the same
        // scores, as the skip is exact.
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
        } else if round > 0 && self.plane_done == Some(round - 1) {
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
        self.plane_done = Some(round);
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
fn shift_regions(cx: &PassCx, k: usize, eps: f64, hops: usize) -> Vec<Region> {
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
        .map(|b| Region::of_cells(store, b))
        .collect()
}

/// How far past its plan a region's closure may grow before the region is halved
/// ([`ShiftWork::bound_closures`]): the plan's hop reach is an estimate, short where noise
/// points fall back to their whole k-NN list (closures of 1.5–2.2 times the plan at 20M
/// points), and halving costs the halves' overlapping hops, so only the regions far past
/// the plan are halved.
const CLOSURE_SLACK: usize = 2;

/// The bound of a region's closure in local points for `alive` points with lists of `k`
/// (None when a run fixes the regions' core points).
fn closure_cap(cx: &PassCx, k: usize) -> Option<usize> {
    cx.fixed_chunk_points().is_none().then(|| {
        (region_budget(cx.report.alive) / region_bytes_per_point(k)).saturating_mul(CLOSURE_SLACK)
    })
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
        self.work.bound_closures(closure_cap(cx, self.p.k));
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
                Some(store),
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
            "shifts of {alive} points in {} region(s) ({} halved, largest {} points), \
             loaded/alive {:.2} ({:.1} s: closure {:.1}, smoothing {:.1}, shifts {:.1}; \
             {:.2} neighbours a hood)",
            stats.regions,
            stats.halved,
            stats.largest,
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
