//! A whole denoise: plan → open → ingest → bin → passes → truth → write → commit.
//!
//! ```text
//!  OutputPlan::make (every path checked, nothing read yet)
//!  inputs ──stream──▶ ingest: coordinates by global id, state, truth labels
//!                     ──▶ Store (binned by cell) ──▶ Engine::run (passes of the detector)
//!  outputs ◀──stream records again, staged under temporary names
//!  commit: every output, the report, the plot and the map renamed into place together
//! ```

use crate::config::{Config, Mode};
use crate::plan::{Kind, OutputPlan};
use crate::report::{RunReport, Truth};
use pointsieve_core::ids::PointState;
use pointsieve_core::run::{Cancel, Progress};
use pointsieve_core::{Error, Result};
use pointsieve_engine::scratch::{Scratch, ScratchVec};
use pointsieve_engine::store::Grid;
use pointsieve_engine::{Engine, EngineOptions, Store};
use pointsieve_io::output::{self, Decisions, WriteCx};
use pointsieve_io::{Source, Staged, Temps};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What a run is given from outside: cancellation (set by a signal handler or a library
/// user), the registry of temporary files (removed by a second interrupt), progress.
pub struct RunContext<'a> {
    /// Stops the run at its next chunk or block.
    pub cancel: Cancel,
    /// Temporary files and folders of the run.
    pub temps: Temps,
    /// Progress sink.
    pub progress: &'a dyn Progress,
}

impl RunContext<'_> {
    /// A context with a fresh token and registry and no progress display.
    pub fn quiet() -> RunContext<'static> {
        RunContext {
            cancel: Cancel::new(),
            temps: Temps::new(),
            progress: &pointsieve_core::run::NoProgress,
        }
    }
}

/// Runs a whole denoise as configured. The configuration must be validated.
pub fn run(cfg: &Config, cx: &RunContext) -> Result<RunReport> {
    let threads = if cfg.threads == 0 {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    } else {
        cfg.threads
    };
    // Everything the run will write is checked before any input is opened.
    let plan = OutputPlan::make(cfg)?;
    in_pool(threads, || run_in_pool(cfg, &plan, threads, cx))
}

/// Runs `f` in a pool of `threads` worker threads.
pub(crate) fn in_pool<T: Send>(threads: usize, f: impl FnOnce() -> Result<T> + Send) -> Result<T> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::Internal(format!("thread pool: {e}")))?;
    pool.install(f)
}

/// The spool file of standard input (`None` if `-` is not an input): errors, warnings
/// and notes name it `<stdin>`.
fn spool_path(plan: &OutputPlan, scratch: &Path) -> Option<PathBuf> {
    plan.inputs
        .iter()
        .any(|i| i.is_stdin())
        .then(|| scratch.join("stdin.spool"))
}

/// Scratch folder beside the first output, removed on drop. Its lock file
/// ([`crate::stale::SCRATCH_LOCK`]) is held for the folder's whole life: that lock, not
/// the PID in its name, tells other runs (in any PID namespace) that it is in use.
pub(crate) struct ScratchDir {
    pub(crate) dir: PathBuf,
    temps: Temps,
    _lock: std::fs::File,
}

impl ScratchDir {
    pub(crate) fn new(parent: &Path, temps: &Temps) -> Result<ScratchDir> {
        // The first run of a process has the plain name; later or concurrent ones (a
        // library caller's) a `.N` suffix, so one run's drop cannot remove another's. A
        // name already taken (a run of the same PID in another namespace, a leftover)
        // moves on to the next suffix.
        static RUNS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        // The folder is never created here (the output plan or the caller checked it):
        // a mistyped one would leave a chain of new folders behind.
        if !parent.is_dir() {
            return Err(Error::Config(format!(
                "{}: the scratch folder's parent is not an existing folder",
                parent.display()
            )));
        }
        for _ in 0..1000 {
            let nth = RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let name = match nth {
                0 => format!(".pointsieve-scratch-{}", std::process::id()),
                n => format!(".pointsieve-scratch-{}.{n}", std::process::id()),
            };
            let dir = parent.join(name);
            match std::fs::create_dir(&dir) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(Error::io(&dir, e)),
            }
            let lock_path = dir.join(crate::stale::SCRATCH_LOCK);
            let lock = match std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create_new(true)
                .open(&lock_path)
            {
                Ok(f) => f,
                // Swept by another run between the mkdir and the lock (removed, or
                // locked by the sweep): take another name.
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::NotFound | std::io::ErrorKind::AlreadyExists
                    ) =>
                {
                    continue;
                }
                Err(e) => return Err(Error::io(&lock_path, e)),
            };
            if !pointsieve_io::staged::lock_fresh(&lock, &lock_path)
                .map_err(|e| Error::io(&lock_path, e))?
            {
                continue;
            }
            temps.register(&dir);
            return Ok(ScratchDir {
                dir,
                temps: temps.clone(),
                _lock: lock,
            });
        }
        Err(Error::io(
            parent,
            std::io::Error::other("no free name for a scratch folder"),
        ))
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
        self.temps.unregister(&self.dir);
    }
}

/// The inputs as the engine needs them: coordinates by id (dropped after binning),
/// state by id, truth labels, and the bounds of the participating points.
struct Ingested {
    /// The coordinates' copy, unless every input is memory-mapped.
    xyz: Option<[ScratchVec<f64>; 3]>,
    state: ScratchVec<PointState>,
    truth: Option<ScratchVec<u8>>,
    lo: [f64; 3],
    hi: [f64; 3],
    participating: u64,
}

/// Opens every input of the plan (standard input: its spool file).
pub(crate) fn open_inputs(
    cfg: &Config,
    plan: &OutputPlan,
    spool: Option<&Path>,
) -> Result<Vec<Source>> {
    let inputs: Vec<Source> = plan
        .inputs
        .iter()
        .map(|i| match (i.is_stdin(), spool) {
            (true, Some(s)) => Source::open(s),
            (true, None) => Err(Error::Internal("standard input was not spooled".into())),
            (false, _) => Source::open(&i.path),
        })
        .collect::<Result<_>>()?;
    // One cloud needs one coordinate system: refuse before any point is read.
    if !cfg.allow_mixed_crs {
        crate::info::check_crs(&inputs)?;
    }
    // Headers are known now: refuse what the outputs cannot hold before any work.
    for (i, out) in inputs.iter().zip(&plan.outputs) {
        output::check_output(i, out, cfg.output.mode)?;
    }
    let converted = |(i, out): (&Source, &PathBuf)| {
        matches!(i, Source::Ply(..))
            && matches!(Kind::of(out), Some(Kind::Las | Kind::Laz | Kind::Copc))
    };
    if cfg.output.las_scale.is_some() && !inputs.iter().zip(&plan.outputs).any(converted) {
        return Err(Error::Config(
            "--las-scale applies to PLY inputs written as LAS, LAZ or COPC; LAS and LAZ \
             inputs keep their own scale (their records are copied as they are)"
                .into(),
        ));
    }
    if cfg.output.mode == Mode::Classify && cfg.output.class > 31 {
        for (i, out) in inputs.iter().zip(&plan.outputs) {
            let fmt = match i {
                Source::Las(l) => l.header.format.0,
                Source::Ply(..) => 0,
            };
            // COPC converts to formats 6-8, which hold every class.
            let to_las = matches!(Kind::of(out), Some(Kind::Las | Kind::Laz));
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
    Ok(inputs)
}

/// Why a point's coordinates cannot take part, if they cannot: squared distances of
/// coordinates beyond 1e150 overflow f64.
pub(crate) fn unusable(p: [f64; 3]) -> Option<String> {
    p.iter()
        .any(|v| !v.is_finite() || v.abs() > 1e150)
        .then(|| format!("coordinate {p:?} is not finite or beyond 1e150"))
}

/// Where the bin reads the points' absolute coordinates by id (every point once to find
/// its cell, and once more when the scatter places it).
pub(crate) enum Coords<'a> {
    /// Copied by ingest into scratch arrays (LAZ and PLY inputs are decoded once).
    Copied(Box<[ScratchVec<f64>; 3]>),
    /// Decoded again from the inputs' memory-mapped records (every input is an
    /// uncompressed LAS): no copy. At 300M points a copy is 7.2 GB of scratch, and
    /// input, copy and store together exceeded the page cache.
    Mapped(&'a [Source]),
    /// Rows of an in-memory array (the Python module's `denoise`).
    Rows(&'a [[f64; 3]]),
}

/// Points ready for the engine: coordinates and state by id, and the bounds of the
/// participating ones.
pub(crate) struct Points<'a> {
    pub(crate) xyz: Coords<'a>,
    pub(crate) state: ScratchVec<PointState>,
    pub(crate) lo: [f64; 3],
    pub(crate) hi: [f64; 3],
    pub(crate) participating: u64,
}

/// How the engine runs, beyond the detector's parameters.
pub(crate) struct EngineRun {
    pub(crate) memory: u64,
    pub(crate) chunk_points: Option<usize>,
    pub(crate) smooth_only: bool,
}

/// What [`run_engine`] gives back: the engine (state, scores, smoothed positions) and
/// what the report needs.
pub(crate) struct Ran {
    pub(crate) engine: Engine,
    pub(crate) summary: pointsieve_engine::engine::PassesSummary,
    pub(crate) grid_cells: usize,
    pub(crate) bin_seconds: f64,
    pub(crate) pass_seconds: f64,
}

/// Bins the points into the store (f64 about the minimum corner) and runs the passes:
/// the part of a run shared by files and in-memory coordinates, so both decide alike.
/// `quantum` gives the threshold floor's step from the bounding-box diagonal.
pub(crate) fn run_engine(
    params: &crate::config::Params,
    how: &EngineRun,
    points: Points<'_>,
    quantum: impl FnOnce(f64) -> f64,
    scratch: &Scratch,
    cx: &RunContext,
) -> Result<Ran> {
    let t = Instant::now();
    let Points {
        xyz,
        state,
        lo,
        hi,
        participating,
    } = points;
    let n = state.len();
    let extent = [0, 1, 2].map(|a| hi[a] - lo[a]);
    // About 32 points a cell at any size. The grid's offsets (8 bytes a cell) and the
    // bin's cell ranks are scratch files, not heap, so the grid no longer has to stop
    // at 1/8 of the budget (1M cells at 64 MiB, which left 283 points a cell at 300M
    // points and made every exact search scan thousands of candidates). 2^24 cells
    // (128 MiB of offsets) serve 500M points.
    let grid = Grid::new(extent, (participating as usize / 32).clamp(1, 1 << 24));
    let rel = |p: [f64; 3]| [p[0] - lo[0], p[1] - lo[1], p[2] - lo[2]];
    let st = state.as_slice();
    let store = match xyz {
        Coords::Copied(copy) => {
            let [ax, ay, az] = &*copy;
            let (xs, ys, zs) = (ax.as_slice(), ay.as_slice(), az.as_slice());
            Store::build(grid, n, |g| rel([xs[g], ys[g], zs[g]]), st, scratch)?
        }
        Coords::Rows(rows) => Store::build(grid, n, |g| rel(rows[g]), st, scratch)?,
        Coords::Mapped(inputs) => {
            // Each input's first id, its records and record length.
            let mut base = 0usize;
            let files: Vec<(usize, &[u8], usize, &Source)> = inputs
                .iter()
                .map(|i| {
                    let recs = i
                        .mapped_records()
                        .ok_or_else(|| Error::Internal("input records are not mapped".into()));
                    let f = recs.map(|r| (base, r, i.record_len(), i));
                    base += i.count() as usize;
                    f
                })
                .collect::<Result<_>>()?;
            if base != n {
                return Err(Error::Internal(
                    "mapped inputs do not hold every point".into(),
                ));
            }
            Store::build(
                grid,
                n,
                |g| {
                    let (first, recs, rl, inp) = files[files.partition_point(|f| f.0 <= g) - 1];
                    let r = (g - first) * rl;
                    rel(inp.xyz(&recs[r..r + rl]))
                },
                st,
                scratch,
            )?
        }
    };
    let grid_cells = store.grid.cells();
    let bin_seconds = t.elapsed().as_secs_f64();
    cx.progress.log(&format!(
        "binned {participating} points into {grid_cells} grid cells ({bin_seconds:.1} s)"
    ));

    let diagonal = (extent[0] * extent[0] + extent[1] * extent[1] + extent[2] * extent[2]).sqrt();
    let opts = EngineOptions {
        memory: how.memory,
        chunk_points: how.chunk_points,
        quantum: quantum(diagonal),
        diagonal,
        smooth_only: how.smooth_only,
    };
    let mut engine = Engine::new(params, store, state, opts, scratch)?;
    let t = Instant::now();
    let summary = engine.run(&cx.cancel, cx.progress)?;
    Ok(Ran {
        engine,
        summary,
        grid_cells,
        bin_seconds,
        pass_seconds: t.elapsed().as_secs_f64(),
    })
}

fn ingest(
    cfg: &Config,
    inputs: &[Source],
    n: usize,
    scratch: &Scratch,
    cx: &RunContext,
) -> Result<Ingested> {
    let total = n as u64;
    // Mapped records are read again by the bin; other inputs are copied once.
    let mapped = inputs.iter().all(|i| i.mapped_records().is_some());
    let mut xyz = if mapped {
        None
    } else {
        Some([
            scratch.alloc::<f64>(n, "raw-x.bin")?,
            scratch.alloc::<f64>(n, "raw-y.bin")?,
            scratch.alloc::<f64>(n, "raw-z.bin")?,
        ])
    };
    let mut state = scratch.alloc::<PointState>(n, "state.bin")?;
    let mut truth = if cfg.truth_classes.is_empty() {
        None
    } else {
        Some(scratch.alloc::<u8>(n, "truth.bin")?)
    };
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut base = 0usize;
    let mut ignored = 0u64;
    cx.progress.stage("reading", total);
    for inp in inputs {
        let rl = inp.record_len();
        let st = state.as_mut_slice();
        let mut copy = xyz
            .as_mut()
            .map(|[x, y, z]| [x.as_mut_slice(), y.as_mut_slice(), z.as_mut_slice()]);
        let mut tr = truth.as_mut().map(|t| t.as_mut_slice());
        inp.for_each_block(|first, block| {
            cx.cancel.check()?;
            cx.progress.inc((block.len() / rl) as u64);
            for (r, rec) in block.chunks_exact(rl).enumerate() {
                let g = base + first as usize + r;
                let p = inp.xyz(rec);
                if let Some(msg) = unusable(p) {
                    return Err(Error::bad(
                        inp.path(),
                        format!(
                            "record {}: {msg} (check the scale and offset)",
                            first as usize + r
                        ),
                    ));
                }
                if let Some([xs, ys, zs]) = copy.as_mut() {
                    xs[g] = p[0];
                    ys[g] = p[1];
                    zs[g] = p[2];
                }
                let class = inp.class(rec);
                let skip = cfg.ignore_classes.contains(&class)
                    || (!cfg.include_withheld && inp.withheld(rec));
                if let Some(t) = tr.as_mut() {
                    t[g] = cfg.truth_classes.contains(&class) as u8;
                }
                if skip {
                    st[g] = PointState::IGNORED;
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
    cx.progress.finish();
    let participating = total - ignored;
    cx.progress.log(&format!(
        "read {total} points from {} input(s), {participating} taking part",
        inputs.len()
    ));
    if participating == 0 {
        lo = [0.0; 3];
        hi = [0.0; 3];
    }
    Ok(Ingested {
        xyz,
        state,
        truth,
        lo,
        hi,
        participating,
    })
}

fn run_in_pool(
    cfg: &Config,
    plan: &OutputPlan,
    threads: usize,
    cx: &RunContext,
) -> Result<RunReport> {
    let t0 = Instant::now();
    // Leftovers of killed runs in the folders this run writes to.
    let mut folders = vec![plan.scratch_parent.clone()];
    let vpc_outputs = plan.vpcs.iter().filter_map(|v| v.output.as_ref());
    let written = plan
        .outputs
        .iter()
        .chain(&plan.report)
        .chain(&plan.plot)
        .chain(&plan.map);
    folders.extend(
        written
            .chain(vpc_outputs)
            .map(|p| crate::plan::parent_of(p)),
    );
    let stale_notes = crate::stale::clean(&folders);
    // The scratch folder comes first: standard input is spooled into it.
    let scratch_dir = ScratchDir::new(&plan.scratch_parent, &cx.temps)?;
    let spool = spool_path(plan, &scratch_dir.dir);
    let r = run_with_scratch(cfg, plan, threads, cx, &scratch_dir, spool.as_deref(), t0);
    if let Some(s) = &spool {
        let _ = std::fs::remove_file(s);
        cx.temps.unregister(s);
    }
    match (r, &spool) {
        (Ok(mut report), Some(s)) => {
            report.notes.splice(0..0, stale_notes);
            let fix = |v: &mut Vec<String>| {
                for m in v.iter_mut() {
                    *m = crate::stdin::rename_in_text(m, s);
                }
            };
            fix(&mut report.warnings);
            fix(&mut report.notes);
            for i in &mut report.inputs {
                if i.path == *s {
                    i.path = PathBuf::from(crate::stdin::NAME);
                }
            }
            Ok(report)
        }
        (Ok(mut report), None) => {
            report.notes.splice(0..0, stale_notes);
            Ok(report)
        }
        (Err(e), Some(s)) => Err(crate::stdin::rename_in_error(e, s)),
        (Err(e), None) => Err(e),
    }
}

fn run_with_scratch(
    cfg: &Config,
    plan: &OutputPlan,
    threads: usize,
    cx: &RunContext,
    scratch_dir: &ScratchDir,
    spool: Option<&Path>,
    t0: Instant,
) -> Result<RunReport> {
    if let Some(s) = spool {
        let got = crate::stdin::spool(&scratch_dir.dir, &cx.temps, &cx.cancel)?;
        debug_assert_eq!(got, s);
    }
    let inputs = open_inputs(cfg, plan, spool)?;
    let mut report = RunReport::new(cfg, &inputs, threads);
    for i in &inputs {
        report.warnings.extend(i.warnings().iter().cloned());
        report.notes.extend(i.notes().iter().cloned());
    }
    let total: u64 = inputs.iter().map(|i| i.count()).sum();
    let n = usize::try_from(total).map_err(|_| Error::Internal("too many points".into()))?;
    let scratch = Scratch::for_budget(&scratch_dir.dir, cfg.memory);

    let t = Instant::now();
    let ing = ingest(cfg, &inputs, n, &scratch, cx)?;
    report.stage("ingest", t);
    report.participating = ing.participating;
    let (lo, hi) = (ing.lo, ing.hi);
    report.origin = lo;

    let truth = ing.truth;
    let ran = run_engine(
        &cfg.params,
        &EngineRun {
            memory: cfg.memory,
            chunk_points: cfg.chunk_points,
            smooth_only: cfg.output.mode == Mode::Smooth,
        },
        Points {
            xyz: match ing.xyz {
                Some(copy) => Coords::Copied(Box::new(copy)),
                None => Coords::Mapped(&inputs),
            },
            state: ing.state,
            lo,
            hi,
            participating: ing.participating,
        },
        |diagonal| Source::floor_quantum(&inputs, lo, hi, diagonal),
        &scratch,
        cx,
    )?;
    let engine = ran.engine;
    let sum = ran.summary;
    report.grid_cells = ran.grid_cells;
    report.stage_seconds.push(("bin".into(), ran.bin_seconds));
    report.chunk_target = sum.chunk_target;
    report.chunks = sum.chunks;
    report.resolved = sum.resolved;
    report.passes = sum.passes;
    report.warnings.extend(sum.warnings);
    report
        .stage_seconds
        .push(("passes".into(), ran.pass_seconds));

    if let Some(tr) = &truth {
        report.truth = Some(Truth::score(
            tr.as_slice(),
            engine.state(),
            report.passes.len(),
        ));
    }

    // The map is drawn while the store holds the coordinates (one pass over it); its
    // rasters are charged to the budget and dropped before the outputs are written.
    let map = match &plan.map {
        Some(path) => {
            let t = Instant::now();
            let extent = [0, 1, 2].map(|a| hi[a] - lo[a]);
            let mut raster = crate::map::Raster::new(crate::map::Frame::new(extent), &scratch)?;
            raster.add_store(engine.store(), engine.state(), &cx.cancel)?;
            raster.add_ignored(total - report.participating);
            let summary = crate::map::Summary::of(&report, &plan.inputs, cfg.params.method.name());
            let format = crate::map::Format::of(path)
                .ok_or_else(|| Error::Internal("--map format was not planned".into()))?;
            let bytes = crate::map::render(&raster, &summary, format, path, &scratch)?;
            report.stage("map", t);
            Some((path, bytes))
        }
        None => None,
    };

    // Write the outputs, streaming the inputs again, each under a temporary name.
    let t = Instant::now();
    cx.progress.stage("writing", total);
    let by_id = if cfg.output.mode == Mode::Score {
        Some(engine.scores_by_id(&scratch)?)
    } else {
        None
    };
    let decisions = Decisions {
        state: engine.state(),
        score: by_id.as_ref().map_or(&[][..], |v| v.as_slice()),
        smoothed: engine.smoothed(),
        origin: lo,
    };
    let wcx = WriteCx {
        cancel: &cx.cancel,
        progress: cx.progress,
        temps: &cx.temps,
        allow_precision_loss: cfg.output.allow_precision_loss,
        las_scale: cfg.output.las_scale,
    };
    let mut staged: Vec<Staged> = Vec::with_capacity(plan.outputs.len() + 2);
    let mut base = 0usize;
    for (inp, out) in inputs.iter().zip(&plan.outputs) {
        let w = output::write(
            inp,
            base,
            out,
            cfg.output.mode,
            cfg.output.class,
            &decisions,
            &wcx,
        )?;
        report.outputs.push((out.clone(), w.points));
        report.notes.extend(w.notes);
        staged.push(w.staged);
        base += inp.count() as usize;
    }
    cx.progress.finish();
    report.stage("write", t);
    cx.progress.log(&format!(
        "wrote {} output(s) ({:.1} s)",
        staged.len(),
        t.elapsed().as_secs_f64()
    ));
    report.removed = engine
        .state()
        .iter()
        .filter(|s| s.removed_pass().is_some())
        .count() as u64;
    // A .vpc over the outputs of each .vpc input (with -o DIR), staged with them.
    for v in &plan.vpcs {
        if let Some(path) = &v.output {
            let outs = &report.outputs[v.first..v.first + v.vpc.tiles.len()];
            let json = v.vpc.over_outputs(outs)?;
            let mut text = serde_json::to_string_pretty(&json).expect("vpc serialises");
            text.push('\n');
            staged.push(stage_bytes(path, text.as_bytes(), &cx.temps)?);
        }
    }
    report.seconds = t0.elapsed().as_secs_f64();
    report.peak_rss_bytes = crate::report::peak_rss();
    let spool_bytes = spool
        .and_then(|s| std::fs::metadata(s).ok())
        .map_or(0, |m| m.len());
    report.scratch_peak_bytes = scratch.disk.peak() + spool_bytes;
    report.heap_arrays_bytes = scratch.heap_charged() as u64;
    if let Some(path) = &plan.report {
        let json = serde_json::to_string_pretty(&report).expect("report serialises");
        staged.push(stage_bytes(path, json.as_bytes(), &cx.temps)?);
    }
    if let Some(path) = &plan.plot {
        let svg = crate::report::plot_svg(path, &report)?;
        staged.push(stage_bytes(path, svg.as_bytes(), &cx.temps)?);
    }
    if let Some((path, bytes)) = &map {
        staged.push(stage_bytes(path, bytes, &cx.temps)?);
    }
    cx.cancel.check()?;
    if plan.to_stdout {
        // The one output goes to stdout; only the report, plot and map are renamed.
        let mut it = staged.into_iter();
        let out = it.next().expect("one output");
        let copied = std::fs::File::open(out.tmp()).and_then(|mut f| {
            let mut so = std::io::stdout().lock();
            std::io::copy(&mut f, &mut so).and_then(|_| so.flush())
        });
        copied.map_err(|e| Error::io("<stdout>", e))?;
        drop(out);
        pointsieve_io::staged::commit_all(it.collect())?;
    } else {
        // Every output of the run appears together, only after all of them succeeded.
        pointsieve_io::staged::commit_all(staged)?;
    }
    Ok(report)
}

/// A small file (report, plot, map, a shard step's file) staged beside its final path.
pub(crate) fn stage_bytes(path: &Path, bytes: &[u8], temps: &Temps) -> Result<Staged> {
    let (st, mut f) = Staged::create(path, temps)?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .map_err(|e| Error::io(path, e))?;
    Ok(st)
}
