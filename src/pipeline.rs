//! The out-of-core engine: ingest → bin → passes of (sweep, merge, judge) → write.
//!
//! ```text
//!  inputs ──stream──▶ ingest (coords per id, state) ──▶ Store (binned by cell)
//!                                                        │ plan: k-d split of cells
//!  per pass:  loader thread ──bounded(1)──▶ method on chunk (rayon) ──▶ scores by id
//!             sweep ε (halo ~2ε) → merge exactly → sweep shifts (halo (S+2)ε)
//!             → merge m, σ exactly → T → mask
//!  outputs ◀──stream records again, copy byte for byte / patch per mode
//! ```
//!
//! This module knows chunks and merging but none of the method's arithmetic; the
//! method (see [`crate::method`]) knows nothing of files or other chunks. A core point
//! whose result a chunk could not certify is recomputed from a wider load, so the
//! output does not depend on the chunk plan or the thread count.

use crate::chunk::Chunk;
use crate::config::{Config, Method, Mode, Params};
use crate::error::{Error, Result};
use crate::io::mmap::ScratchVec;
use crate::io::source::Source;
use crate::method::{self, Scores};
use crate::neighbours::Index;
use crate::report::{Histogram, PassReport, RunReport, Truth};
use crate::stats::{FixedPoint, Moments};
use crate::store::{ALIVE, CellBox, ChunkLimit, Grid, IGNORED, Scratch, Store, plan_chunks};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Bytes a loaded chunk needs per point for a method (arrays, index, k-NN, smoothing).
fn bytes_per_point(p: &Params) -> usize {
    match p.method {
        Method::Shift => 220 + 28 * p.k,
        Method::Sor => 120 + 12 * p.k,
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

/// What a sweep returns: the merged moments of the valid core scores, and per chunk
/// the core points (id, position) it could not certify.
type SweepOut = (Moments, Vec<Vec<(u64, [f64; 3])>>);

/// Everything the passes need, indexed by global id where per point.
struct Engine<'a> {
    params: &'a Params,
    store: Store,
    state: ScratchVec<u8>,
    score: ScratchVec<f64>,
    smoothed: Option<[ScratchVec<f64>; 3]>,
    limit: ChunkLimit,
    chunks: usize,
    pass_no: usize,
    fp: FixedPoint,
    resolved: u64,
    /// Smallest coordinate step of the inputs (LAS scale): scores closer to the mean
    /// than half of it cannot be told apart from it, so they are never judged outliers.
    quantum: f64,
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
    let scratch = Scratch {
        dir: Some(&scratch_dir.0),
        threshold: (cfg.memory / 8) as usize,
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
        score: scratch.alloc::<f64>(n, "score.bin")?,
        smoothed: if want_smooth {
            Some([
                scratch.alloc::<f64>(n, "smooth-x.bin")?,
                scratch.alloc::<f64>(n, "smooth-y.bin")?,
                scratch.alloc::<f64>(n, "smooth-z.bin")?,
            ])
        } else {
            None
        },
        store,
        state,
        limit,
        chunks: 0,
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
    let decisions = crate::output::Decisions {
        state: eng.state.as_slice(),
        score: eng.score.as_slice(),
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
                let (_, bad) =
                    self.sweep(halo, progress, |c, idx| method::radius_scores(c, idx, r))?;
                for (gid, pos) in bad.into_iter().flatten() {
                    let lo = pos.map(|v| v - 2.0 * r);
                    let hi = pos.map(|v| v + 2.0 * r);
                    let c = self
                        .store
                        .load_box(lo, hi, self.state.as_slice(), &[(gid, pos)]);
                    let idx = Index::build(&c);
                    let s = method::radius_scores(&c, &idx, r);
                    let i = c.id.iter().position(|&g| g == gid).unwrap();
                    self.score.as_mut_slice()[gid as usize] = s.value[i];
                    self.resolved += 1;
                }
                pr.threshold = p.min_neighbours as f64;
                let removed = self.apply(pass, |s| s < p.min_neighbours as f64);
                pr.removed = removed;
                return Ok((pr, removed == 0));
            }
            Method::Sor | Method::Shift => {}
        }
        // Sweep 1: k-th distances (ε), or SOR's mean distances.
        let halo1 = self.knn_halo();
        let sor = p.method == Method::Sor;
        let (m1, bad) = self.sweep(halo1, progress, |c, idx| {
            let (kth, knn) = method::kth_distance(c, idx, p.k);
            if sor {
                method::sor_scores(c, &knn)
            } else {
                kth
            }
        })?;
        let mut m1 = m1;
        for (gid, pos) in bad.into_iter().flatten() {
            let nn = self.store.knn_exact(pos, gid, p.k, self.state.as_slice());
            let v = if sor {
                nn.iter().map(|c| c.0.sqrt()).sum::<f64>() / nn.len().max(1) as f64
            } else {
                nn.last().map(|c| c.0.sqrt()).unwrap_or(0.0)
            };
            self.score.as_mut_slice()[gid as usize] = v;
            m1.push(self.fp.quantise(v));
            self.resolved += 1;
        }
        pr.halo = halo1;
        if sor {
            pr.mean = m1.mean(&self.fp);
            pr.std_dev = m1.std_dev(&self.fp);
            pr.threshold = (pr.mean + p.sigma * pr.std_dev).max(pr.mean + 0.5 * self.quantum);
            let t = pr.threshold;
            pr.histogram = Some(self.histogram(&pr));
            pr.removed = self.apply(pass, |s| s > t);
            let stop = pr.removed == 0;
            return Ok((pr, stop));
        }
        let eps = m1.mean(&self.fp);
        pr.eps = eps;
        if eps <= 0.0 {
            warnings.push(format!(
                "pass {pass}: ε = 0 (every point has k duplicates): nothing could be judged"
            ));
            return Ok((pr, true));
        }
        // Sweep 2: shifts, with a halo covering every dependency of a core point.
        let reach = (p.steps() + 2) as f64 * eps;
        let halo2 = reach * (1.0 + 1e-6);
        pr.halo = halo2;
        let keep = want_smooth;
        let (m2, bad) = self.sweep(halo2, progress, |c, idx| {
            method::shift_scores(c, idx, eps, p, keep)
        })?;
        let mut m2 = m2;
        for group in &bad {
            for v in self.resolve_shift(group, eps, reach, keep)? {
                m2.push(self.fp.quantise(v));
            }
        }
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

    /// Halo for k-NN sweeps: about twice the typical k-NN radius, estimated from the
    /// previous ε or from the grid density. Only speed depends on it: uncertified
    /// points are resolved exactly.
    fn knn_halo(&self) -> f64 {
        let g = &self.store.grid;
        let nonempty = (0..g.cells())
            .filter(|&c| self.store.cell_count(c) > 0)
            .count()
            .max(1);
        let per_cell = self.store.len() as f64 / nonempty as f64;
        let est =
            g.cell * (self.params.k as f64 / (std::f64::consts::PI * per_cell.max(1.0))).sqrt();
        (2.0 * est).max(g.cell / 20.0)
    }

    /// Loads every chunk (on a loader thread, one chunk ahead) and runs `f` on it; stores
    /// valid core scores by id and merges them. Returns the moments and the core points
    /// that could not be certified.
    fn sweep(
        &mut self,
        halo: f64,
        progress: &dyn crate::Progress,
        f: impl Fn(&Chunk, &Index) -> Scores + Sync,
    ) -> Result<SweepOut> {
        let plan: Vec<CellBox> = plan_chunks(
            &self.store,
            match self.limit {
                ChunkLimit::Loaded(n, _) => ChunkLimit::Loaded(n, halo),
                core => core,
            },
        );
        self.chunks = plan.len();
        progress.stage(&format!("pass {}", self.pass_no), plan.len() as u64);
        let (tx, rx) = crossbeam_channel::bounded::<Chunk>(1);
        let store = &self.store;
        let state = self.state.as_slice();
        let plan = &plan;
        let score = self.score.as_mut_slice();
        let fp = self.fp;
        let mut smoothed = self.smoothed.as_mut().map(|s| {
            let [a, b, c] = s;
            [a.as_mut_slice(), b.as_mut_slice(), c.as_mut_slice()]
        });
        let mut moments = Moments::default();
        let mut bad = Vec::new();
        std::thread::scope(|sc| -> Result<()> {
            sc.spawn(move || {
                for b in plan {
                    let c = store.load(*b, halo, state);
                    if tx.send(c).is_err() {
                        break;
                    }
                }
            });
            for c in rx.iter() {
                crate::check_interrupt()?;
                progress.inc(1);
                if c.is_empty() {
                    continue;
                }
                let s = f(&c, &Index::build(&c));
                let mut chunk_bad = Vec::new();
                for i in 0..c.len() {
                    if !c.core[i] {
                        continue;
                    }
                    let gid = c.id[i];
                    if s.valid[i] {
                        score[gid as usize] = s.value[i];
                        moments.push(fp.quantise(s.value[i]));
                        if let (Some(sm), Some(pos)) = (smoothed.as_mut(), s.smoothed.as_ref()) {
                            sm[0][gid as usize] = pos.x[i];
                            sm[1][gid as usize] = pos.y[i];
                            sm[2][gid as usize] = pos.z[i];
                        }
                    } else {
                        chunk_bad.push((gid, c.pos(i)));
                    }
                }
                if !chunk_bad.is_empty() {
                    bad.push(chunk_bad);
                }
            }
            Ok(())
        })?;
        Ok((moments, bad))
    }

    /// Recomputes the shifts of a group of core points (near each other: they come
    /// from one chunk) from one load around their exact neighbours, widening the load
    /// for those still uncertified. Returns the shifts.
    fn resolve_shift(
        &mut self,
        group: &[(u64, [f64; 3])],
        eps: f64,
        reach: f64,
        keep: bool,
    ) -> Result<Vec<f64>> {
        let p = self.params;
        let mut todo: Vec<(u64, [f64; 3])> = group.to_vec();
        todo.sort_by_key(|t| t.0);
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for &(gid, pos) in &todo {
            let nn = self.store.knn_exact(pos, gid, p.k, self.state.as_slice());
            for q in nn.iter().map(|c| c.2).chain(std::iter::once(pos)) {
                for a in 0..3 {
                    lo[a] = lo[a].min(q[a]);
                    hi[a] = hi[a].max(q[a]);
                }
            }
        }
        self.resolved += todo.len() as u64;
        let mut out = Vec::with_capacity(todo.len());
        let mut margin = reach * (1.0 + 1e-6);
        for _attempt in 0..64 {
            let blo = lo.map(|v| v - margin);
            let bhi = hi.map(|v| v + margin);
            let c = self.store.load_box(blo, bhi, self.state.as_slice(), &todo);
            let idx = Index::build(&c);
            let s = method::shift_scores(&c, &idx, eps, p, keep);
            let everything = c.region.is_everything();
            let mut left = Vec::new();
            for i in (0..c.len()).filter(|&i| c.core[i]) {
                let gid = c.id[i] as usize;
                if s.valid[i] || everything {
                    self.score.as_mut_slice()[gid] = s.value[i];
                    if let (Some(sm), Some(sp)) = (self.smoothed.as_mut(), s.smoothed.as_ref()) {
                        sm[0].as_mut_slice()[gid] = sp.x[i];
                        sm[1].as_mut_slice()[gid] = sp.y[i];
                        sm[2].as_mut_slice()[gid] = sp.z[i];
                    }
                    out.push(s.value[i]);
                } else {
                    left.push((c.id[i], c.pos(i)));
                }
            }
            if left.is_empty() {
                return Ok(out);
            }
            left.sort_by_key(|t| t.0);
            todo = left;
            margin *= 2.0;
        }
        Err(Error::Internal(format!(
            "could not certify the shift of {} points",
            todo.len()
        )))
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
        let score = self.score.as_slice();
        for (g, &s) in self.state.as_slice().iter().enumerate() {
            if s == ALIVE {
                let v = score[g];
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
        let score = self.score.as_slice();
        let mut n = 0;
        for (g, s) in self.state.as_mut_slice().iter_mut().enumerate() {
            if *s == ALIVE && remove(score[g]) {
                *s = pass;
                n += 1;
            }
        }
        n
    }
}
