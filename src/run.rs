//! A whole denoise: plan → open → ingest → bin → passes → truth → write → commit.
//!
//! ```text
//!  OutputPlan::make (every path checked, nothing read yet)
//!  inputs ──stream──▶ ingest: coordinates by global id, state, truth labels
//!                     ──▶ Store (binned by cell) ──▶ Engine::run (passes of the detector)
//!  outputs ◀──stream records again, staged under temporary names
//!  commit: every output, the report, the plot and the map renamed into place together
//! ```

use crate::config::{self, Config, Mode, Valid};
use crate::pipeline::{self, Coords, EngineRun, Ignore, Points, run_engine};
use crate::plan::{Kind, OutputPlan};
use crate::report::{RunReport, Truth};
use pointsieve_core::floor;
use pointsieve_core::ids::PointState;
use pointsieve_core::run::{Cancel, Progress};
use pointsieve_core::{Error, Result};
use pointsieve_engine::beam::Mixed;
use pointsieve_engine::scratch::{Scratch, ScratchVec};
use pointsieve_io::output::{self, Decisions};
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

/// Runs a whole denoise as configured (and validated: [`Config::validate`]).
pub fn run(cfg: &Valid, cx: &RunContext) -> Result<RunReport> {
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
            let dir = parent.join(pointsieve_io::names::scratch_name(nth));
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
    /// Each point's station ([`crate::scanner`]), when some input has one.
    station_of: Option<(ScratchVec<u16>, crate::scanner::Stations)>,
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
        pipeline::check_crs(&inputs)?;
    }
    // Headers are known now: refuse what the outputs cannot hold before any work.
    for (i, out) in inputs.iter().zip(&plan.outputs) {
        output::check_output(i, out, cfg.output.mode, config::setting_flag)?;
    }
    let converted = |(i, out): (&Source, &PathBuf)| {
        matches!(i, Source::Ply { .. } | Source::E57(_))
            && matches!(Kind::of(out), Some(Kind::Las | Kind::Laz | Kind::Copc))
    };
    if cfg.output.las_scale.is_some() && !inputs.iter().zip(&plan.outputs).any(converted) {
        return Err(Error::Config(
            "--las-scale applies to PLY and E57 inputs written as LAS, LAZ or COPC; LAS and LAZ \
             inputs keep their own scale (their records are copied as they are)"
                .into(),
        ));
    }
    if cfg.output.mode == Mode::Classify && cfg.output.class > 31 {
        for (i, out) in inputs.iter().zip(&plan.outputs) {
            let fmt = match i {
                Source::Las(l) => l.header.format.0,
                Source::Ply { .. } | Source::E57(_) => 0,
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
    let stations = crate::scanner::Stations::of(cfg, inputs)?;
    let mut station_of = match &stations {
        Some(_) => Some(scratch.alloc::<u16>(n, "station.bin")?),
        None => None,
    };
    let mut so = station_of.as_mut().map(|s| s.as_mut_slice());
    cx.progress.stage("reading", total);
    let st = state.as_mut_slice();
    let mut copy = xyz
        .as_mut()
        .map(|[x, y, z]| [x.as_mut_slice(), y.as_mut_slice(), z.as_mut_slice()]);
    let mut tr = truth.as_mut().map(|t| t.as_mut_slice());
    let bounds = pipeline::scan(inputs, Ignore::of(cfg), cx, |r| {
        let g = r.id;
        if let Some([xs, ys, zs]) = copy.as_mut() {
            xs[g] = r.p[0];
            ys[g] = r.p[1];
            zs[g] = r.p[2];
        }
        if let Some(t) = tr.as_mut() {
            t[g] = cfg.truth_classes.contains(&r.class) as u8;
        }
        if r.ignored {
            st[g] = PointState::IGNORED;
        }
        if let (Some(so), Some(s)) = (so.as_mut(), &stations) {
            so[g] = s.station(g, r.scan);
        }
    })?;
    cx.progress.finish();
    let all = pipeline::total(&bounds);
    let participating = all.points;
    cx.progress.log(&format!(
        "read {total} points from {} input(s), {participating} taking part",
        inputs.len()
    ));
    let (lo, hi) = all.corners();
    Ok(Ingested {
        xyz,
        state,
        truth,
        station_of: station_of.map(|s| (s, stations.expect("stations"))),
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
    let mut report = start_report(cfg, &inputs, threads, spool);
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
    let xyz = match ing.xyz {
        Some(copy) => Coords::Copied(Box::new(copy)),
        None => Coords::Mapped(&inputs),
    };
    let mut state = ing.state;
    let mut mixed = None;
    if let Some((station_of, stations)) = ing.station_of {
        let t = Instant::now();
        let (mp, ids) = crate::scanner::run(
            &stations,
            &station_of,
            &mut state,
            &xyz,
            &inputs,
            cfg.memory,
            &scratch,
        )?;
        cx.progress.log(&format!(
            "mixed pixels: {} of {} judged from {} station(s) removed",
            mp.removed,
            mp.judged,
            mp.stations.len()
        ));
        report.mixed_pixels = Some(mp);
        mixed = Some(ids);
        report.stage("mixed-pixels", t);
    }
    let ran = run_engine(
        &cfg.params,
        &EngineRun::of(cfg),
        Points {
            xyz,
            state,
            lo,
            hi,
            participating: ing.participating,
        },
        |diagonal| {
            floor::quantum(lo, hi, diagonal, |max_abs| {
                Source::coarsest_step(&inputs, max_abs)
            })
        },
        &scratch,
        cx,
    )?;
    let engine = record_engine(&mut report, ran);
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
            let bytes = draw_map(
                cfg,
                plan,
                &report,
                (&engine, mixed.as_ref()),
                (lo, hi),
                total,
                path,
                &scratch,
                cx,
            )?;
            report.stage("map", t);
            Some((path, bytes))
        }
        None => None,
    };

    let mut staged = write_all(
        cfg,
        plan,
        &inputs,
        &engine,
        lo,
        total,
        &scratch,
        &mut report,
        cx,
    )?;
    report.removed = engine
        .state()
        .iter()
        .filter(|s| s.removed_pass().is_some())
        .count() as u64;
    stage_vpcs(plan, &report.outputs, &mut staged, cx)?;
    record_costs(&mut report, &scratch, spool, t0);
    stage_report(plan, &report, map, &mut staged, cx)?;
    commit(staged, plan.to_stdout, cx)?;
    Ok(report)
}

/// The run's time, memory and scratch as the report gives them (the stdin spool counts
/// as scratch).
fn record_costs(report: &mut RunReport, scratch: &Scratch, spool: Option<&Path>, t0: Instant) {
    report.seconds = t0.elapsed().as_secs_f64();
    report.peak_rss_bytes = crate::report::peak_rss();
    let spool_bytes = spool
        .and_then(|s| std::fs::metadata(s).ok())
        .map_or(0, |m| m.len());
    report.scratch_peak_bytes = scratch.disk.peak() + spool_bytes;
    report.heap_arrays_bytes = scratch.heap_charged() as u64;
}

/// The report as the inputs are opened: what they are, their warnings and notes. It names
/// what the user gave: `<stdin>`, not its spool file.
fn start_report(
    cfg: &Config,
    inputs: &[Source],
    threads: usize,
    spool: Option<&Path>,
) -> RunReport {
    let mut report = RunReport::new(cfg, inputs, threads);
    for i in report
        .inputs
        .iter_mut()
        .filter(|i| Some(i.path.as_path()) == spool)
    {
        i.path = PathBuf::from(crate::stdin::NAME);
    }
    for i in inputs {
        report.warnings.extend(i.warnings().iter().cloned());
        report.notes.extend(i.notes().iter().cloned());
    }
    report
}

/// What the engine's run adds to the report (the grid, chunks, passes and their seconds);
/// gives back the engine.
fn record_engine(report: &mut RunReport, ran: pipeline::Ran) -> pointsieve_engine::Engine {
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
    ran.engine
}

/// Writes the outputs, streaming the inputs again, each under a temporary name; returns
/// the staged files (renamed into place by `commit`).
#[allow(clippy::too_many_arguments)]
fn write_all(
    cfg: &Config,
    plan: &OutputPlan,
    inputs: &[Source],
    engine: &pointsieve_engine::Engine,
    origin: [f64; 3],
    total: u64,
    scratch: &Scratch,
    report: &mut RunReport,
    cx: &RunContext,
) -> Result<Vec<Staged>> {
    let t = Instant::now();
    cx.progress.stage("writing", total);
    let by_id = if cfg.output.mode == Mode::Score {
        Some(engine.scores_by_id(scratch)?)
    } else {
        None
    };
    let decisions = Decisions {
        state: engine.state(),
        score: by_id.as_ref().map_or(&[][..], |v| v.as_slice()),
        smoothed: engine.smoothed(),
        origin,
    };
    let w = pipeline::write_outputs(&cfg.output, inputs, &plan.outputs, None, &decisions, cx)?;
    // `-o -` is staged in the temporary folder: the report names it `-`.
    report
        .outputs
        .extend(w.outputs.into_iter().map(|(out, n)| match plan.to_stdout {
            true => (PathBuf::from(crate::stdin::DASH), n),
            false => (out, n),
        }));
    report.notes.extend(w.notes);
    cx.progress.finish();
    report.stage("write", t);
    cx.progress.log(&format!(
        "wrote {} output(s) ({:.1} s)",
        w.staged.len(),
        t.elapsed().as_secs_f64()
    ));
    Ok(w.staged)
}

/// Stages a `.vpc` over the outputs of each `.vpc` input (with `-o DIR`), from every
/// output and its points written (a sharded run's `write` calls it too).
pub(crate) fn stage_vpcs(
    plan: &OutputPlan,
    outputs: &[(PathBuf, u64)],
    staged: &mut Vec<Staged>,
    cx: &RunContext,
) -> Result<()> {
    for v in &plan.vpcs {
        if let Some(path) = &v.output {
            let outs = &outputs[v.first..v.first + v.vpc.tiles.len()];
            let json = v.vpc.over_outputs(outs)?;
            let mut text = serde_json::to_string_pretty(&json).expect("vpc serialises");
            text.push('\n');
            staged.push(stage_bytes(path, text.as_bytes(), &cx.temps)?);
        }
    }
    Ok(())
}

/// Stages the report, the plot and the map (drawn before), when asked for.
fn stage_report(
    plan: &OutputPlan,
    report: &RunReport,
    map: Option<(&PathBuf, Vec<u8>)>,
    staged: &mut Vec<Staged>,
    cx: &RunContext,
) -> Result<()> {
    if let Some(path) = &plan.report {
        let json = serde_json::to_string_pretty(report).expect("report serialises");
        staged.push(stage_bytes(path, json.as_bytes(), &cx.temps)?);
    }
    if let Some(path) = &plan.plot {
        let svg = crate::report::plot_svg(path, report)?;
        staged.push(stage_bytes(path, svg.as_bytes(), &cx.temps)?);
    }
    if let Some((path, bytes)) = &map {
        staged.push(stage_bytes(path, bytes, &cx.temps)?);
    }
    Ok(())
}

/// Draws the `--map` of a run from the store and the decisions (the rasters are charged
/// to the budget and dropped before the outputs are written).
#[allow(clippy::too_many_arguments)]
fn draw_map(
    cfg: &Config,
    plan: &OutputPlan,
    report: &RunReport,
    (engine, mixed): (&pointsieve_engine::Engine, Option<&Mixed>),
    (lo, hi): ([f64; 3], [f64; 3]),
    total: u64,
    path: &Path,
    scratch: &Scratch,
    cx: &RunContext,
) -> Result<Vec<u8>> {
    let frame = crate::map::Frame::new(pipeline::extent(lo, hi));
    let mut raster = crate::map::Raster::new(frame, scratch)?;
    raster.add_store(engine.store(), engine.state(), mixed, &cx.cancel)?;
    raster.add_ignored(total - report.participating);
    let summary = crate::map::Summary::of(report, &plan.inputs, cfg.params.method.name());
    let format = crate::map::Format::of(path)
        .ok_or_else(|| Error::Internal("--map format was not planned".into()))?;
    crate::map::render(&raster, &summary, format, path, scratch)
}

/// Commits every staged file of a run together, only after all of them were written;
/// with `-o -` the first (the one output) is copied to standard output instead.
fn commit(staged: Vec<Staged>, to_stdout: bool, cx: &RunContext) -> Result<()> {
    cx.cancel.check()?;
    if to_stdout {
        // The one output goes to stdout; only the report, plot and map are renamed.
        let mut it = staged.into_iter();
        let out = it.next().expect("one output");
        let copied = std::fs::File::open(out.tmp()).and_then(|mut f| {
            let mut so = std::io::stdout().lock();
            std::io::copy(&mut f, &mut so).and_then(|_| so.flush())
        });
        copied.map_err(|e| Error::io("<stdout>", e))?;
        drop(out);
        pointsieve_io::staged::commit_all(it.collect())
    } else {
        pointsieve_io::staged::commit_all(staged)
    }
}

/// A small file (report, plot, map, a shard step's file) staged beside its final path.
pub(crate) fn stage_bytes(path: &Path, bytes: &[u8], temps: &Temps) -> Result<Staged> {
    let (st, mut f) = Staged::create(path, temps)?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .map_err(|e| Error::io(path, e))?;
    Ok(st)
}
