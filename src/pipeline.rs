//! The out-of-core engine: ingest → bin → passes of (sweep, merge, judge) → write.
//!
//! ```text
//!  inputs ──stream──▶ ingest (coords per id, state) ──▶ Store (binned by cell)
//!                                                        │ plan: k-d split of cells
//!  per pass:  loader thread ──bounded(1)──▶ k-NN on chunk (rayon), halo ~2 k-NN radii
//!             sor:   mean distances → merge m, σ exactly → T → mask
//!             shift: stale lists into the graph → ε (exact merge) → smoothing,
//!                    normals, shifts over the whole graph → merge m, σ → T → mask
//!  outputs ◀──stream records again, copy byte for byte / patch per mode
//! ```
//!
//! This module knows chunks and merging but none of the method's arithmetic. A core
//! point whose k-NN a chunk could not certify is recomputed by an exact search, so the
//! output does not depend on the chunk plan or the thread count.

use crate::chunk::Chunk;
use crate::config::{Config, Method, Mode, Params};
use crate::error::{Error, Result};
use crate::graph::Graph;
use crate::io::mmap::ScratchVec;
use crate::io::source::Source;
use crate::method::{self, Scores};
use crate::neighbours::{Index, knn};
use crate::report::{Histogram, PassReport, RunReport, Truth};
use crate::shift::ShiftWork;
use crate::stats::{FixedPoint, Moments};
use crate::store::{ALIVE, CellBox, ChunkLimit, Grid, IGNORED, Scratch, Store, plan_chunks};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Bytes a loaded chunk needs per point for a method (arrays, index, k-NN lists). The
/// shift method's per-point arrays are global, not per chunk (see [`crate::graph`]).
fn bytes_per_point(p: &Params) -> usize {
    match p.method {
        // The shift method keeps each chunk's k-NN lists (12 bytes a neighbour) until
        // they are copied into the graph; SOR keeps only their mean and k-th distance.
        Method::Shift => 120 + 12 * p.k,
        Method::Sor => 170,
        Method::Radius => 120,
    }
}

/// Loaded points (core plus halo) a chunk may hold under a memory budget. A chunk being
/// computed holds about `bytes_per_point` per loaded point; the next one is loading
/// meanwhile. Measured peaks were about twice the estimate (BENCHMARKS.md §4), so a fifth
/// of the budget is planned per chunk.
pub fn max_loaded_points(memory: u64, p: &Params) -> u64 {
    ((memory as usize / 5) / (bytes_per_point(p) + 80)).max(2000) as u64
}

/// Resolves where each input's output goes, refusing to overwrite an input.
pub fn output_paths(cfg: &Config) -> Result<Vec<PathBuf>> {
    let out = &cfg.output.path;
    if out.as_os_str() == "-" {
        if cfg.inputs.len() != 1 {
            return Err(Error::Config(
                "-o - (stdout) takes exactly one input".into(),
            ));
        }
        // LAS to stdout: written to a temporary file first (the header is patched at
        // the end), then copied out.
        return Ok(vec![stdout_temp()]);
    }
    let paths: Vec<PathBuf> = if cfg.inputs.len() == 1 && !out.is_dir() {
        vec![out.clone()]
    } else {
        if !out.is_dir() {
            return Err(Error::Config(format!(
                "{}: with several inputs, -o must be an existing folder",
                out.display()
            )));
        }
        cfg.inputs
            .iter()
            .map(|i| out.join(i.file_name().unwrap_or_default()))
            .collect()
    };
    for p in &paths {
        let ext = p
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase());
        if !matches!(ext.as_deref(), Some("las") | Some("laz") | Some("ply")) {
            return Err(Error::Config(format!(
                "{}: output must end in .las, .laz or .ply",
                p.display()
            )));
        }
        let parent = match p.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if !parent.is_dir() {
            return Err(Error::Config(format!(
                "{}: output folder does not exist",
                parent.display()
            )));
        }
        for i in &cfg.inputs {
            if same_file(i, p) {
                return Err(Error::Config(format!(
                    "{}: refusing to overwrite the input {}",
                    p.display(),
                    i.display()
                )));
            }
        }
    }
    Ok(paths)
}

/// Where `-o -` is staged before it is copied to stdout.
fn stdout_temp() -> PathBuf {
    std::env::temp_dir().join(format!("pointsieve-stdout-{}.las", std::process::id()))
}

fn same_file(a: &Path, b: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
            return x.dev() == y.dev() && x.ino() == y.ino();
        }
    }
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

/// Scratch folder beside the output, removed on drop.
struct ScratchDir(PathBuf);

impl ScratchDir {
    fn new(beside: &Path) -> Result<ScratchDir> {
        let parent = match beside.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        let dir = parent.join(format!(".pointsieve-scratch-{}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        crate::io::register_temp(&dir);
        Ok(ScratchDir(dir))
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
        crate::io::unregister_temp(&self.0);
    }
}

/// Everything the passes need, per point by global id or by store slot.
struct Engine<'a> {
    params: &'a Params,
    store: Store,
    /// By global id.
    state: ScratchVec<u8>,
    /// By store slot: a chunk's core points are runs of slots, so a sweep writes this
    /// nearly in order (by id, a 300M-point run rewrote its pages scattered over the
    /// whole file for every chunk, and the kernel wrote them back over and over).
    score: ScratchVec<f64>,
    smoothed: Option<[ScratchVec<f64>; 3]>,
    /// The shift method's graph and working arrays, with alive and stale flags by slot.
    shift: Option<ShiftState>,
    limit: ChunkLimit,
    chunks: usize,
    /// Points loaded by the last sweep, core and halo.
    loaded: u64,
    pass_no: usize,
    fp: FixedPoint,
    resolved: u64,
    /// Smallest coordinate step of the inputs (LAS scale): scores closer to the mean
    /// than half of it cannot be told apart from it, so they are never judged outliers.
    quantum: f64,
}

/// What the shift method keeps from pass to pass, by store slot.
struct ShiftState {
    graph: Graph,
    work: ShiftWork,
    alive: ScratchVec<u8>,
    stale: ScratchVec<u8>,
}

impl ShiftState {
    fn new(points: usize, k: usize, scratch: &Scratch) -> Result<ShiftState> {
        Ok(ShiftState {
            graph: Graph::new(points, k, scratch)?,
            work: ShiftWork::new(points, k, scratch)?,
            alive: scratch.alloc::<u8>(points, "alive.bin")?,
            stale: scratch.alloc::<u8>(points, "stale.bin")?,
        })
    }
}

/// Runs a whole denoise as configured. The configuration must be validated.
pub fn run(cfg: &Config, progress: &dyn crate::Progress) -> Result<RunReport> {
    let threads = if cfg.threads == 0 {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    } else {
        cfg.threads
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::Internal(format!("thread pool: {e}")))?;
    pool.install(|| run_in_pool(cfg, threads, progress))
}

fn run_in_pool(cfg: &Config, threads: usize, progress: &dyn crate::Progress) -> Result<RunReport> {
    let t0 = Instant::now();
    let outputs = output_paths(cfg)?;
    let inputs: Vec<Source> = cfg
        .inputs
        .iter()
        .map(|p| Source::open(p))
        .collect::<Result<_>>()?;
    if cfg.output.mode == Mode::Classify && cfg.output.class > 31 {
        for (i, out) in inputs.iter().zip(&outputs) {
            let fmt = match i {
                Source::Las(l) => l.header.format.0,
                Source::Ply(..) => 0,
            };
            let to_las = crate::output::Kind::of(out) != Some(crate::output::Kind::Ply);
            if to_las && fmt < 6 {
                return Err(Error::bad(
                    i.path(),
                    format!(
                        "--class {} needs point formats 6-10 (the output is format {fmt}, classes 0-31)",
                        cfg.output.class
                    ),
                ));
            }
        }
    }
    let mut report = RunReport::new(cfg, &inputs, threads);
    let total: u64 = inputs.iter().map(|i| i.count()).sum();
    let n = usize::try_from(total).map_err(|_| Error::Internal("too many points".into()))?;
    let scratch_dir = ScratchDir::new(&outputs[0])?;
    // Per-point arrays share half of the budget (each at most an eighth of it); the
    // chunks being computed and loaded take most of the rest (see max_loaded_points).
    let scratch = Scratch {
        dir: Some(&scratch_dir.0),
        threshold: (cfg.memory / 8) as usize,
        heap_left: std::cell::Cell::new((cfg.memory / 2) as usize),
    };

    // Ingest: absolute coordinates per id, who takes part, and the truth labels.
    let t = Instant::now();
    let mut ax = scratch.alloc::<f64>(n, "raw-x.bin")?;
    let mut ay = scratch.alloc::<f64>(n, "raw-y.bin")?;
    let mut az = scratch.alloc::<f64>(n, "raw-z.bin")?;
    let mut state = scratch.alloc::<u8>(n, "state.bin")?;
    let mut truth = if cfg.truth_classes.is_empty() {
        None
    } else {
        Some(scratch.alloc::<u8>(n, "truth.bin")?)
    };
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut base = 0usize;
    let mut ignored = 0u64;
    progress.stage("reading", total);
    for inp in &inputs {
        let rl = inp.record_len();
        let (xs, ys, zs, st) = (
            ax.as_mut_slice(),
            ay.as_mut_slice(),
            az.as_mut_slice(),
            state.as_mut_slice(),
        );
        let mut tr = truth.as_mut().map(|t| t.as_mut_slice());
        inp.for_each_block(|first, block| {
            crate::check_interrupt()?;
            progress.inc((block.len() / rl) as u64);
            for (r, rec) in block.chunks_exact(rl).enumerate() {
                let g = base + first as usize + r;
                let p = inp.xyz(rec);
                // Squared distances of coordinates beyond 1e150 overflow f64.
                if p.iter().any(|v| !v.is_finite() || v.abs() > 1e150) {
                    return Err(Error::bad(
                        inp.path(),
                        format!(
                            "record {}: coordinate {:?} is not finite or beyond 1e150 (check the scale and offset)",
                            first as usize + r,
                            p
                        ),
                    ));
                }
                xs[g] = p[0];
                ys[g] = p[1];
                zs[g] = p[2];
                let class = inp.class(rec);
                let skip = cfg.ignore_classes.contains(&class)
                    || (!cfg.include_withheld && inp.withheld(rec));
                if let Some(t) = tr.as_mut() {
                    t[g] = cfg.truth_classes.contains(&class) as u8;
                }
                if skip {
                    st[g] = IGNORED;
                    ignored += 1;
                } else {
                    for a in 0..3 {
                        lo[a] = lo[a].min(p[a]);
                        hi[a] = hi[a].max(p[a]);
                    }
                }
            }
            Ok(())
        })?;
        base += inp.count() as usize;
    }
    progress.finish();
    report.stage("ingest", t);
    let participating = total - ignored;
    report.participating = participating;
    if participating == 0 {
        lo = [0.0; 3];
        hi = [0.0; 3];
    }
    report.origin = lo;

    // Bin into the store, in global coordinates about the minimum corner.
    let t = Instant::now();
    let extent = [0, 1, 2].map(|a| hi[a] - lo[a]);
    // The grid's offsets take 8 bytes a cell, at most 1/8 of the budget. Coarser grids
    // would cap the heap sooner but slow the chunk plan and exact searches (a 20M-point
    // SOR took 1.35x as long with 1/64 of the budget; BENCHMARKS.md §0).
    let max_cells = ((cfg.memory / 64) as usize).clamp(1, 1 << 21);
    let grid = Grid::new(extent, (participating as usize / 32).clamp(1, max_cells));
    let (xs, ys, zs) = (ax.as_slice(), ay.as_slice(), az.as_slice());
    let store = Store::build(
        grid,
        n,
        |g| [xs[g] - lo[0], ys[g] - lo[1], zs[g] - lo[2]],
        state.as_slice(),
        &scratch,
    )?;
    drop((ax, ay, az));
    let max_loaded = max_loaded_points(cfg.memory, &cfg.params);
    let limit = match cfg.chunk_points {
        Some(c) => ChunkLimit::Core(c as u64),
        None => ChunkLimit::Loaded(max_loaded, 0.0),
    };
    report.chunk_target = cfg.chunk_points.map(|c| c as u64).unwrap_or(max_loaded);
    report.grid_cells = store.grid.cells();
    report.stage("bin", t);

    let diag = (extent[0] * extent[0] + extent[1] * extent[1] + extent[2] * extent[2]).sqrt();
    let want_smooth = cfg.output.mode == Mode::Smooth;
    let mut eng = Engine {
        params: &cfg.params,
        score: scratch.alloc::<f64>(store.len(), "score.bin")?,
        smoothed: if want_smooth {
            Some([
                scratch.alloc::<f64>(n, "smooth-x.bin")?,
                scratch.alloc::<f64>(n, "smooth-y.bin")?,
                scratch.alloc::<f64>(n, "smooth-z.bin")?,
            ])
        } else {
            None
        },
        shift: if cfg.params.method == Method::Shift {
            Some(ShiftState::new(store.len(), cfg.params.k, &scratch)?)
        } else {
            None
        },
        store,
        state,
        limit,
        chunks: 0,
        loaded: 0,
        pass_no: 0,
        fp: FixedPoint::for_extent(diag),
        resolved: 0,
        quantum: inputs
            .iter()
            .map(Source::quantum)
            .fold(f64::INFINITY, f64::min),
    };

    let t = Instant::now();
    let passes = if want_smooth { 1 } else { cfg.params.passes };
    for pass in 1..=passes {
        let tp = Instant::now();
        progress.stage(&format!("pass {pass}"), 0);
        eng.pass_no = pass;
        let (mut pr, stop) = eng.pass(pass as u8, want_smooth, &mut report.warnings, progress)?;
        pr.chunks = eng.chunks;
        pr.loaded = eng.loaded;
        report.chunks = report.chunks.max(eng.chunks);
        progress.finish();
        pr.seconds = tp.elapsed().as_secs_f64();
        report.passes.push(pr);
        if stop {
            break;
        }
    }
    report.resolved = eng.resolved;
    report.stage("passes", t);

    if let Some(tr) = &truth {
        report.truth = Some(Truth::score(
            tr.as_slice(),
            eng.state.as_slice(),
            report.passes.len(),
        ));
    }

    // Write the outputs, streaming the inputs again.
    let t = Instant::now();
    let mut base = 0usize;
    progress.stage("writing", total);
    let by_id = if cfg.output.mode == Mode::Score {
        Some(eng.scores_by_id(n, &scratch)?)
    } else {
        None
    };
    let decisions = crate::output::Decisions {
        state: eng.state.as_slice(),
        score: by_id.as_ref().map_or(&[][..], |v| v.as_slice()),
        smoothed: eng
            .smoothed
            .as_ref()
            .map(|s| [s[0].as_slice(), s[1].as_slice(), s[2].as_slice()]),
        origin: lo,
    };
    for (inp, out) in inputs.iter().zip(&outputs) {
        let (n, notes) = crate::output::write(
            inp,
            base,
            out,
            cfg.output.mode,
            cfg.output.class,
            &decisions,
            progress,
        )?;
        report.outputs.push((out.clone(), n));
        report.notes.extend(notes);
        base += inp.count() as usize;
    }
    progress.finish();
    if cfg.output.path.as_os_str() == "-" {
        let staged = &outputs[0];
        let copied = std::fs::File::open(staged).and_then(|mut f| {
            let mut so = std::io::stdout().lock();
            std::io::copy(&mut f, &mut so).and_then(|_| std::io::Write::flush(&mut so))
        });
        let _ = std::fs::remove_file(staged);
        copied.map_err(|e| Error::io("<stdout>", e))?;
    }
    report.stage("write", t);
    report.removed = eng
        .state
        .as_slice()
        .iter()
        .filter(|&&s| s != ALIVE && s != IGNORED)
        .count() as u64;
    report.seconds = t0.elapsed().as_secs_f64();
    report.peak_rss_bytes = crate::report::peak_rss();
    Ok(report)
}

impl Engine<'_> {
    fn alive(&self) -> u64 {
        self.state
            .as_slice()
            .iter()
            .filter(|&&s| s == ALIVE)
            .count() as u64
    }

    /// One pass; returns its report and whether to stop iterating.
    fn pass(
        &mut self,
        pass: u8,
        want_smooth: bool,
        warnings: &mut Vec<String>,
        progress: &dyn crate::Progress,
    ) -> Result<(PassReport, bool)> {
        let p = self.params;
        let alive = self.alive();
        let mut pr = PassReport {
            pass: pass as usize,
            alive,
            chunks: 0,
            ..PassReport::default()
        };
        let k = p.k as u64;
        if p.method != Method::Radius && alive <= k {
            warnings.push(format!(
                "pass {pass}: only {alive} points take part, fewer than k + 1 = {}: nothing could be judged",
                k + 1
            ));
            return Ok((pr, true));
        }
        match p.method {
            Method::Radius => {
                let r = p.radius;
                let halo = r * (1.0 + 1e-6) + 1e-9 * self.fp.unit;
                pr.halo = halo;
                self.sweep(
                    halo,
                    progress,
                    |c, idx| method::radius_scores(c, idx, r),
                    |store, state, gid, pos, _| {
                        let lo = pos.map(|v| v - 2.0 * r);
                        let hi = pos.map(|v| v + 2.0 * r);
                        let c = store.load_box(lo, hi, state, &[(gid, pos)]);
                        let idx = Index::build(&c);
                        let s = method::radius_scores(&c, &idx, r);
                        let i = c.id.iter().position(|&g| g == gid).unwrap();
                        s.value[i]
                    },
                )?;
                pr.threshold = p.min_neighbours as f64;
                let removed = self.apply(pass, |s| s < p.min_neighbours as f64);
                pr.removed = removed;
                return Ok((pr, removed == 0));
            }
            Method::Sor | Method::Shift => {}
        }
        let halo1 = self.knn_halo();
        pr.halo = halo1;
        if p.method == Method::Sor {
            // One sweep of mean k-NN distances.
            let k = p.k;
            let m1 = self.sweep(
                halo1,
                progress,
                |c, idx| method::sor_scores(c, idx, k),
                |store, state, gid, pos, reach| {
                    let nn = store.knn_exact(pos, gid, k, state, reach);
                    nn.iter().map(|c| c.0.sqrt()).sum::<f64>() / nn.len().max(1) as f64
                },
            )?;
            pr.mean = m1.mean(&self.fp);
            pr.std_dev = m1.std_dev(&self.fp);
            pr.threshold = (pr.mean + p.sigma * pr.std_dev).max(pr.mean + 0.5 * self.quantum);
            let t = pr.threshold;
            pr.histogram = Some(self.histogram(&pr));
            pr.removed = self.apply(pass, |s| s > t);
            let stop = pr.removed == 0;
            return Ok((pr, stop));
        }
        // Shift: bring the graph up to date (ε from its k-th distances), then the
        // method over the whole graph.
        let (m1, queries) = self.update_graph(halo1, progress)?;
        pr.knn_queries = queries;
        let eps = m1.mean(&self.fp);
        pr.eps = eps;
        if eps <= 0.0 {
            warnings.push(format!(
                "pass {pass}: ε = 0 (every point has k duplicates): nothing could be judged"
            ));
            return Ok((pr, true));
        }
        let m2 = self.shifts(eps, want_smooth);
        pr.mean = m2.mean(&self.fp);
        pr.std_dev = m2.std_dev(&self.fp);
        pr.threshold = (pr.mean + p.sigma * pr.std_dev).max(pr.mean + 0.5 * self.quantum);
        if want_smooth {
            return Ok((pr, true));
        }
        let t = pr.threshold;
        pr.histogram = Some(self.histogram(&pr));
        pr.removed = self.apply(pass, |s| s > t);
        let stop = pr.removed == 0;
        Ok((pr, stop))
    }

    /// Recomputes the stale k-NN lists of the graph (all of them in the first pass):
    /// one sweep over the chunks holding stale points, certified lists from the chunk,
    /// the others by an exact search. Returns the moments of the k-th distances and the
    /// number of lists computed.
    fn update_graph(
        &mut self,
        halo: f64,
        progress: &dyn crate::Progress,
    ) -> Result<(Moments, u64)> {
        let k = self.params.k;
        let full_plan = self.plan(halo);
        let sh = self.shift.as_mut().expect("shift state");
        {
            let ids = self.store.ids();
            let state = self.state.as_slice();
            sh.alive
                .as_mut_slice()
                .par_iter_mut()
                .zip(ids.par_iter())
                .with_min_len(4096)
                .for_each(|(a, &g)| *a = (state[g as usize] == ALIVE) as u8);
        }
        let n_stale = sh
            .graph
            .mark_stale(sh.alive.as_slice(), sh.stale.as_mut_slice());
        let stale = sh.stale.as_slice();
        let plan: Vec<CellBox> = full_plan
            .into_iter()
            .filter(|b| self.store.any_in_core(b, |s| stale[s] != 0))
            .collect();
        self.chunks = plan.len();
        let graph = &mut sh.graph;
        let (store, state) = (&self.store, self.state.as_slice());
        let mut resolved = 0u64;
        self.loaded = for_each_chunk(
            store,
            state,
            &plan,
            halo,
            self.pass_no,
            progress,
            |c, idx| {
                let select: Vec<bool> = (0..c.len())
                    .map(|i| c.core[i] && stale[c.slot[i] as usize] != 0)
                    .collect();
                let nn = knn(c, idx, k, &select);
                let mut bad = Vec::new();
                for i in (0..c.len()).filter(|&i| select[i]) {
                    if nn.certified[i] {
                        graph.set(
                            c.slot[i] as usize,
                            nn.of(i).iter().map(|&j| c.slot[j as usize]),
                        );
                    } else {
                        bad.push(i);
                    }
                }
                // Resolved per chunk, in parallel, so nothing accumulates over the sweep.
                let exact: Vec<Vec<(f64, u64, u32)>> = bad
                    .par_iter()
                    .map(|&i| {
                        let reach = nn.kth(i).unwrap_or(f64::INFINITY);
                        store.knn_exact(c.pos(i), c.id[i], k, state, reach)
                    })
                    .collect();
                for (&i, e) in bad.iter().zip(&exact) {
                    graph.set(c.slot[i] as usize, e.iter().map(|e| e.2));
                }
                resolved += bad.len() as u64;
                Ok(())
            },
        )?;
        self.resolved += resolved;
        let moments = graph.kth_moments(self.store.axes(), sh.alive.as_slice(), &self.fp);
        Ok((moments, n_stale))
    }

    /// The shift of every alive point into `score` (and the smoothed positions when
    /// asked); returns their exact moments.
    fn shifts(&mut self, eps: f64, keep: bool) -> Moments {
        let sh = self.shift.as_mut().expect("shift state");
        sh.work.run(
            self.store.axes(),
            &sh.graph,
            sh.alive.as_slice(),
            eps,
            self.params,
        );
        let (alive, ids, v) = (sh.alive.as_slice(), self.store.ids(), sh.work.scores());
        let score = self.score.as_mut_slice();
        let mut m = Moments::default();
        for s in 0..alive.len() {
            if alive[s] != 0 {
                score[s] = v[s];
                m.push(self.fp.quantise(v[s]));
            }
        }
        if keep && let Some(out) = self.smoothed.as_mut() {
            let sm = sh.work.smoothed();
            for a in 0..3 {
                let o = out[a].as_mut_slice();
                for s in 0..alive.len() {
                    if alive[s] != 0 {
                        o[ids[s] as usize] = sm[a][s];
                    }
                }
            }
        }
        m
    }

    /// The chunk plan for a sweep with `halo`.
    fn plan(&self, halo: f64) -> Vec<CellBox> {
        plan_chunks(
            &self.store,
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
    fn knn_halo(&self) -> f64 {
        const SAMPLE: usize = 4096;
        let g = &self.store.grid;
        let (k, state, ids) = (self.params.k, self.state.as_slice(), self.store.ids());
        let axes = self.store.axes();
        let step = (ids.len() / SAMPLE).max(1);
        let mut kth: Vec<f64> = (0..ids.len())
            .step_by(step)
            .filter(|&s| state[ids[s] as usize] == ALIVE)
            .collect::<Vec<usize>>()
            .par_iter()
            .filter_map(|&s| {
                let p = [axes[0][s], axes[1][s], axes[2][s]];
                let nn = self.store.knn_exact(p, ids[s], k, state, f64::INFINITY);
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
    /// point that a chunk could not certify gets `resolve(store, state, gid, position,
    /// reach)` at once (an exact computation; `reach` from [`Scores::reach`]), so
    /// nothing accumulates over the sweep. Returns the moments of all the scores.
    fn sweep(
        &mut self,
        halo: f64,
        progress: &dyn crate::Progress,
        f: impl Fn(&Chunk, &Index) -> Scores + Sync,
        resolve: impl Fn(&Store, &[u8], u64, [f64; 3], f64) -> f64 + Sync,
    ) -> Result<Moments> {
        let plan = self.plan(halo);
        self.chunks = plan.len();
        let score = self.score.as_mut_slice();
        let fp = self.fp;
        let mut moments = Moments::default();
        let mut resolved = 0u64;
        let (store, state) = (&self.store, self.state.as_slice());
        self.loaded = for_each_chunk(
            store,
            state,
            &plan,
            halo,
            self.pass_no,
            progress,
            |c, idx| {
                let s = f(c, idx);
                let bad: Vec<usize> = (0..c.len()).filter(|&i| c.core[i] && !s.valid[i]).collect();
                // Exact answers for what the chunk could not certify, in parallel.
                let exact: Vec<f64> = bad
                    .par_iter()
                    .map(|&i| resolve(store, state, c.id[i], c.pos(i), s.reach[i]))
                    .collect();
                resolved += bad.len() as u64;
                for i in (0..c.len()).filter(|&i| c.core[i] && s.valid[i]) {
                    score[c.slot[i] as usize] = s.value[i];
                    moments.push(fp.quantise(s.value[i]));
                }
                for (&i, &v) in bad.iter().zip(&exact) {
                    score[c.slot[i] as usize] = v;
                    moments.push(fp.quantise(v));
                }
                Ok(())
            },
        )?;
        self.resolved += resolved;
        Ok(moments)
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
        let (score, state) = (self.score.as_slice(), self.state.as_slice());
        for (&g, &v) in self.store.ids().iter().zip(score) {
            if state[g as usize] == ALIVE {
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

    /// Marks alive points whose score satisfies `remove` as removed in `pass`.
    fn apply(&mut self, pass: u8, remove: impl Fn(f64) -> bool) -> u64 {
        let (score, state) = (self.score.as_slice(), self.state.as_mut_slice());
        let mut n = 0;
        for (&g, &v) in self.store.ids().iter().zip(score) {
            let s = &mut state[g as usize];
            if *s == ALIVE && remove(v) {
                *s = pass;
                n += 1;
            }
        }
        n
    }

    /// The scores by global id (for `--mode score`), from the slot-ordered ones.
    fn scores_by_id(&self, n: usize, scratch: &Scratch) -> Result<ScratchVec<f64>> {
        let mut out = scratch.alloc::<f64>(n, "score-by-id.bin")?;
        let o = out.as_mut_slice();
        for (&g, &v) in self.store.ids().iter().zip(self.score.as_slice()) {
            o[g as usize] = v;
        }
        Ok(out)
    }
}

/// Loads the chunks of `plan` with `halo` and builds their indexes on a loader thread
/// (one chunk ahead, through a bounded channel, so at most three chunks exist at once:
/// one computed, one waiting, one being loaded), and runs `f` on each non-empty one
/// with its index, in plan order. Returns the points loaded.
fn for_each_chunk(
    store: &Store,
    state: &[u8],
    plan: &[CellBox],
    halo: f64,
    pass_no: usize,
    progress: &dyn crate::Progress,
    mut f: impl FnMut(&Chunk, &Index) -> Result<()>,
) -> Result<u64> {
    progress.stage(&format!("pass {pass_no}"), plan.len() as u64);
    let (tx, rx) = crossbeam_channel::bounded::<(Chunk, Option<Index>)>(1);
    std::thread::scope(|sc| -> Result<u64> {
        // The loader also builds each chunk's index (mostly serial work), so that it
        // overlaps the previous chunk's parallel queries instead of idling a core.
        sc.spawn(move || {
            for b in plan {
                let c = store.load(*b, halo, state);
                let idx = (!c.is_empty()).then(|| Index::build(&c));
                if tx.send((c, idx)).is_err() {
                    break;
                }
            }
        });
        // Moved in here so that it is dropped whenever this closure returns, early or
        // not: a loader blocked on the full channel then wakes up and ends. (Kept
        // outside, an error or Ctrl-C here left the scope waiting for it forever.)
        let rx = rx;
        let mut loaded = 0u64;
        for (c, idx) in rx.iter() {
            crate::check_interrupt()?;
            progress.inc(1);
            let Some(idx) = idx else { continue };
            loaded += c.len() as u64;
            f(&c, &idx)?;
        }
        Ok(loaded)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::{ALIVE, Grid, Scratch};

    /// Regression: an error (or Ctrl-C) in the first chunk of a sweep hung the run,
    /// because the loader thread stayed blocked on the full channel.
    #[test]
    fn a_failing_chunk_ends_the_sweep_instead_of_hanging() {
        let n = 5000;
        let pts: Vec<[f64; 3]> = (0..n)
            .map(|i| {
                [
                    (i % 100) as f64,
                    (i / 100) as f64,
                    ((i * 7) % 13) as f64 * 0.1,
                ]
            })
            .collect();
        let state = vec![ALIVE; n];
        let store = Store::build(
            Grid::new([99.0, 49.0, 1.2], 400),
            n,
            |g| pts[g],
            &state,
            &Scratch::heap(),
        )
        .unwrap();
        let plan = plan_chunks(&store, ChunkLimit::Core(200));
        assert!(plan.len() >= 10);
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut seen = 0;
            let r = for_each_chunk(&store, &state, &plan, 1.0, 1, &crate::NoProgress, |_, _| {
                seen += 1;
                Err(Error::Internal("stop".into()))
            });
            let _ = tx.send((r.is_err(), seen));
        });
        let got = rx.recv_timeout(std::time::Duration::from_secs(20));
        assert_eq!(
            got.ok(),
            Some((true, 1)),
            "the sweep did not end after its error"
        );
    }
}
