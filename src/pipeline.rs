//! The one pipeline every denoise goes through: the file run (`run`), the in-memory run
//! (`memory`) and the steps of a sharded run (`shard`) call these functions, so the same
//! points get the same decisions whichever front end read them.
//!
//! ```text
//!  scan: every record in id order ── coordinates checked (unusable), ignore rule,
//!        bounds of the participating points (Bounds: the origin, the diagonal)
//!  grid: the one grid policy (about 32 points a cell, at most 2^24 cells)
//!  bin:  Store::build, coordinates about the origin
//!  engine: Engine::new + passes (run_engine; a shard step runs one pass itself)
//!  write: output::write per input, staged (write_outputs)
//! ```

use crate::config::{self, Config, Output, Params};
use crate::run::RunContext;
use pointsieve_core::ids::PointState;
use pointsieve_core::{Error, Result};
use pointsieve_engine::scratch::{Scratch, ScratchVec};
use pointsieve_engine::store::Grid;
use pointsieve_engine::{Engine, EngineOptions, Store};
use pointsieve_io::output::{self, Decisions, WriteCx};
use pointsieve_io::{Source, Staged};
use std::path::PathBuf;
use std::time::Instant;

/// Why a point's coordinates cannot take part, if they cannot: squared distances of
/// coordinates beyond 1e150 overflow f64.
pub(crate) fn unusable(p: [f64; 3]) -> Option<String> {
    p.iter()
        .any(|v| !v.is_finite() || v.abs() > 1e150)
        .then(|| format!("coordinate {p:?} is not finite or beyond 1e150"))
}

/// Refuses inputs whose CRSs differ (inputs without one are not compared): merging
/// them would put points from different places into one cloud.
pub(crate) fn check_crs(inputs: &[Source]) -> Result<()> {
    match pointsieve_io::crs::mismatch(inputs) {
        None => Ok(()),
        Some(m) => Err(Error::Config(format!(
            "{} is {}, {} is {}: inputs must share a CRS to be one cloud \
             (reproject first, or --allow-mixed-crs to merge anyway)",
            m.first.display(),
            m.first_crs,
            m.other.display(),
            m.other_crs
        ))),
    }
}

/// Which points take no part: neither judged nor anyone's neighbour.
#[derive(Clone, Copy)]
pub(crate) struct Ignore<'a> {
    /// Classes that take no part (`--ignore-class`).
    pub(crate) classes: &'a [u8],
    /// Withheld points take part.
    pub(crate) include_withheld: bool,
}

impl Ignore<'_> {
    /// The rule of a configuration.
    pub(crate) fn of(cfg: &Config) -> Ignore<'_> {
        Ignore {
            classes: &cfg.ignore_classes,
            include_withheld: cfg.include_withheld,
        }
    }

    /// True if the record `rec` of `inp`, of class `class`, takes no part.
    fn skips(&self, inp: &Source, rec: &[u8], class: u8) -> bool {
        self.classes.contains(&class) || (!self.include_withheld && inp.withheld(rec))
    }
}

/// Bounds of the participating points and how many there are.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Bounds {
    /// Minimum corner (infinite while empty).
    pub(crate) lo: [f64; 3],
    /// Maximum corner (minus infinite while empty).
    pub(crate) hi: [f64; 3],
    /// Points added.
    pub(crate) points: u64,
}

impl Bounds {
    /// No point yet.
    pub(crate) const EMPTY: Bounds = Bounds {
        lo: [f64::INFINITY; 3],
        hi: [f64::NEG_INFINITY; 3],
        points: 0,
    };

    /// Adds a point.
    #[inline]
    pub(crate) fn add(&mut self, p: [f64; 3]) {
        self.points += 1;
        for a in 0..3 {
            self.lo[a] = self.lo[a].min(p[a]);
            self.hi[a] = self.hi[a].max(p[a]);
        }
    }

    /// Adds the points of `other`.
    pub(crate) fn merge(&mut self, other: &Bounds) {
        self.points += other.points;
        for a in 0..3 {
            self.lo[a] = self.lo[a].min(other.lo[a]);
            self.hi[a] = self.hi[a].max(other.hi[a]);
        }
    }

    /// The bounds of `points`.
    pub(crate) fn of(points: &[[f64; 3]]) -> Bounds {
        let mut b = Bounds::EMPTY;
        points.iter().for_each(|&p| b.add(p));
        b
    }

    /// The corners, both 0 when there is no point (an empty cloud has its origin at 0).
    pub(crate) fn corners(&self) -> ([f64; 3], [f64; 3]) {
        if self.points == 0 {
            ([0.0; 3], [0.0; 3])
        } else {
            (self.lo, self.hi)
        }
    }
}

/// Edge lengths of the box `lo`..`hi`.
pub(crate) fn extent(lo: [f64; 3], hi: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|a| hi[a] - lo[a])
}

/// Length of the diagonal of a box of edges `extent`: the unit of the exact merges and
/// of the threshold floor.
pub(crate) fn diagonal(extent: [f64; 3]) -> f64 {
    (extent[0] * extent[0] + extent[1] * extent[1] + extent[2] * extent[2]).sqrt()
}

/// One record as [`scan`] hands it on.
pub(crate) struct Record {
    /// Global id.
    pub(crate) id: usize,
    /// Absolute coordinates (checked usable).
    pub(crate) p: [f64; 3],
    /// Class.
    pub(crate) class: u8,
    /// Takes no part ([`Ignore`]).
    pub(crate) ignored: bool,
    /// The E57 scan it belongs to (its index in its file).
    pub(crate) scan: Option<u16>,
}

/// Streams every record of `inputs` in global id order: refuses unusable coordinates
/// (naming the file and the record), applies the ignore rule and hands each record to
/// `visit`. Returns the bounds of each input's participating points. Progress counts
/// records in the caller's stage.
pub(crate) fn scan(
    inputs: &[Source],
    ignore: Ignore,
    cx: &RunContext,
    mut visit: impl FnMut(&Record),
) -> Result<Vec<Bounds>> {
    let mut base = 0usize;
    let mut bounds = Vec::with_capacity(inputs.len());
    for inp in inputs {
        let rl = inp.record_len();
        let mut b = Bounds::EMPTY;
        inp.for_each_block(|first, block| {
            cx.cancel.check()?;
            cx.progress.inc((block.len() / rl) as u64);
            for (r, rec) in block.chunks_exact(rl).enumerate() {
                let at = first as usize + r;
                let p = inp.xyz(rec);
                if let Some(msg) = unusable(p) {
                    return Err(Error::bad(
                        inp.path(),
                        format!("record {at}: {msg} (check the scale and offset)"),
                    ));
                }
                let class = inp.class(rec);
                let ignored = ignore.skips(inp, rec, class);
                if !ignored {
                    b.add(p);
                }
                visit(&Record {
                    id: base + at,
                    p,
                    class,
                    ignored,
                    scan: inp.scan_index(rec),
                });
            }
            Ok(())
        })?;
        bounds.push(b);
        base += inp.count() as usize;
    }
    Ok(bounds)
}

/// The bounds of every input together.
pub(crate) fn total(bounds: &[Bounds]) -> Bounds {
    let mut all = Bounds::EMPTY;
    bounds.iter().for_each(|b| all.merge(b));
    all
}

/// The one grid policy: about 32 points a cell at any size, over the box `lo`..`hi`.
/// The grid's offsets (8 bytes a cell) and the bin's cell ranks are scratch arrays,
/// not heap, so the grid is not held to a share of the budget (1M cells at 64 MiB left
/// 283 points a cell at 300M points, and every exact search scanned thousands of
/// candidates). 2^24 cells (128 MiB of offsets) serve 500M points.
pub(crate) fn grid(lo: [f64; 3], hi: [f64; 3], points: u64) -> Grid {
    let cells = (points as usize / 32).clamp(1, 1 << 24);
    Grid::over(lo, hi, cells)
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
    /// Rows of an in-memory array (the Python module's `denoise`, a shard's loaded
    /// points).
    Rows(&'a [[f64; 3]]),
}

/// Bins the points with state `state` into `grid`, coordinates taken about `origin`.
pub(crate) fn bin(
    grid: Grid,
    xyz: &Coords,
    origin: [f64; 3],
    state: &[PointState],
    scratch: &Scratch,
) -> Result<Store> {
    let n = state.len();
    let rel = |p: [f64; 3]| [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]];
    match xyz {
        Coords::Copied(copy) => {
            let [ax, ay, az] = &**copy;
            let (xs, ys, zs) = (ax.as_slice(), ay.as_slice(), az.as_slice());
            Store::build(grid, n, |g| rel([xs[g], ys[g], zs[g]]), state, scratch)
        }
        Coords::Rows(rows) => Store::build(grid, n, |g| rel(rows[g]), state, scratch),
        Coords::Mapped(inputs) => {
            let files = MappedFiles::of(inputs)?;
            if files.points() != n {
                return Err(Error::Internal(
                    "mapped inputs do not hold every point".into(),
                ));
            }
            Store::build(grid, n, |g| rel(files.xyz(g)), state, scratch)
        }
    }
}

/// The records of mapped inputs by point id: each input's first id, its records, its
/// record length.
pub(crate) struct MappedFiles<'a>(Vec<(usize, &'a [u8], usize, &'a Source)>);

impl<'a> MappedFiles<'a> {
    /// The mapped records of `inputs` (an internal error if one is not mapped).
    pub(crate) fn of(inputs: &'a [Source]) -> Result<MappedFiles<'a>> {
        let mut base = 0usize;
        let files = inputs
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
        Ok(MappedFiles(files))
    }

    /// How many points the inputs hold.
    pub(crate) fn points(&self) -> usize {
        self.0.last().map_or(0, |f| f.0 + f.3.count() as usize)
    }

    /// Point `g`'s absolute coordinates.
    #[inline]
    pub(crate) fn xyz(&self, g: usize) -> [f64; 3] {
        let (first, recs, rl, inp) = self.0[self.0.partition_point(|f| f.0 <= g) - 1];
        let r = (g - first) * rl;
        inp.xyz(&recs[r..r + rl])
    }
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

impl EngineRun {
    /// How a configured run drives the engine.
    pub(crate) fn of(cfg: &Config) -> EngineRun {
        EngineRun {
            memory: cfg.memory,
            chunk_points: cfg.chunk_points,
            smooth_only: cfg.output.mode == crate::config::Mode::Smooth,
        }
    }

    /// The engine's options for a cloud of this threshold-floor `quantum` and diagonal.
    pub(crate) fn options(&self, quantum: f64, diagonal: f64) -> EngineOptions {
        EngineOptions {
            memory: self.memory,
            chunk_points: self.chunk_points,
            quantum,
            diagonal,
            smooth_only: self.smooth_only,
        }
    }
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

/// Bins the points into the store (f64 about the minimum corner) and runs the passes.
/// `quantum` gives the threshold floor's quantum from the bounding-box diagonal.
pub(crate) fn run_engine(
    params: &Params,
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
    let extent = extent(lo, hi);
    let store = bin(
        grid([0.0; 3], extent, participating),
        &xyz,
        lo,
        state.as_slice(),
        scratch,
    )?;
    drop(xyz);
    let grid_cells = store.grid.cells();
    let bin_seconds = t.elapsed().as_secs_f64();
    cx.progress.log(&format!(
        "binned {participating} points into {grid_cells} grid cells ({bin_seconds:.1} s)"
    ));

    let diagonal = diagonal(extent);
    let opts = how.options(quantum(diagonal), diagonal);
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

/// What [`write_outputs`] wrote.
pub(crate) struct WrittenAll {
    /// Each output written and its points, in input order.
    pub(crate) outputs: Vec<(PathBuf, u64)>,
    /// The writers' notes.
    pub(crate) notes: Vec<String>,
    /// The finished temporary files, to commit.
    pub(crate) staged: Vec<Staged>,
}

/// Writes the output of each input (only input `only`'s when given) from the decisions,
/// each under a temporary name beside its final path; nothing is committed.
pub(crate) fn write_outputs(
    out: &Output,
    inputs: &[Source],
    outputs: &[PathBuf],
    only: Option<usize>,
    decisions: &Decisions,
    cx: &RunContext,
) -> Result<WrittenAll> {
    let wcx = WriteCx {
        cancel: &cx.cancel,
        progress: cx.progress,
        temps: &cx.temps,
        allow_precision_loss: out.allow_precision_loss,
        las_scale: out.las_scale,
        spell: config::setting_flag,
    };
    let mut all = WrittenAll {
        outputs: Vec::with_capacity(outputs.len()),
        notes: Vec::new(),
        staged: Vec::with_capacity(outputs.len() + 2),
    };
    let mut base = 0usize;
    for (j, (inp, path)) in inputs.iter().zip(outputs).enumerate() {
        if only.is_none_or(|want| want == j) {
            let w = output::write(inp, base, path, out.mode, out.class, decisions, &wcx)?;
            all.outputs.push((path.clone(), w.points));
            all.notes.extend(w.notes);
            all.staged.push(w.staged);
        }
        base += inp.count() as usize;
    }
    Ok(all)
}
