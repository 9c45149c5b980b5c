//! The pass loop: passes of (sweep, merge, judge) over the store, until the pass limit
//! or a pass that removes nothing.
//!
//! ```text
//!  per pass:  detector.pass(cx) ──▶ scores by slot (through the sweeps of PassCx:
//!                                    chunks with halos on a loader thread, exact
//!                                    searches for what a chunk cannot certify)
//!             rule (threshold from exact global merges) ──▶ state by id
//! ```
//!
//! A core point whose k-NN a chunk could not certify is recomputed by an exact search,
//! so the output does not depend on the chunk plan or the thread count.

use crate::Slot;
use crate::chunk::Chunk;
use crate::detect::{self, Detector, Needs, Rule};
use crate::graph::{Graph, is_set};
use crate::report::{Histogram, PassReport};
use crate::scratch::{Scratch, ScratchVec};
use crate::store::{CellBox, ChunkLimit, Store, StoredId, plan_chunks, with_ids};
use crate::sweep::for_each_chunk;
use pointsieve_core::detect::Scores;
use pointsieve_core::error::ShardStop;
use pointsieve_core::ids::{PointId, PointState};
use pointsieve_core::neighbours::{Index, knn_fold};
use pointsieve_core::params::Params;
use pointsieve_core::points::{Region, dist2};
use pointsieve_core::run::{Cancel, Progress};
use pointsieve_core::stats::{FixedPoint, Moments};
use pointsieve_core::{Error, Result};
use rayon::prelude::*;
use std::time::Instant;

/// A sweep over the points of a mask computes them by exact searches straight in the
/// store (no chunk loaded) when they are at most one in this many of the alive points:
/// they sit all over the cloud, so a sweep would load and index nearly every chunk.
const DIRECT_FRACTION: u64 = 8;
/// Slots per block of those exact searches (each block's picks run in parallel).
const DIRECT_BLOCK: usize = 1 << 16;
/// A direct search's guess of a list's new k-th distance, over its old one (removals
/// only push it out); a guess that falls short costs a ring search, not exactness.
pub const HINT_FACTOR: f64 = 1.25;

/// How the engine runs, beyond the detector's parameters.
#[derive(Debug, Clone)]
pub struct EngineOptions {
    /// Memory budget in bytes (sets the chunk size).
    pub memory: u64,
    /// Override: core points per chunk.
    pub chunk_points: Option<usize>,
    /// Smallest coordinate step of the inputs (LAS scale): scores closer to the mean
    /// than half of it cannot be told apart from it, so they are never judged outliers.
    pub quantum: f64,
    /// Length of the cloud's bounding-box diagonal (sets the fixed-point unit).
    pub diagonal: f64,
    /// Keep the smoothed positions (smoothing only, one pass, nothing removed).
    pub smooth_only: bool,
}

/// What a run of passes produced, beyond the point states.
#[derive(Debug, Clone, Default)]
pub struct PassesSummary {
    /// One report per pass run.
    pub passes: Vec<PassReport>,
    /// Warnings (degenerate input and the like).
    pub warnings: Vec<String>,
    /// Most chunks of any pass.
    pub chunks: usize,
    /// Core points a chunk could not certify, recomputed by an exact search.
    pub resolved: u64,
    /// Core points per chunk the plan aimed at.
    pub chunk_target: u64,
}

/// Where the global statistics of a pass are merged: every reduction a detector makes
/// (score moments, counts) goes through [`PassCx::reduce`] to here. A one-machine run
/// holds every point, so its partial is the global value ([`Local`]); a shard of a
/// sharded run hands its partial to the other shards' and gets the merged value back.
pub trait Reduce {
    /// The global value of reduction `key` of `pass`, given this process's partial.
    fn reduce(&mut self, pass: usize, key: &str, partial: Moments) -> Result<Moments>;
}

/// The reduction of a run that holds the whole cloud: the identity.
pub struct Local;

impl Reduce for Local {
    fn reduce(&mut self, _pass: usize, _key: &str, partial: Moments) -> Result<Moments> {
        Ok(partial)
    }
}

/// What makes a store a shard of a larger cloud: the slots whose results this process
/// owns (the shard's core), and the box within which the store holds every point of
/// the cloud (core box plus halo; faces beyond the cloud open).
pub struct ShardView {
    /// 1 for the slots of the shard's core points.
    pub own: Vec<u8>,
    /// The completely loaded box.
    pub complete: Region,
    /// By slot, a radius within which the store also holds every point of the cloud
    /// about that slot's point (0 for none; empty: none anywhere): a shard loads the
    /// ball of a point whose k nearest reach beyond the box rather than a wider box.
    pub ball: Vec<f64>,
}

/// The global k-NN graph and its flags by slot, for detectors that need one.
pub struct GraphState {
    /// Every alive point's exact k-NN list.
    pub graph: Graph,
    /// 1 where the slot's point is alive.
    pub alive: ScratchVec<u8>,
    /// Stale lists, one bit a slot (`graph::is_set`).
    stale: ScratchVec<u64>,
}

/// The engine: the store, the state of every point, the scores, and the detector.
pub struct Engine {
    store: Store,
    /// By global id.
    state: ScratchVec<PointState>,
    /// The same states by store slot, kept in step with `state`: the passes' loops over
    /// slots read it in order (by id, each was a random access, a cache miss at 20M
    /// points: the late plane rounds' and stale-list passes' time went to such loops).
    live: ScratchVec<PointState>,
    /// By store slot: a chunk's core points are runs of slots, so a sweep writes this
    /// nearly in order (by id, a 300M-point run rewrote its pages scattered over the
    /// whole file for every chunk, and the kernel wrote them back over and over).
    score: ScratchVec<f64>,
    /// Smoothed positions by id (smoothing only).
    smoothed: Option<[ScratchVec<f64>; 3]>,
    graph: Option<GraphState>,
    detector: Box<dyn Detector>,
    passes: usize,
    limit: ChunkLimit,
    fp: FixedPoint,
    opts: EngineOptions,
    /// Set for a shard of a sharded run, with each slot's k-th neighbour distance of
    /// the pass (NaN where not computed) for certifying the owned points.
    shard: Option<(ShardView, Vec<f64>)>,
}

/// How a pass ended, for the pass loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PassEnd {
    /// The detector stopped the run (no rule applied).
    Stop,
    /// A rule was applied (or the pass was skipped, counting 0): the points removed in
    /// this store, for the detector's [`Detector::another_pass`].
    Removed(u64),
}

impl Engine {
    /// An engine over `store` (built from the points whose `state` is not ignored),
    /// with the detector of `params`. Its arrays come from `scratch`.
    pub fn new(
        params: &Params,
        store: Store,
        state: ScratchVec<PointState>,
        opts: EngineOptions,
        scratch: &Scratch,
    ) -> Result<Engine> {
        let n = state.len();
        let detector = detect::build(params, store.len(), scratch)?;
        let needs = detector.needs();
        let graph = match needs {
            Needs::Graph { k } => Some(GraphState {
                graph: Graph::new(store.len(), k, scratch)?,
                alive: scratch.alloc::<u8>(store.len(), "alive.bin")?,
                stale: scratch.alloc::<u64>(store.len().div_ceil(64), "stale.bin")?,
            }),
            _ => None,
        };
        let max_passes = detector.max_passes();
        let max_loaded = detect::max_loaded_points(opts.memory, needs);
        let limit = match opts.chunk_points {
            Some(c) => ChunkLimit::Core(c as u64),
            None => ChunkLimit::Loaded(max_loaded, 0.0),
        };
        let mut live = scratch.alloc::<PointState>(store.len(), "state-by-slot.bin")?;
        fill_by_slot(&store, state.as_slice(), live.as_mut_slice());
        Ok(Engine {
            live,
            score: scratch.alloc::<f64>(store.len(), "score.bin")?,
            smoothed: if opts.smooth_only {
                Some([
                    scratch.alloc::<f64>(n, "smooth-x.bin")?,
                    scratch.alloc::<f64>(n, "smooth-y.bin")?,
                    scratch.alloc::<f64>(n, "smooth-z.bin")?,
                ])
            } else {
                None
            },
            graph,
            detector,
            passes: if opts.smooth_only { 1 } else { max_passes },
            limit,
            fp: FixedPoint::for_extent(opts.diagonal),
            store,
            state,
            opts,
            shard: None,
        })
    }

    /// Makes this engine a shard of a larger cloud (see [`ShardView`]): reductions count
    /// only the owned slots, and a reduction fails with [`ShardStop::Uncertified`] if an
    /// owned point's neighbours of the pass reach beyond the complete box.
    pub fn set_shard(&mut self, view: ShardView) {
        let n = self.store.len();
        self.shard = Some((view, vec![f64::NAN; n]));
    }

    /// Sets the state of every stored point (by id) to `of(id)`, the by-slot copy kept
    /// in step. A following shard step that keeps its engine from one pass to the next
    /// takes the merged states after each pass this way: its halo's points are judged
    /// by the shards that own them, not by this store's rule (their scores here are not
    /// certified), and the k-NN lists that lost a neighbour are then stale as in a
    /// one-machine run's next pass.
    pub fn set_states(&mut self, of: impl Fn(usize) -> PointState + Sync) {
        self.state
            .as_mut_slice()
            .par_iter_mut()
            .enumerate()
            .with_min_len(4096)
            .for_each(|(i, s)| *s = of(i));
        fill_by_slot(&self.store, self.state.as_slice(), self.live.as_mut_slice());
    }

    /// The score of every stored point by slot (the last one computed).
    pub fn scores_by_slot(&self) -> &[f64] {
        self.score.as_slice()
    }

    /// The detector.
    pub fn detector_mut(&mut self) -> &mut dyn Detector {
        self.detector.as_mut()
    }

    /// Core points per chunk the plan aims at.
    pub fn chunk_target(&self) -> u64 {
        match self.limit {
            ChunkLimit::Core(c) => c,
            ChunkLimit::Loaded(n, _) => n,
        }
    }

    /// The store.
    pub fn store(&self) -> &Store {
        &self.store
    }

    /// The state of every point, by global id.
    pub fn state(&self) -> &[PointState] {
        self.state.as_slice()
    }

    /// The smoothed positions by id (about the store's origin), when kept.
    pub fn smoothed(&self) -> Option<[&[f64]; 3]> {
        self.smoothed
            .as_ref()
            .map(|s| [s[0].as_slice(), s[1].as_slice(), s[2].as_slice()])
    }

    /// The last score of every stored point, by global id (0 for ignored points).
    pub fn scores_by_id(&self, scratch: &Scratch) -> Result<ScratchVec<f64>> {
        let mut out = scratch.alloc::<f64>(self.state.len(), "score-by-id.bin")?;
        let (o, score) = (out.as_mut_slice(), self.score.as_slice());
        with_ids!(self.store.ids(), ids => for (g, &v) in ids.iter().zip(score) {
            o[g.id().index()] = v;
        });
        Ok(out)
    }

    /// Runs the passes.
    pub fn run(&mut self, cancel: &Cancel, progress: &dyn Progress) -> Result<PassesSummary> {
        let mut sum = PassesSummary {
            chunk_target: self.chunk_target(),
            ..PassesSummary::default()
        };
        for pass in 1..=self.passes {
            let (pr, end) = self.run_pass(pass, &mut Local, cancel, progress, &mut sum)?;
            sum.passes.push(pr);
            let stop = match end {
                PassEnd::Stop => true,
                PassEnd::Removed(n) => !self.detector.another_pass(n),
            };
            if stop {
                break;
            }
        }
        Ok(sum)
    }

    /// Runs pass `pass` on the current states, its reductions merged by `reduce`, and
    /// applies its rule. Chunk counts and warnings go into `sum`.
    pub fn run_pass(
        &mut self,
        pass: usize,
        reduce: &mut (dyn Reduce + Send + Sync),
        cancel: &Cancel,
        progress: &dyn Progress,
        sum: &mut PassesSummary,
    ) -> Result<(PassReport, PassEnd)> {
        let tp = Instant::now();
        progress.stage(&format!("pass {pass}"), 0);
        let own_alive = Moments {
            n: self.own_alive(),
            ..Moments::default()
        };
        let alive = reduce.reduce(pass, "alive", own_alive)?.n;
        let mut pr = PassReport {
            pass,
            alive,
            ..PassReport::default()
        };
        let (shard, reach) = match self.shard.as_mut() {
            Some((v, r)) => {
                r.fill(f64::NAN);
                (Some(&*v), Some(r.as_mut_slice()))
            }
            None => (None, None),
        };
        let mut cx = PassCx {
            store: &self.store,
            state: self.state.as_slice(),
            live: self.live.as_slice(),
            score: &mut self.score,
            smoothed: self.smoothed.as_mut(),
            graph: self.graph.as_mut(),
            limit: self.limit,
            memory: self.opts.memory,
            fp: self.fp,
            quantum: self.opts.quantum,
            smooth_only: self.opts.smooth_only,
            pass,
            cancel,
            progress,
            report: &mut pr,
            warnings: &mut sum.warnings,
            chunks: 0,
            loaded: 0,
            resolved: 0,
            reducer: reduce,
            shard,
            reach,
        };
        let rule = self.detector.pass(&mut cx)?;
        let (chunks, loaded, resolved) = (cx.chunks, cx.loaded, cx.resolved);
        if pr.stage.is_empty() {
            pr.stage = self.detector.name().to_string();
        }
        pr.chunks = chunks;
        pr.loaded = loaded;
        sum.chunks = sum.chunks.max(chunks);
        sum.resolved += resolved;
        let end = match rule {
            Rule::Stop => PassEnd::Stop,
            Rule::Skip => PassEnd::Removed(0),
            Rule::Listed(slots) => {
                pr.removed = self.remove_listed(pass as u8, slots.as_slice());
                PassEnd::Removed(pr.removed)
            }
            Rule::Above(t) => {
                pr.threshold = t;
                pr.histogram = Some(self.histogram(&pr));
                pr.removed = self.apply(pass as u8, |s| s > t);
                PassEnd::Removed(pr.removed)
            }
            Rule::AboveOrListed(t, slots) => {
                pr.threshold = t;
                pr.histogram = Some(self.histogram(&pr));
                // The listed points first: their scores are of the same pass.
                let listed = self.remove_listed(pass as u8, slots.as_slice());
                pr.removed = listed + self.apply(pass as u8, |s| s > t);
                PassEnd::Removed(pr.removed)
            }
            Rule::Below(t) => {
                pr.threshold = t;
                pr.removed = self.apply(pass as u8, |s| s < t);
                PassEnd::Removed(pr.removed)
            }
        };
        progress.finish();
        pr.seconds = tp.elapsed().as_secs_f64();
        progress.log(&format!(
            "pass {pass} ({}) done: {} points, threshold {:.6}, removed {} ({:.1} s)",
            pr.stage, pr.alive, pr.threshold, pr.removed, pr.seconds
        ));
        Ok((pr, end))
    }

    /// Alive points this process owns (all of them outside a sharded run).
    fn own_alive(&self) -> u64 {
        match &self.shard {
            None => self.alive(),
            Some((v, _)) => {
                let live = self.live.as_slice();
                (0..live.len())
                    .filter(|&s| v.own[s] != 0 && live[s].is_alive())
                    .count() as u64
            }
        }
    }

    fn alive(&self) -> u64 {
        self.state
            .as_slice()
            .iter()
            .filter(|s| s.is_alive())
            .count() as u64
    }

    /// Histogram of the alive points' scores for the plot and the report: 80 bins over
    /// [0, max(2T, m + 6σ)], the rest counted as overflow.
    fn histogram(&self, pr: &PassReport) -> Histogram {
        let hi = (2.0 * pr.threshold)
            .max(pr.mean + 6.0 * pr.std_dev)
            .max(f64::MIN_POSITIVE);
        let mut h = Histogram {
            lo: 0.0,
            hi,
            counts: vec![0; 80],
            overflow: 0,
        };
        let (score, live) = (self.score.as_slice(), self.live.as_slice());
        // A shard counts only the points it owns: the shards' counts sum to the cloud's.
        let own = self.shard.as_ref().map(|(v, _)| v.own.as_slice());
        for (s, (l, &v)) in live.iter().zip(score).enumerate() {
            if l.is_alive() && own.is_none_or(|o| o[s] != 0) {
                let b = (v / hi * 80.0).floor();
                if b >= 80.0 {
                    h.overflow += 1;
                } else {
                    h.counts[b.max(0.0) as usize] += 1;
                }
            }
        }
        h
    }

    /// Marks the listed alive points as removed in `pass`; returns how many.
    fn remove_listed(&mut self, pass: u8, slots: &[Slot]) -> u64 {
        let (ids, state) = (self.store.ids(), self.state.as_mut_slice());
        let live = self.live.as_mut_slice();
        let mut n = 0;
        for s in slots {
            let l = &mut live[s.index()];
            if l.is_alive() {
                *l = PointState::removed_in(pass);
                state[ids.get(s.index()).index()] = *l;
                n += 1;
            }
        }
        n
    }

    /// Marks alive points whose score satisfies `remove` as removed in `pass`.
    fn apply(&mut self, pass: u8, remove: impl Fn(f64) -> bool) -> u64 {
        let (score, state) = (self.score.as_slice(), self.state.as_mut_slice());
        let (ids, live) = (self.store.ids(), self.live.as_mut_slice());
        let mut n = 0;
        for (s, (l, &v)) in live.iter_mut().zip(score).enumerate() {
            if l.is_alive() && remove(v) {
                *l = PointState::removed_in(pass);
                state[ids.get(s).index()] = *l;
                n += 1;
            }
        }
        n
    }
}

/// What a detector may use during one pass: sweeps over chunks, the graph, the score
/// array, the pass's report and warnings.
pub struct PassCx<'a> {
    store: &'a Store,
    state: &'a [PointState],
    /// `state` by store slot.
    live: &'a [PointState],
    score: &'a mut ScratchVec<f64>,
    smoothed: Option<&'a mut [ScratchVec<f64>; 3]>,
    graph: Option<&'a mut GraphState>,
    limit: ChunkLimit,
    memory: u64,
    fp: FixedPoint,
    quantum: f64,
    smooth_only: bool,
    pass: usize,
    cancel: &'a Cancel,
    progress: &'a dyn Progress,
    /// The pass's statistics; the detector fills in what it computes (ε, m, σ, halo).
    pub report: &'a mut PassReport,
    warnings: &'a mut Vec<String>,
    chunks: usize,
    loaded: u64,
    resolved: u64,
    reducer: &'a mut (dyn Reduce + Send + Sync),
    shard: Option<&'a ShardView>,
    reach: Option<&'a mut [f64]>,
}

impl<'a> PassCx<'a> {
    /// The global value of reduction `key` of this pass from this process's partial
    /// (the identity in a one-machine run). In a shard, the owned points' values must be
    /// exact first: an owned point whose k-th neighbour of this pass's sweeps lies beyond
    /// the complete box fails the reduction with [`ShardStop::Uncertified`].
    pub fn reduce(&mut self, key: &str, partial: Moments) -> Result<Moments> {
        self.certify_reach()?;
        self.reducer.reduce(self.pass, key, partial)
    }

    /// Like [`PassCx::reduce`], for values computed over the graph: an owned point's
    /// value is exact only if no point within `hops` hops along the k-NN lists (itself
    /// included, 0 hops) has a list that reaches beyond the complete box. (A value
    /// computed from the neighbours' values of the step before, hop by hop: the shift
    /// method's smoothing steps and its normals.)
    pub fn reduce_graph(&mut self, key: &str, partial: Moments, hops: usize) -> Result<Moments> {
        self.certify_reach()?;
        self.certify_graph(hops)?;
        self.reducer.reduce(self.pass, key, partial)
    }

    /// In a shard, fails with [`ShardStop::Uncertified`] if an owned point's value of
    /// this pass's sweeps reads points beyond the complete box (its reach not strictly
    /// inside it); nothing outside a shard. For a detector that judges without a
    /// reduction after its sweep (radius): the other detectors certify in
    /// [`PassCx::reduce`].
    pub fn certify(&self) -> Result<()> {
        self.certify_reach()
    }

    fn certify_reach(&self) -> Result<()> {
        if let (Some(sh), Some(reach)) = (self.shard, self.reach.as_deref()) {
            let axes = self.store.axes();
            let (mut bad, mut need) = (0u64, 0.0f64);
            let ids = self.store.ids();
            let mut list = Vec::new();
            for s in (0..reach.len()).filter(|&s| sh.own[s] != 0 && !reach[s].is_nan()) {
                let c = sh.complete.clearance([axes[0][s], axes[1][s], axes[2][s]]);
                let c = sh.ball.get(s).map_or(c, |&b| c.max(b));
                // Certified only if strictly nearer (a NaN clearance never certifies).
                if reach[s].partial_cmp(&c) != Some(std::cmp::Ordering::Less) {
                    bad += 1;
                    need = need.max(reach[s] - c);
                    list.push((ids.get(s).index() as u32, reach[s]));
                }
            }
            if bad > 0 {
                return Err(Error::Shard(ShardStop::Uncertified {
                    points: bad,
                    need,
                    reach: list,
                }));
            }
        }
        Ok(())
    }

    /// In a shard, 1 for every alive slot whose graph list may differ from the cloud's
    /// (its k-th neighbour not strictly nearer than the complete box's nearest face, or
    /// fewer than k alive points loaded), 0 for the others; `None` outside a shard or
    /// without a graph (every list is then exact). An error once the graph is released.
    pub fn uncertified_lists(&self) -> Result<Option<Vec<u8>>> {
        let (Some(sh), Some(g)) = (self.shard, self.graph.as_deref()) else {
            return Ok(None);
        };
        let (k, alive) = (g.graph.k, g.alive.as_slice());
        if g.graph.points() != alive.len() {
            return Err(Error::Internal("the k-NN graph was released".into()));
        }
        let lists = g.graph.lists();
        let axes = self.store.axes();
        let at = |s: usize| [axes[0][s], axes[1][s], axes[2][s]];
        let whole = sh.complete.is_everything();
        Ok(Some(
            (0..alive.len())
                .into_par_iter()
                .map(|s| {
                    if alive[s] == 0 || whole {
                        return 0;
                    }
                    let list = lists.of(s);
                    if list.len() < k || k == 0 {
                        return 1;
                    }
                    let kth = pointsieve_core::points::dist2(at(s), at(list[k - 1].index())).sqrt();
                    let c = sh.complete.clearance(at(s));
                    (kth.partial_cmp(&c) != Some(std::cmp::Ordering::Less)) as u8
                })
                .collect(),
        ))
    }

    /// True if the store holds every alive point of the cloud within distance `d` of
    /// `p` (always outside a shard; in a shard, `d` strictly below the complete box's
    /// clearance at `p`).
    pub fn holds_ball(&self, p: [f64; 3], d: f64) -> bool {
        self.shard.is_none_or(|sh| {
            sh.complete.is_everything()
                || d.partial_cmp(&sh.complete.clearance(p)) == Some(std::cmp::Ordering::Less)
        })
    }

    /// True if the store holds every alive point of the cloud in the closed box
    /// `[lo, hi]` (always outside a shard; in a shard, the box strictly inside the
    /// complete box, except across its open faces).
    pub fn holds_box(&self, lo: [f64; 3], hi: [f64; 3]) -> bool {
        self.shard.is_none_or(|sh| {
            let c = &sh.complete;
            (0..3).all(|a| (c.open_lo[a] || lo[a] > c.lo[a]) && (c.open_hi[a] || hi[a] < c.hi[a]))
        })
    }

    /// True in a shard of a sharded run (the store holds only the loaded points, and
    /// nothing of the passes before this one but the states).
    pub fn is_shard(&self) -> bool {
        self.shard.is_some()
    }

    /// In a shard, 1 for each slot the shard owns (its core points), 0 for its halo;
    /// `None` outside a shard.
    pub fn own_slots(&self) -> Option<&'a [u8]> {
        self.shard.map(|v| v.own.as_slice())
    }

    /// The run's cancel token, for detector work outside the chunk sweeps (which check it
    /// between chunks themselves): whole-cloud loops check it between blocks of work.
    pub fn cancel(&self) -> &Cancel {
        self.cancel
    }

    fn certify_graph(&self, hops: usize) -> Result<()> {
        let (Some(sh), Some(g)) = (self.shard, self.graph.as_deref()) else {
            return Ok(());
        };
        let alive = g.alive.as_slice();
        let lists = g.graph.lists();
        // Hop 0: lists that may differ from the cloud's.
        let mut bad = self.uncertified_lists()?.expect("a shard with a graph");
        for _ in 0..hops {
            let prev = bad;
            bad = (0..alive.len())
                .into_par_iter()
                .map(|s| (prev[s] != 0 || lists.of(s).iter().any(|j| prev[j.index()] != 0)) as u8)
                .collect();
        }
        let n = (0..alive.len())
            .filter(|&s| alive[s] != 0 && sh.own[s] != 0 && bad[s] != 0)
            .count() as u64;
        if n > 0 {
            // No bound on how far: the step doubles its halo.
            return Err(Error::Shard(ShardStop::Uncertified {
                points: n,
                need: 0.0,
                reach: Vec::new(),
            }));
        }
        Ok(())
    }

    /// True if slot `s` counts in this process's partials (every slot outside a
    /// sharded run; the core's slots in a shard).
    #[inline]
    pub fn owns(&self, s: usize) -> bool {
        self.shard.is_none_or(|v| v.own[s] != 0)
    }

    /// The pass number, from 1.
    pub fn pass(&self) -> usize {
        self.pass
    }

    /// The fixed-point unit of the exact merges.
    pub fn fp(&self) -> &FixedPoint {
        &self.fp
    }

    /// Smallest coordinate step of the inputs.
    pub fn quantum(&self) -> f64 {
        self.quantum
    }

    /// True when the run only smooths (keep the smoothed positions, remove nothing).
    pub fn smooth_only(&self) -> bool {
        self.smooth_only
    }

    /// One line for the run's log ([`Progress::log`]), prefixed with the pass number.
    pub fn log(&self, line: &str) {
        self.progress.log(&format!("pass {}: {line}", self.pass));
    }

    /// Records a warning for the run's report.
    pub fn warn(&mut self, msg: String) {
        self.warnings.push(msg);
    }

    /// The store.
    pub fn store(&self) -> &Store {
        self.store
    }

    /// The state of every point, by global id.
    pub fn state(&self) -> &[PointState] {
        self.state
    }

    /// The chunk plan for a sweep with `halo`.
    /// Plans this pass's following sweeps for chunks whose points hold what `needs`
    /// says (a sweep that keeps more per point than the detector's declared needs, as
    /// the plane rounds' 32-NN lists, would otherwise overrun the budget). A fixed
    /// `--chunk-points` stays as it is.
    pub fn plan_for(&mut self, needs: Needs) {
        if let ChunkLimit::Loaded(_, h) = self.limit {
            self.limit = ChunkLimit::Loaded(detect::max_loaded_points(self.memory, needs), h);
        }
    }

    fn plan(&self, halo: f64) -> Vec<CellBox> {
        plan_chunks(
            self.store,
            match self.limit {
                ChunkLimit::Loaded(n, _) => ChunkLimit::Loaded(n, halo),
                core => core,
            },
        )
    }

    /// Halo for k-NN sweeps: the 90th percentile of the k-th neighbour distance over a
    /// sample of alive points (exact searches, evenly spaced in store order, so dense
    /// regions weigh as much as they hold). Only speed depends on it: points whose list
    /// reaches beyond it are resolved exactly, from their chunk's list as a bound. (The
    /// grid-density estimate it replaced came out at four k-NN radii on airborne scenes,
    /// and up to half of each load was halo; the 98th percentile is pulled up by noise.)
    pub fn knn_halo(&self, k: usize) -> f64 {
        const SAMPLE: usize = 4096;
        let g = &self.store.grid;
        let (state, live, ids) = (self.state, self.live, self.store.ids());
        let axes = self.store.axes();
        let step = (ids.len() / SAMPLE).max(1);
        let mut kth: Vec<f64> = (0..ids.len())
            .step_by(step)
            .filter(|&s| live[s].is_alive())
            .collect::<Vec<usize>>()
            .par_iter()
            .filter_map(|&s| {
                let p = [axes[0][s], axes[1][s], axes[2][s]];
                let nn = self.store.knn_exact(p, ids.get(s), k, state, f64::INFINITY);
                (nn.len() == k && k > 0).then(|| nn[k - 1].0.sqrt())
            })
            .collect();
        if kth.is_empty() {
            return g.cell;
        }
        let at = (kth.len() * 90 / 100).min(kth.len() - 1);
        let (_, q, _) = kth.select_nth_unstable_by(at, |a, b| a.total_cmp(b));
        (*q * 1.05).max(g.cell * 1e-3)
    }

    /// Runs `f` on every chunk; stores valid core scores by slot and merges them. A core
    /// point that a chunk could not certify gets `resolve(store, state, id, position,
    /// reach)` at once (an exact computation; `reach` from [`Scores::reach`]), so
    /// nothing accumulates over the sweep. Returns the moments of all the scores.
    pub fn sweep(
        &mut self,
        halo: f64,
        f: impl Fn(&Chunk, &Index) -> Scores + Sync,
        resolve: impl Fn(&Store, &[PointState], PointId, [f64; 3], f64) -> f64 + Sync,
    ) -> Result<Moments> {
        self.sweep_some(
            halo,
            None,
            None,
            None,
            |c, idx, _| f(c, idx),
            |store, state, gid, pos, reach| (resolve(store, state, gid, pos, reach), reach),
        )
    }

    /// Like [`PassCx::sweep`], for the alive points whose slot is `pick`ed only (all of
    /// them with `None`): chunks without such a core point are not loaded, the other
    /// points keep their score. Each computed point's reach (its k-th neighbour
    /// distance, from [`Scores::reach`] or the exact search) is stored by slot in
    /// `reach_out` if given. `f` gets the chunk, its index and the mask of points to
    /// compute; `resolve` returns (score, reach). Returns the moments of every alive
    /// point's score afterwards (integer sums: the same whatever the order).
    ///
    /// When the picked points are few, they are computed by `resolve` alone (exact
    /// searches in the store, no chunk loaded), with `hint(slot)` (a guess of the k-th
    /// distance, as the one before the last removals; without a hint, `reach_out`'s
    /// value on entry times [`HINT_FACTOR`]) as its `reach`.
    pub fn sweep_some(
        &mut self,
        halo: f64,
        pick: Option<&[u8]>,
        hint: Option<&(dyn Fn(usize) -> f64 + Sync)>,
        mut reach_out: Option<&mut [f64]>,
        f: impl Fn(&Chunk, &Index, &[bool]) -> Scores + Sync,
        resolve: impl Fn(&Store, &[PointState], PointId, [f64; 3], f64) -> (f64, f64) + Sync,
    ) -> Result<Moments> {
        let picked = |s: usize| pick.is_none_or(|p| p[s] != 0);
        let (store, state) = (self.store, self.state);
        if let Some(p) = pick
            && let Some(n_pick) = self.direct_count(p)
        {
            let (ids, live) = (store.ids(), self.live);
            let wanted = |s: usize| p[s] != 0 && live[s].is_alive();
            // Few points (they sit everywhere): exact searches straight in the store,
            // without loading the chunks. The same values.
            let axes = store.axes();
            let score = self.score.as_mut_slice();
            let mut track = self.reach.as_deref_mut();
            for lo in (0..p.len()).step_by(DIRECT_BLOCK) {
                self.cancel.check()?;
                let hi = (lo + DIRECT_BLOCK).min(p.len());
                let sel: Vec<usize> = (lo..hi).filter(|&s| wanted(s)).collect();
                let old = reach_out.as_deref();
                let got: Vec<(f64, f64)> = sel
                    .par_iter()
                    .map(|&s| {
                        let pos = [axes[0][s], axes[1][s], axes[2][s]];
                        let guess = match hint {
                            Some(h) => h(s),
                            None => old.map_or(f64::INFINITY, |r| r[s] * HINT_FACTOR),
                        };
                        resolve(store, state, ids.get(s), pos, guess)
                    })
                    .collect();
                for (&s, &(v, r)) in sel.iter().zip(&got) {
                    score[s] = v;
                    if let Some(out) = reach_out.as_deref_mut() {
                        out[s] = r;
                    }
                    if let Some(out) = track.as_deref_mut() {
                        out[s] = r;
                    }
                }
            }
            self.chunks = 0;
            self.loaded = 0;
            self.resolved += n_pick;
            return Ok(self.score_moments_alive());
        }
        let plan: Vec<CellBox> = self
            .plan(halo)
            .into_iter()
            .filter(|b| pick.is_none() || self.store.any_in_core(b, picked))
            .collect();
        self.chunks = plan.len();
        let score = self.score.as_mut_slice();
        let mut resolved = 0u64;
        let (store, state) = (self.store, self.state);
        let mut track = self.reach.as_deref_mut();
        self.loaded = for_each_chunk(
            store,
            state,
            &plan,
            halo,
            self.pass,
            self.cancel,
            self.progress,
            |c, idx| {
                let select: Vec<bool> = (0..c.len())
                    .map(|i| c.core[i] && picked(c.slot[i].index()))
                    .collect();
                let s = f(c, idx, &select);
                let bad: Vec<usize> = (0..c.len()).filter(|&i| select[i] && !s.valid[i]).collect();
                let exact: Vec<(f64, f64)> = bad
                    .par_iter()
                    .map(|&i| resolve(store, state, c.id[i], c.pos(i), s.reach[i]))
                    .collect();
                resolved += bad.len() as u64;
                let computed = (0..c.len())
                    .filter(|&i| select[i] && s.valid[i])
                    .map(|i| (i, s.value[i], s.reach[i]))
                    .chain(bad.iter().zip(&exact).map(|(&i, &(v, r))| (i, v, r)));
                for (i, v, r) in computed {
                    score[c.slot[i].index()] = v;
                    if let Some(out) = reach_out.as_deref_mut() {
                        out[c.slot[i].index()] = r;
                    }
                    if let Some(out) = track.as_deref_mut() {
                        out[c.slot[i].index()] = r;
                    }
                }
                Ok(())
            },
        )?;
        self.resolved += resolved;
        Ok(self.score_moments_alive())
    }

    /// The number of alive `pick`ed points if [`PassCx::sweep_some`] computes them by
    /// exact searches alone (few of them against the store's alive points), else `None`.
    fn direct_count(&self, pick: &[u8]) -> Option<u64> {
        let live = self.live;
        let n_pick = (0..pick.len())
            .into_par_iter()
            .with_min_len(4096)
            .filter(|&s| pick[s] != 0 && live[s].is_alive())
            .count() as u64;
        // A shard compares with its own store's alive points (the report's count is
        // the cloud's).
        let alive = match self.shard {
            None => self.report.alive,
            Some(_) => live.par_iter().filter(|l| l.is_alive()).count() as u64,
        };
        (n_pick.saturating_mul(DIRECT_FRACTION) <= alive).then_some(n_pick)
    }

    /// True if [`PassCx::sweep_some`] with `pick` would load no chunk (its halo unused).
    pub fn goes_direct(&self, pick: &[u8]) -> bool {
        self.direct_count(pick).is_some()
    }

    /// The exact moments of the alive (and owned) slots' scores.
    fn score_moments_alive(&self) -> Moments {
        let mut moments = Moments::default();
        let score = self.score.as_slice();
        for (s, (l, &v)) in self.live.iter().zip(score).enumerate() {
            if l.is_alive() && self.owns(s) {
                moments.push(self.fp.quantise(v));
            }
        }
        moments
    }

    /// The score array by slot (the alive slots' values of this pass's sweeps).
    pub fn scores(&self) -> &[f64] {
        self.score.as_slice()
    }

    /// The score array by slot, for a detector that fills some scores itself (the
    /// alive slots' values are judged by the pass's rule).
    pub fn scores_mut(&mut self) -> &mut [f64] {
        self.score.as_mut_slice()
    }

    /// A bit set by slot ([`is_set`]) of the points removed in pass `since` or later,
    /// in a scratch array from `scratch`.
    pub fn removed_bits(&self, since: usize, scratch: &Scratch) -> Result<ScratchVec<u64>> {
        let live = self.live;
        let n = live.len();
        let mut bits = scratch.alloc::<u64>(n.div_ceil(64), "removed-bits.bin")?;
        bits.as_mut_slice()
            .par_chunks_mut(64)
            .enumerate()
            .for_each(|(b, words)| {
                for (w, word) in words.iter_mut().enumerate() {
                    let base = (b * 64 + w) * 64;
                    let mut v = 0u64;
                    for s in base..(base + 64).min(n) {
                        let gone = live[s].removed_pass().is_some_and(|p| p as usize >= since);
                        v |= (gone as u64) << (s - base);
                    }
                    *word = v;
                }
            });
        Ok(bits)
    }

    /// Keeps set in `pick` (by slot) only the slots that may have lost one of their
    /// nearest neighbours: a point of `bits` lies within `reach(slot)` of them (an upper
    /// bound of their k-th neighbour distance before the removals). The others have the
    /// same k nearest as before: removing points cannot change which of the remaining
    /// ones are the k nearest unless one of them goes.
    pub fn keep_near(&self, bits: &[u64], reach: impl Fn(usize) -> f64 + Sync, pick: &mut [u8]) {
        let store = self.store;
        let axes = store.axes();
        pick.par_iter_mut()
            .enumerate()
            .with_min_len(4096)
            .for_each(|(s, p)| {
                if *p != 0 {
                    let x = [axes[0][s], axes[1][s], axes[2][s]];
                    *p = near_bits(store, bits, x, reach(s)) as u8;
                }
            });
    }

    /// Alive slots (1) and the others (0), by slot.
    pub fn alive_slots(&self, out: &mut [u8]) {
        fill_alive(self.live, out);
    }

    /// Recomputes the stale k-NN lists of the graph (all of them in the first pass):
    /// one sweep over the chunks holding stale points, certified lists from the chunk,
    /// the others by an exact search. Returns the moments of the k-th distances and the
    /// number of lists computed. Only for detectors that declared [`Needs::Graph`].
    pub fn update_graph(&mut self, halo: f64) -> Result<(Moments, u64)> {
        self.update_graph_wide(halo, 0, |_, _, _| (), |_, ()| {})
    }

    /// [`PassCx::update_graph`] with lists of `wide` neighbours (if more than the
    /// graph's k): the graph keeps the first k of each (the k nearest, as the first k
    /// of an exact list ordered by (distance, id) are), and `summary(position,
    /// distances, positions)` of each whole list (its neighbours' distances and
    /// positions, nearest first) goes to `sink(slot, value)`, so that one sweep serves
    /// the tests that need more neighbours than the graph. With `wide` 0 no summary is
    /// made.
    pub fn update_graph_wide<T: Send>(
        &mut self,
        halo: f64,
        wide: usize,
        summary: impl Fn([f64; 3], &[f64], &[[f64; 3]]) -> T + Sync,
        mut sink: impl FnMut(usize, T),
    ) -> Result<(Moments, u64)> {
        let full_plan = self.plan(halo);
        // A shard's store holds only its loaded points; exact searches in it give the
        // same lists as its chunks (a following step keeps its engine, so its later
        // passes have few stale lists too).
        let sh = self
            .graph
            .as_deref_mut()
            .expect("update_graph needs a detector that declared Needs::Graph");
        let k = sh.graph.k;
        if sh.graph.points() != self.store.len() {
            return Err(Error::Internal("the k-NN graph was released".into()));
        }
        fill_alive(self.live, sh.alive.as_mut_slice());
        let n_stale = sh
            .graph
            .mark_stale(sh.alive.as_slice(), sh.stale.as_mut_slice());
        let stale = sh.stale.as_slice();
        let graph = &mut sh.graph;
        let (store, state) = (self.store, self.state);
        let alive_n = sh.alive.as_slice().iter().map(|&a| a as u64).sum::<u64>();
        let lister = Lister {
            store,
            state,
            axes: store.axes(),
            k,
            kq: k.max(wide),
            summarise: wide > 0,
            summary: &summary,
        };
        if n_stale.saturating_mul(DIRECT_FRACTION) <= alive_n {
            // Few stale lists (a later pass): exact searches straight in the store, in
            // parallel blocks of slots, cost less than loading and indexing every chunk
            // that holds one (they sit everywhere). The lists are the same.
            update_direct(&lister, graph, stale, self.cancel, &mut sink)?;
            self.chunks = 0;
            self.loaded = 0;
            self.resolved += n_stale;
        } else {
            let plan: Vec<CellBox> = full_plan
                .into_iter()
                .filter(|b| self.store.any_in_core(b, |s| is_set(stale, s)))
                .collect();
            self.chunks = plan.len();
            let mut resolved = 0u64;
            self.loaded = for_each_chunk(
                store,
                state,
                &plan,
                halo,
                self.pass,
                self.cancel,
                self.progress,
                |c, idx| {
                    resolved += update_chunk(&lister, c, idx, stale, graph, &mut sink);
                    Ok(())
                },
            )?;
            self.resolved += resolved;
        }
        let moments = match self.shard {
            None => graph.kth_moments(self.store.axes(), sh.alive.as_slice(), &self.fp),
            Some(v) => {
                // A shard's partial: its own alive points only.
                let own: Vec<u8> = sh
                    .alive
                    .as_slice()
                    .iter()
                    .zip(&v.own)
                    .map(|(a, o)| a & o)
                    .collect();
                graph.kth_moments(self.store.axes(), &own, &self.fp)
            }
        };
        Ok((moments, n_stale))
    }

    /// Alive points this process owns (every point outside a shard) whose score (of
    /// this pass) is above `t`: a partial, to be merged through [`PassCx::reduce`].
    pub fn count_above(&self, t: f64) -> u64 {
        let (live, score) = (self.live, self.score.as_slice());
        score
            .iter()
            .zip(live)
            .enumerate()
            .filter(|(s, (v, l))| l.is_alive() && **v > t && self.owns(*s))
            .count() as u64
    }

    /// Alive slots this process owns whose score (of this pass) is above `t`, in slot
    /// order (a shard judges only its own points: the halo's scores are not certified),
    /// in a scratch array from `scratch` (they may be millions).
    pub fn slots_above(&self, t: f64, scratch: &Scratch) -> Result<ScratchVec<Slot>> {
        let (live, score) = (self.live, self.score.as_slice());
        let above = |s: &usize| live[*s].is_alive() && score[*s] > t && self.owns(*s);
        scratch.indices(live.len(), above, |s| Slot(s as u32), "slots-above.bin")
    }

    /// The graph and its alive flags by slot (after [`PassCx::update_graph`]).
    pub fn graph(&self) -> Option<(&Graph, &[u8])> {
        self.graph
            .as_deref()
            .map(|g| (&g.graph, g.alive.as_slice()))
    }

    /// Lets `f` write the scores of the alive slots in place (by slot: the store, the
    /// graph and its alive flags, the score array; the scores of the other slots must
    /// stay as they are; `f` checks the run's cancel token between units of work), then
    /// returns their exact moments (the owned slots' in a shard).
    pub fn fill_scores<T>(
        &mut self,
        f: impl FnOnce(&Store, Option<(&Graph, &[u8])>, &mut [f64], &Cancel) -> Result<T>,
    ) -> Result<(T, Moments)> {
        let graph = self
            .graph
            .as_deref()
            .map(|g| (&g.graph, g.alive.as_slice()));
        let t = f(self.store, graph, self.score.as_mut_slice(), self.cancel)?;
        Ok((t, self.score_moments()))
    }

    /// Keeps `smoothed` (by slot) as the smoothed positions by id of the alive points,
    /// in a smoothing-only run.
    pub fn keep_smoothed(&mut self, smoothed: Option<[&[f64]; 3]>) {
        let ids = self.store.ids();
        let state = self.state;
        if let (Some(sm), Some(out)) = (smoothed, self.smoothed.as_deref_mut()) {
            for a in 0..3 {
                let o = out[a].as_mut_slice();
                with_ids!(ids, ids => for (s, g) in ids.iter().enumerate() {
                    if state[g.id().index()].is_alive() {
                        o[g.id().index()] = sm[a][s];
                    }
                });
            }
        }
    }

    /// The exact moments of the alive (and owned) slots' scores.
    fn score_moments(&self) -> Moments {
        let own = self.shard.map(|v| v.own.as_slice());
        let score = self.score.as_slice();
        let mut m = Moments::default();
        for (s, l) in self.live.iter().enumerate() {
            if l.is_alive() && own.is_none_or(|o| o[s] != 0) {
                m.push(self.fp.quantise(score[s]));
            }
        }
        m
    }

    /// Frees the k-NN graph's lists (for a detector whose remaining passes need none:
    /// the adaptive rule's plane rounds). Its alive flags stay; a later
    /// [`PassCx::update_graph`] is an error.
    pub fn release_graph(&mut self) -> Result<()> {
        if let Some(g) = self.graph.as_deref_mut() {
            g.graph = Graph::new(0, g.graph.k, &Scratch::heap())?;
            g.stale = ScratchVec::heap(0);
        }
        Ok(())
    }

    /// The core points per chunk a run fixed (`--chunk-points`), if it did.
    pub fn fixed_chunk_points(&self) -> Option<u64> {
        match self.limit {
            ChunkLimit::Core(n) => Some(n),
            ChunkLimit::Loaded(..) => None,
        }
    }
}

/// True if a slot set in `bits` holds a point within `d` of `p` (squared distance at
/// most d²(1 + 1e-9): `d` may be a rounded square root), or if `d` spans too many
/// cells to look (a conservative yes).
fn near_bits(store: &Store, bits: &[u64], p: [f64; 3], d: f64) -> bool {
    const MAX_CELLS: usize = 512;
    if !d.is_finite() {
        return true;
    }
    let g = &store.grid;
    let b = d * (1.0 + 1e-6) + 1e-9 * g.cell;
    let cells = CellBox {
        lo: [0, 1, 2].map(|a| g.coord(a, p[a] - b)),
        hi: [0, 1, 2].map(|a| g.coord(a, p[a] + b) + 1),
    };
    let n: usize = (0..3).map(|a| cells.hi[a] - cells.lo[a]).product();
    if n > MAX_CELLS {
        return true;
    }
    let bound = d * d * (1.0 + 1e-9);
    let axes = store.axes();
    for r in store.runs(cells) {
        let mut s = r.start;
        while s < r.end {
            let w = bits[s / 64] >> (s % 64);
            if w == 0 {
                s = (s / 64 + 1) * 64;
                continue;
            }
            let t = s + w.trailing_zeros() as usize;
            if t >= r.end {
                break;
            }
            if dist2(p, [axes[0][t], axes[1][t], axes[2][t]]) <= bound {
                return true;
            }
            s = t + 1;
        }
    }
    false
}

/// 1 for the stored points that are alive, 0 for the others, by slot (`live`: the
/// states by slot).
fn fill_alive(live: &[PointState], out: &mut [u8]) {
    out.par_iter_mut()
        .zip(live.par_iter())
        .with_min_len(4096)
        .for_each(|(a, l)| *a = l.is_alive() as u8);
}

/// How [`PassCx::update_graph_wide`] makes a list by an exact search in the store.
struct Lister<'a, F> {
    store: &'a Store,
    state: &'a [PointState],
    /// The store's coordinates (read once, not per position).
    axes: [&'a [f64]; 3],
    /// The graph's neighbours per list.
    k: usize,
    /// Neighbours per whole list (at least `k`).
    kq: usize,
    /// Whether a summary of each whole list is made.
    summarise: bool,
    /// The summary (position, distances, positions) of a whole list.
    summary: &'a F,
}

impl<F> Lister<'_, F> {
    /// The position of slot `s`.
    fn at(&self, s: usize) -> [f64; 3] {
        [self.axes[0][s], self.axes[1][s], self.axes[2][s]]
    }

    /// One list by an exact search in the store (`reach`: a bound or a guess of its
    /// kq-th distance): the graph's first k, and the summary of the whole list.
    fn exact<T>(&self, pos: [f64; 3], gid: PointId, reach: f64) -> (Vec<Slot>, Option<T>)
    where
        F: Fn([f64; 3], &[f64], &[[f64; 3]]) -> T,
    {
        let nn = self.store.knn_exact(pos, gid, self.kq, self.state, reach);
        let t = self.summarise.then(|| {
            let d: Vec<f64> = nn.iter().map(|e| e.0.sqrt()).collect();
            let p: Vec<[f64; 3]> = nn.iter().map(|e| self.at(e.2.index())).collect();
            (self.summary)(pos, &d, &p)
        });
        (nn.iter().take(self.k).map(|e| e.2).collect(), t)
    }

    /// Slot `s`'s new list by [`Lister::exact`], guessing its reach from its old one.
    fn exact_list<T>(&self, lists: crate::graph::Lists<'_>, s: usize) -> (Vec<Slot>, Option<T>)
    where
        F: Fn([f64; 3], &[f64], &[[f64; 3]]) -> T,
    {
        let (k, kq) = (self.k, self.kq);
        // A guess of the k-th distance: a little beyond the old list's last point.
        let guess = match lists.of(s) {
            l if l.len() == k && kq == k && k > 0 => {
                dist2(self.at(s), self.at(l[k - 1].index())).sqrt() * HINT_FACTOR
            }
            _ => f64::INFINITY,
        };
        self.exact(self.at(s), self.store.ids().get(s), guess)
    }
}

/// Recomputes the `stale` lists of `graph` by exact searches straight in the store, in
/// parallel blocks of slots, each summary going to `sink`.
fn update_direct<F, T: Send>(
    lister: &Lister<'_, F>,
    graph: &mut Graph,
    stale: &[u64],
    cancel: &Cancel,
    sink: &mut impl FnMut(usize, T),
) -> Result<()>
where
    F: Fn([f64; 3], &[f64], &[[f64; 3]]) -> T + Sync,
{
    let n = lister.store.len();
    for lo in (0..n).step_by(DIRECT_BLOCK) {
        cancel.check()?;
        let hi = (lo + DIRECT_BLOCK).min(n);
        let sel: Vec<usize> = (lo..hi).filter(|&s| is_set(stale, s)).collect();
        let lists = graph.lists();
        let got: Vec<(Vec<Slot>, Option<T>)> = sel
            .par_iter()
            .map(|&s| lister.exact_list(lists, s))
            .collect();
        for (&s, (l, t)) in sel.iter().zip(got) {
            graph.set(s, l);
            if let Some(t) = t {
                sink(s, t);
            }
        }
    }
    Ok(())
}

/// Recomputes the `stale` lists of chunk `c`'s core points (indexed by `idx`): the
/// certified lists from the chunk, the others by an exact search, each summary going to
/// `sink`. Returns the number of lists searched exactly.
fn update_chunk<F, T: Send>(
    lister: &Lister<'_, F>,
    c: &Chunk,
    idx: &Index,
    stale: &[u64],
    graph: &mut Graph,
    sink: &mut impl FnMut(usize, T),
) -> u64
where
    F: Fn([f64; 3], &[f64], &[[f64; 3]]) -> T + Sync,
{
    let (k, kq) = (lister.k, lister.kq);
    let select: Vec<bool> = (0..c.len())
        .map(|i| c.core[i] && is_set(stale, c.slot[i].index()))
        .collect();
    // Per task: (point, its first k neighbours' slots, its summary) of the
    // certified lists; (point, bound of its k-th distance) of the others.
    type Acc<T> = (
        Vec<(u32, Option<T>)>,
        Vec<Slot>,
        Vec<(u32, f64)>,
        (Vec<f64>, Vec<[f64; 3]>),
    );
    let tasks: Vec<Acc<T>> = knn_fold(
        c,
        idx,
        kq,
        &select,
        || (Vec::new(), Vec::new(), Vec::new(), (Vec::new(), Vec::new())),
        |(good, rows, bad, (d, p)): &mut Acc<T>, i, list, certified| {
            if !certified {
                let reach = if list.len() == kq {
                    list[kq - 1].0.sqrt()
                } else {
                    f64::INFINITY
                };
                bad.push((i as u32, reach));
                return;
            }
            let t = lister.summarise.then(|| {
                d.clear();
                p.clear();
                d.extend(list.iter().map(|e| e.0.sqrt()));
                p.extend(list.iter().map(|e| c.pos(e.2 as usize)));
                (lister.summary)(c.pos(i), d, p)
            });
            good.push((i as u32, t));
            let l = list.len().min(k);
            rows.extend(list[..l].iter().map(|e| c.slot[e.2 as usize]));
            rows.extend(std::iter::repeat_n(Slot::NONE, k - l));
        },
    );
    let mut bad = Vec::new();
    for (good, rows, b, _) in tasks {
        for ((i, t), row) in good.into_iter().zip(rows.chunks(k.max(1))) {
            let s = c.slot[i as usize].index();
            graph.set(s, row.iter().copied().take_while(|&j| j != Slot::NONE));
            if let Some(t) = t {
                sink(s, t);
            }
        }
        bad.extend(b);
    }
    // Resolved per chunk, in parallel, so nothing accumulates over the sweep.
    let got: Vec<(Vec<Slot>, Option<T>)> = bad
        .par_iter()
        .map(|&(i, reach)| lister.exact(c.pos(i as usize), c.id[i as usize], reach))
        .collect();
    for (&(i, _), (l, t)) in bad.iter().zip(got) {
        let s = c.slot[i as usize].index();
        graph.set(s, l);
        if let Some(t) = t {
            sink(s, t);
        }
    }
    bad.len() as u64
}

/// The states by id `state` of the stored points, by slot into `out`.
fn fill_by_slot(store: &Store, state: &[PointState], out: &mut [PointState]) {
    with_ids!(store.ids(), ids => out
        .par_iter_mut()
        .zip(ids.par_iter())
        .with_min_len(4096)
        .for_each(|(o, g)| *o = state[g.id().index()]));
}

#[cfg(test)]
mod tests;
