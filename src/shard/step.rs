//! One shard step's pass: the points it loads (core box plus halo), the attempts that
//! widen the halo until every core point is certified, the engine run on them and the
//! shard's result. A following step keeps its engine from one pass to the next (see
//! [`Loaded::kept`]).

use super::*;
/// The reductions of one shard step: the partial is written, and the merged value read
/// if `merge` wrote it (or, for a following step, waited for).
struct ShardReduce<'a> {
    step: &'a ShardStep<'a>,
    temps: &'a Temps,
    cancel: &'a Cancel,
    waits: &'a mut wait::Waits,
    /// Reductions answered in this attempt (for the step's summary).
    answered: usize,
}

impl Reduce for ShardReduce<'_> {
    fn reduce(&mut self, pass: usize, key: &str, partial: Moments) -> Result<Moments> {
        check_key(key)?;
        let (plan, shard) = (self.step.plan, self.step.shard);
        let dir = pass_dir(self.step.shared, pass);
        let part = dir
            .join(format!("reduce-{key}"))
            .join(format!("shard-{shard}.bin"));
        write_bin(
            &part,
            plan,
            pass,
            shard,
            &moments_bytes(&partial),
            self.temps,
        )?;
        let merged = dir.join(format!("reduce-{key}.bin"));
        let found = match read_bin(&merged, plan, pass, usize::MAX)? {
            Some(b) => Some(b),
            None if self.waits.follows() => {
                let st = self.step;
                Some(self.waits.reduction(
                    (st.cfg, st.shared, plan),
                    pass,
                    key,
                    self.temps,
                    self.cancel,
                )?)
            }
            None => None,
        };
        match found {
            Some(b) => {
                self.answered += 1;
                moments_of(&merged, &b)
            }
            None => Err(Error::Stopped(Box::new(NeedsMerge {
                pass,
                key: key.to_string(),
            }))),
        }
    }
}

/// Held points per core point above which a SOR step hands the engine its near box
/// and balls rather than the held box (see `balls`).
const BALL_RATIO: usize = 8;

/// One pass of one shard: what its attempts share.
pub(super) struct ShardStep<'a> {
    pub(super) cfg: &'a Config,
    pub(super) shared: &'a Path,
    pub(super) plan: &'a ShardPlan,
    pub(super) shard: usize,
    pub(super) sh: &'a PlanShard,
    pub(super) pass: usize,
    pub(super) inputs: &'a [Source],
}

/// The alive points of a shard's loaded box (core box plus `halo`) in global id order,
/// kept by a following step from one pass to the next (the points removed by the pass
/// between are dropped; the box does not change unless a pass needs a wider halo).
pub(super) struct Loaded {
    halo: f64,
    pub(super) pos: Vec<[f64; 3]>,
    pub(super) gid: Vec<u64>,
    pub(super) core: Vec<bool>,
    /// The balls of the core points that reached beyond the near box (SOR; kept from
    /// pass to pass while their centre lives).
    balls: balls::Balls,
    /// The engine of the pass before, over exactly these points (then the points
    /// removed since are still here, flagged, as in a one-machine run's store).
    kept: Option<Kept>,
}

/// A following step's engine after a pass it completed, with its scratch folder: the
/// next pass runs on it, as a one-machine run's next pass runs on its engine. A new
/// engine for every pass recomputed every k-NN list and the shift method's phases of
/// each pass from scratch (the default rule's seven passes were 5.8 times `denoise`'s
/// CPU); kept, only the lists that lost a neighbour are recomputed. Dropped when a pass
/// needs a wider halo (the box changes) or hands the engine a subset (SOR's balls).
struct Kept {
    engine: Engine,
    /// The pass it ran last.
    pass: usize,
    _scratch: Cleanup,
}

/// A halo wider by what the farthest-reaching core point lacked (its k-th distance among
/// the loaded points bounds the true one), and at least doubled, so that the retries
/// end; past the diagonal the box holds the whole cloud (every face is open).
fn widen(halo: f64, need: f64, diagonal: f64) -> f64 {
    let h = (halo + need * 1.01 + 1e-9 * diagonal).max(halo * 2.0);
    if h > diagonal {
        diagonal * 2.0 + 1.0
    } else {
        h
    }
}

impl Loaded {
    /// Whether pass `pass` runs on the kept engine: it ran the pass before, on this box.
    fn reuses(&self, halo: f64, pass: usize) -> bool {
        self.halo == halo && self.kept.as_ref().is_some_and(|k| k.pass + 1 == pass)
    }

    /// Held points alive before the pass, and those of them in the core.
    fn alive_before(&self, before: &[u8]) -> (u64, u64) {
        let alive = |&g: &u64| PointState::from_byte(before[g as usize]).is_alive();
        let held = self.gid.iter().filter(|g| alive(g)).count() as u64;
        let core = self
            .gid
            .iter()
            .zip(&self.core)
            .filter(|(g, c)| **c && alive(g))
            .count() as u64;
        (held, core)
    }

    fn retain_alive(&mut self, before: &[u8]) {
        let mut w = 0;
        for r in 0..self.gid.len() {
            if PointState::from_byte(before[self.gid[r] as usize]).is_alive() {
                self.pos[w] = self.pos[r];
                self.gid[w] = self.gid[r];
                self.core[w] = self.core[r];
                w += 1;
            }
        }
        self.pos.truncate(w);
        self.gid.truncate(w);
        self.core.truncate(w);
        self.balls
            .retain(|&g, _| PointState::from_byte(before[g as usize]).is_alive());
    }
}

impl ShardStep<'_> {
    /// The loaded box for a halo.
    fn region(&self, halo: f64) -> Region {
        let grid = self.plan.grid();
        let lo = [0, 1, 2].map(|a| grid.face(a, self.sh.lo[a]) - halo);
        let hi = [0, 1, 2].map(|a| grid.face(a, self.sh.hi[a]) + halo);
        Region::new(lo, hi, [0.0; 3], self.plan.extent())
    }

    /// Reads the alive points of the box of `halo` from the inputs that reach it.
    fn load(&self, halo: f64, before: &[u8], cx: &RunContext) -> Result<(Loaded, u64)> {
        let complete = self.region(halo);
        let (lo, hi) = (complete.lo, complete.hi);
        let (origin, grid, sh) = (self.plan.origin(), self.plan.grid(), self.sh);
        let mut l = Loaded {
            halo,
            pos: Vec::new(),
            gid: Vec::new(),
            core: Vec::new(),
            balls: balls::Balls::new(),
            kept: None,
        };
        let (mut base, mut read) = (0u64, 0u64);
        for (inp, planned) in self.inputs.iter().zip(&self.plan.inputs) {
            if !planned.reaches(lo, hi) {
                base += inp.count();
                continue;
            }
            read += inp.count();
            let rl = inp.record_len();
            inp.for_each_block(|first, block| {
                cx.cancel.check()?;
                for (r, rec) in block.chunks_exact(rl).enumerate() {
                    let g = base + first + r as u64;
                    if !PointState::from_byte(before[g as usize]).is_alive() {
                        continue;
                    }
                    let a = inp.xyz(rec);
                    let p = [a[0] - origin[0], a[1] - origin[1], a[2] - origin[2]];
                    if complete.contains(p) {
                        let c = [0, 1, 2].map(|ax| grid.coord(ax, p[ax]));
                        l.pos.push(p);
                        l.gid.push(g);
                        l.core
                            .push((0..3).all(|ax| c[ax] >= sh.lo[ax] && c[ax] < sh.hi[ax]));
                    }
                }
                Ok(())
            })?;
            base += inp.count();
        }
        Ok((l, read))
    }

    /// Runs the pass (reloading with a wider halo while a core point is not certified)
    /// and writes the shard's result; adds its figures to `sum`.
    pub(super) fn run(
        &self,
        loaded: &mut Option<Loaded>,
        waits: &mut wait::Waits,
        sum: &mut StepSummary,
        cx: &RunContext,
    ) -> Result<()> {
        let (plan, shared, pass, shard) = (self.plan, self.shared, self.pass, self.shard);
        let map = map_states(shared, plan, pass - 1)?;
        let before = &map[HEADER..map.len() - TRAILER];
        let ends = ends_before(shared, plan, pass)?;
        let scratch_dir = shared.join(pointsieve_io::names::temp_name(&format!(
            "shard-{shard}-scratch"
        )));
        // The halo the last attempt of this step ended with (replays start from it); a
        // following step keeps the box of its pass before if that is wider.
        let hint = pass_dir(shared, pass).join(format!("halo-{shard}.bin"));
        let mut halo = match read_bin(&hint, plan, pass, shard)? {
            Some(b) if b.len() == 8 => f64::from_le_bytes(b.try_into().expect("8 bytes")),
            _ if self.sh.halo > 0.0 => self.sh.halo,
            _ => plan.halo,
        };
        if let Some(l) = loaded.as_ref() {
            halo = halo.max(l.halo);
        }
        let diagonal = f64::from_bits(plan.diagonal_bits);
        let near = self.near_halo();
        loop {
            sum.attempts += 1;
            if let Some(l) = loaded.as_mut().filter(|l| l.reuses(halo, pass)) {
                match self.run_kept(l, before, &ends, waits, cx) {
                    Ok(a) => {
                        let alive = l.alive_before(before);
                        sum.held += alive.0;
                        sum.loaded += alive.0;
                        sum.core += alive.1;
                        sum.kept += 1;
                        return self.finish(&a, halo, 0, sum, cx);
                    }
                    Err(Error::Shard(ShardStop::Uncertified { need, .. })) => {
                        // The box is too small for this pass: a new engine on a wider
                        // one (as below).
                        l.kept = None;
                        halo = widen(halo, need, diagonal);
                        write_bin(&hint, plan, pass, shard, &halo.to_le_bytes(), &cx.temps)?;
                        sum.attempts += 1;
                    }
                    Err(e) => return Err(e),
                }
            }
            match loaded.as_mut() {
                Some(l) if l.halo == halo => {
                    l.kept = None;
                    l.retain_alive(before)
                }
                _ => {
                    let kept = loaded.take().map(|l| l.balls).unwrap_or_default();
                    let (mut l, read) = self.load(halo, before, cx)?;
                    l.balls = kept;
                    l.balls
                        .retain(|&g, _| PointState::from_byte(before[g as usize]).is_alive());
                    sum.read += read;
                    *loaded = Some(l);
                }
            }
            let l = loaded.as_mut().expect("loaded above");
            // Balls pay only when the held box is much larger than the core: the first
            // attempt finds them, so a pass is computed twice (measured on the 2M scene,
            // BENCHMARKS.md §6: 200 shards of a 17.5 times larger box, -11 % CPU; 20
            // shards of 4.5 times, +32 %).
            let cores = l.core.iter().filter(|&&c| c).count();
            let near = near
                .filter(|_| l.pos.len() > BALL_RATIO * cores)
                .map(|h| h.min(halo));
            let complete = self.region(near.unwrap_or(halo));
            let sub = near.map(|_| balls::select(l, &complete, &l.balls));
            let view = match &sub {
                Some(s) => View {
                    pos: &s.pos,
                    gid: &s.gid,
                    core: &s.core,
                    ball: &s.ball,
                },
                None => View {
                    pos: &l.pos,
                    gid: &l.gid,
                    core: &l.core,
                    ball: &[],
                },
            };
            let r = attempt(self, &view, complete, &ends, &scratch_dir, waits, cx);
            match r {
                Ok((a, engine)) => {
                    sum.held += l.pos.len() as u64;
                    sum.loaded += view.pos.len() as u64;
                    sum.core += view.core.iter().filter(|&&c| c).count() as u64;
                    // Only a following step has a next pass to keep it for.
                    if sub.is_none() && waits.follows() {
                        l.kept = Some(Kept { pass, ..engine });
                    }
                    return self.finish(&a, halo, l.balls.len() as u64, sum, cx);
                }
                Err(Error::Shard(ShardStop::Uncertified { .. }))
                    if complete.is_everything() && view.pos.len() == l.pos.len() =>
                {
                    return Err(Error::Internal(
                        "a shard holding the whole cloud could not certify its points".into(),
                    ));
                }
                Err(Error::Shard(ShardStop::Uncertified { reach, .. }))
                    if near.is_some() && !reach.is_empty() =>
                {
                    // A ball for each: every point within its k-th distance (an upper
                    // bound of the true one; a little more, as the certificate is
                    // strict), from the held points; a ball leaving the held box widens it.
                    let far = self.region(halo);
                    let mut want = halo;
                    for (i, r) in reach {
                        let (p, g) = (view.pos[i as usize], view.gid[i as usize]);
                        let r = r * 1.001 + 1e-9 * diagonal;
                        let lack = r - far.clearance(p);
                        if !lack.is_finite() {
                            want = f64::INFINITY;
                        } else if lack >= 0.0 {
                            want = want.max(halo + lack * 1.01 + 1e-9 * diagonal);
                        }
                        l.balls.insert(g, r);
                    }
                    if want > halo {
                        halo = want.max(halo * 2.0);
                    }
                    if halo > diagonal {
                        halo = diagonal * 2.0 + 1.0;
                    }
                }
                Err(Error::Shard(ShardStop::Uncertified { need, .. })) => {
                    halo = widen(halo, need, diagonal);
                    write_bin(&hint, plan, pass, shard, &halo.to_le_bytes(), &cx.temps)?;
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// Adds a completed pass's figures to `sum` and writes its result.
    fn finish(
        &self,
        a: &Attempt,
        halo: f64,
        balls: u64,
        sum: &mut StepSummary,
        cx: &RunContext,
    ) -> Result<()> {
        sum.halo = halo;
        sum.balls += balls;
        sum.reductions += a.answered;
        sum.removed += self.write_result(a, &cx.temps)?;
        Ok(())
    }

    /// The pass on the engine kept from the pass before: the merged states after it
    /// replace the engine's own (see [`Engine::set_states`]), and its detector, which
    /// ran that pass, is told how it ended (as the one-machine pass loop tells it).
    fn run_kept(
        &self,
        l: &mut Loaded,
        before: &[u8],
        ends: &[PassEndFile],
        waits: &mut wait::Waits,
        cx: &RunContext,
    ) -> Result<Attempt> {
        let kept = l.kept.as_mut().expect("reuses() checked it");
        let gid = &l.gid;
        kept.engine
            .set_states(|i| PointState::from_byte(before[gid[i] as usize]));
        let last = ends.last().expect("a kept engine ran the pass before");
        replay_to(kept.engine.detector_mut(), std::slice::from_ref(last))?;
        let a = run_engine(self, &mut kept.engine, gid, &l.core, before, waits, cx)?;
        kept.pass = self.pass;
        Ok(a)
    }

    /// The near halo of a shard whose uncertified core points get balls (SOR, see
    /// `balls`): twice the k-th neighbour distance of a surface at the plan's median
    /// spacing (√k spacings), so that only sparse points need a ball. `None` for the
    /// other methods (their values read other points' lists: a wider box).
    fn near_halo(&self) -> Option<f64> {
        match &self.cfg.params.method {
            Method::Sor(p) => Some(2.0 * (p.k as f64).sqrt() * self.plan.halo),
            _ => None,
        }
    }

    /// Writes `pass-p/shard-i.bin`; returns the core points removed.
    fn write_result(&self, a: &Attempt, temps: &Temps) -> Result<u64> {
        let mut body = Vec::with_capacity(RESULT_HEAD + a.records.len() * RECORD);
        body.push(match a.end {
            PassEnd::Stop => 0,
            PassEnd::Removed(_) => 1,
        });
        body.push(a.scored as u8);
        body.extend_from_slice(&a.threshold.to_bits().to_le_bytes());
        body.extend_from_slice(&a.eps.to_bits().to_le_bytes());
        body.extend_from_slice(&(a.records.len() as u64).to_le_bytes());
        let mut removed = 0;
        for r in &a.records {
            body.extend_from_slice(&r.id.to_le_bytes());
            body.push(r.state);
            body.extend_from_slice(&r.score.to_bits().to_le_bytes());
            if PointState::from_byte(r.state).removed_pass().is_some() {
                removed += 1;
            }
        }
        report::encode(&mut body, &a.stats);
        let path = pass_dir(self.shared, self.pass).join(format!("shard-{}.bin", self.shard));
        write_bin(&path, self.plan, self.pass, self.shard, &body, temps)?;
        Ok(removed)
    }
}

/// What one attempt of a pass computed.
struct Attempt {
    /// Result records of the core points, by id.
    records: Vec<ResultRecord>,
    /// How the pass ended.
    end: PassEnd,
    /// Whether it computed scores.
    scored: bool,
    threshold: f64,
    eps: f64,
    /// Reductions answered.
    answered: usize,
    /// What the pass reports (this shard's histogram counts).
    stats: PassStats,
}

/// One attempt of a shard step on the loaded points.
/// The points an attempt hands the engine, in global id order, with their balls
/// (empty: none).
struct View<'a> {
    pos: &'a [[f64; 3]],
    gid: &'a [u64],
    core: &'a [bool],
    ball: &'a [f64],
}

/// One attempt on a new engine over `l`; returns the engine too (to keep, see [`Kept`]).
fn attempt(
    st: &ShardStep,
    l: &View,
    complete: Region,
    ends: &[PassEndFile],
    scratch_dir: &Path,
    waits: &mut wait::Waits,
    cx: &RunContext,
) -> Result<(Attempt, Kept)> {
    let mut kept = new_engine(st, l, complete, ends, scratch_dir, cx)?;
    // Every point of a new engine is alive before the pass.
    let a = run_engine(st, &mut kept.engine, l.gid, l.core, &[], waits, cx)?;
    Ok((a, kept))
}

/// An engine over the points of `l`, a shard of the cloud, its detector brought to the
/// phase the passes before left.
fn new_engine(
    st: &ShardStep,
    l: &View,
    complete: Region,
    ends: &[PassEndFile],
    scratch_dir: &Path,
    cx: &RunContext,
) -> Result<Kept> {
    let (cfg, plan) = (st.cfg, st.plan);
    let (pos, core) = (l.pos, l.core);
    let n = pos.len();
    // Scratch files (for a budget smaller than the shard) beside the shared files.
    std::fs::create_dir_all(scratch_dir).map_err(|e| Error::io(scratch_dir, e))?;
    cx.temps.register(scratch_dir);
    let cleanup = Cleanup(scratch_dir.to_path_buf(), cx.temps.clone());
    let scratch = Scratch::for_budget(scratch_dir, cfg.memory);
    // The loaded points are binned over their own bounds, in the global frame (their
    // coordinates are already about the global origin), by the one grid policy.
    let (blo, bhi) = pipeline::Bounds::of(pos).corners();
    let mut state = scratch.alloc::<PointState>(n, "shard-state.bin")?;
    state.as_mut_slice().fill(PointState::ALIVE);
    // Local ids are the loaded points' indexes, in global id order.
    let store = pipeline::bin(
        pipeline::grid(blo, bhi, n as u64),
        &pipeline::Coords::Rows(pos),
        [0.0; 3],
        state.as_slice(),
        &scratch,
    )?;
    let own: Vec<u8> = store.ids().iter().map(|l| core[l.index()] as u8).collect();
    let opts = pipeline::EngineRun::of(cfg).options(
        f64::from_bits(plan.quantum_bits),
        f64::from_bits(plan.diagonal_bits),
    );
    let mut engine = Engine::new(&cfg.params, store, state, opts, &scratch)?;
    let ball = match l.ball.is_empty() {
        true => Vec::new(),
        false => store_order(&engine, l.ball),
    };
    engine.set_shard(ShardView {
        own,
        complete,
        ball,
    });
    // A new detector: brought to the phase the passes before this one left.
    replay_to(engine.detector_mut(), ends)?;
    Ok(Kept {
        engine,
        pass: 0,
        _scratch: cleanup,
    })
}

/// Pass `st.pass` on `engine` (local ids index `gid` and `core`); the records of the
/// core points alive before it (`before`, by global id; empty: every point is).
fn run_engine(
    st: &ShardStep,
    engine: &mut Engine,
    gid: &[u64],
    core: &[bool],
    before: &[u8],
    waits: &mut wait::Waits,
    cx: &RunContext,
) -> Result<Attempt> {
    let pass = st.pass;
    let mut reduce = ShardReduce {
        step: st,
        temps: &cx.temps,
        cancel: &cx.cancel,
        waits,
        answered: 0,
    };
    let mut psum = PassesSummary::default();
    let (pr, end) = engine.run_pass(pass, &mut reduce, &cx.cancel, cx.progress, &mut psum)?;
    // A pass that stopped computed no scores; one that judged did.
    let scored = end != PassEnd::Stop;
    let scores = engine.scores_by_slot();
    let state = engine.state();
    let mut records: Vec<ResultRecord> = engine
        .store()
        .ids()
        .iter()
        .enumerate()
        .filter(|(_, l)| {
            let i = l.index();
            core[i]
                && (before.is_empty() || PointState::from_byte(before[gid[i] as usize]).is_alive())
        })
        .map(|(s, l)| ResultRecord {
            id: gid[l.index()],
            state: state[l.index()].byte(),
            score: scores[s],
        })
        .collect();
    records.sort_unstable_by_key(|r| r.id);
    Ok(Attempt {
        records,
        end,
        scored,
        threshold: pr.threshold,
        eps: pr.eps,
        answered: reduce.answered,
        stats: PassStats::of(&pr, &psum.warnings),
    })
}

/// `by_local` (indexed by the loaded points' order) in the engine store's slot order.
fn store_order(engine: &Engine, by_local: &[f64]) -> Vec<f64> {
    let ids = engine.store().ids();
    ids.iter().map(|l| by_local[l.index()]).collect()
}

struct Cleanup(PathBuf, Temps);
impl Drop for Cleanup {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
        self.1.unregister(&self.0);
    }
}
