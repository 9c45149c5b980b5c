//! `plan`: the first step of a sharded run. Checks the configuration and the outputs as
//! `denoise` does, reads the inputs twice (the global origin, coarse cell counts), cuts the
//! cloud into shards and writes `plan.json` and the states before the first pass.

use super::*;

/// What [`plan`] found.
#[derive(Debug, Clone)]
pub struct PlanSummary {
    /// The plan written.
    pub plan: ShardPlan,
    /// Seconds.
    pub seconds: f64,
}

/// How `plan` sizes the shards.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ShardSize {
    /// About this many core points a shard (`None`: [`default_shard_points`]).
    Points(Option<u64>),
    /// This many shards of about equal points (fewer only if the cloud has fewer
    /// occupied cells of the plan's grid).
    Count(u64),
}

/// Default core points per shard for a memory budget: a shard holds its loaded points
/// (core and a halo about as large) in the engine, about 250 bytes a point in all.
pub fn default_shard_points(memory: u64) -> u64 {
    (memory / 500).max(10_000)
}

/// `pointsieve plan`: checks the configuration and the outputs as `denoise` does (exit 2
/// before reading any point), reads the inputs twice (bounds, then cell counts and the
/// ignored points), cuts the cloud into shards and writes `SHARED/plan.json` and
/// `SHARED/state-0.bin`.
///
/// With `resume`, a folder that already holds a plan keeps it when it is the plan of
/// this very command (the same arguments, inputs and outputs at the same absolute paths,
/// the inputs unchanged since): nothing is read again. Any difference is refused (exit
/// 2) with a message naming it, as is a plan of another run without `resume`.
pub fn plan(
    cfg: &Config,
    shared: &Path,
    size: ShardSize,
    args: Vec<String>,
    resume: bool,
    cx: &RunContext,
) -> Result<PlanSummary> {
    let t0 = Instant::now();
    let op = OutputPlan::make(cfg)?;
    check_supported(cfg, &op)?;
    if !shared.is_dir() {
        return Err(Error::Config(format!(
            "--shared {}: not a folder (create it first; every worker must see it)",
            shared.display()
        )));
    }
    writable(shared)?;
    let cwd = std::env::current_dir().map_err(|e| Error::io(".", e))?;
    let (target, asked) = shard_target(size, cfg.memory)?;
    let abs_inputs: Vec<PathBuf> = op.inputs.iter().map(|i| cwd.join(&i.path)).collect();
    let abs_outputs: Vec<PathBuf> = op.outputs.iter().map(|o| cwd.join(o)).collect();
    let pj = shared.join("plan.json");
    if !pj.exists() {
        // Files without their plan (another run's, its plan removed): the first step
        // would trip over them; refused now, before the inputs are read.
        if let Some(p) = first_entry(shared)? {
            return Err(Error::bad(
                p,
                "stale or foreign (the --shared folder has no plan.json): remove it, or use an empty --shared folder",
            ));
        }
    }
    if resume && pj.exists() {
        let old = read_plan_file(&pj)?;
        if let Some(what) = differs(&old, &args, &abs_inputs, &abs_outputs, (target, asked)) {
            return Err(Error::bad(
                &pj,
                format!(
                    "holds the plan of another command ({what}): give the command of that run to resume it, or use an empty --shared folder"
                ),
            ));
        }
        // The same command: its inputs must still be the files the plan read.
        return Ok(PlanSummary {
            plan: load(shared)?,
            seconds: t0.elapsed().as_secs_f64(),
        });
    }
    let inputs = crate::run::open_inputs(cfg, &op, None)?;
    let sc = scan_inputs(cfg, &inputs, &abs_inputs, cx)?;
    let cut = cut_cloud(cfg, &inputs, &sc, (target, asked), cx)?;
    let run_id = run_id_of(&args, &sc.ids, &abs_outputs, cut.target, asked);
    let (lo, hi) = sc.corners;
    let plan = ShardPlan {
        format: FORMAT,
        run: format!("{run_id:016x}"),
        args,
        cwd,
        inputs: sc.ids,
        outputs: abs_outputs,
        points: sc.state.len() as u64,
        participating: sc.participating,
        origin_bits: lo.map(f64::to_bits),
        hi_bits: hi.map(f64::to_bits),
        origin: lo,
        diagonal_bits: cut.diagonal.to_bits(),
        quantum_bits: cut.quantum.to_bits(),
        cell_bits: cut.grid.cell.to_bits(),
        dims: cut.grid.dims,
        halo: cut.halo,
        shard_points: cut.target,
        shards_asked: asked,
        shards: cut.shards,
        passes: max_passes(cfg)?,
        reports: super::write::reports(cfg, &op),
    };
    commit_plan(shared, &plan, &sc.state, &cx.temps)?;
    Ok(PlanSummary {
        plan,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// The core points a shard aims at and the shard count asked for (0: cut by points;
/// a target of 0: known only after the first read, by count).
pub(super) fn shard_target(size: ShardSize, memory: u64) -> Result<(u64, u64)> {
    Ok(match size {
        ShardSize::Points(p) => (p.unwrap_or_else(|| default_shard_points(memory)).max(1), 0),
        ShardSize::Count(0) => {
            return Err(Error::Config("--shards 0: give at least 1 shard".into()));
        }
        ShardSize::Count(n) => (0, n),
    })
}

/// What the plan's first read found.
pub(super) struct Scanned {
    /// The inputs' identities, with their counts and bounds about the origin.
    ids: Vec<PlanInput>,
    /// The state of every point before pass 1 (ignored points marked).
    state: Vec<PointState>,
    /// Points that take part.
    participating: u64,
    /// The participating points' corners (the origin is the first).
    corners: ([f64; 3], [f64; 3]),
}

/// Read 1: the inputs' identities and the bounds of the participating points (the
/// origin), as ingest finds them.
pub(super) fn scan_inputs(
    cfg: &Config,
    inputs: &[Source],
    abs_inputs: &[PathBuf],
    cx: &RunContext,
) -> Result<Scanned> {
    let mut ids = Vec::new();
    for (abs, s) in abs_inputs.iter().zip(inputs) {
        let mut id = identity(abs)?;
        id.count = s.count();
        ids.push(id);
    }
    let n: u64 = inputs.iter().map(|i| i.count()).sum();
    let mut state = vec![PointState::ALIVE; n as usize];
    let ignore = pipeline::Ignore::of(cfg);
    cx.progress.stage("reading", n);
    let bounds = pipeline::scan(inputs, ignore, cx, |r| {
        if r.ignored {
            state[r.id] = PointState::IGNORED;
        }
    })?;
    cx.progress.finish();
    let all = pipeline::total(&bounds);
    let (lo, hi) = all.corners();
    // About the origin, by the subtraction the steps make (rounding is monotone, so
    // every point's coordinates lie within these bounds).
    for (id, b) in ids.iter_mut().zip(&bounds) {
        id.lo_bits = [0, 1, 2].map(|a| (b.lo[a] - lo[a]).to_bits());
        id.hi_bits = [0, 1, 2].map(|a| (b.hi[a] - lo[a]).to_bits());
    }
    Ok(Scanned {
        ids,
        state,
        participating: all.points,
        corners: (lo, hi),
    })
}

/// How the plan cuts the cloud.
pub(super) struct Cut {
    diagonal: f64,
    quantum: f64,
    grid: Grid,
    /// Target core points a shard.
    target: u64,
    shards: Vec<PlanShard>,
    /// The first halo of a shard without its own.
    halo: f64,
}

/// Read 2: points per coarse cell, and the shards cut from them with their first halos.
pub(super) fn cut_cloud(
    cfg: &Config,
    inputs: &[Source],
    sc: &Scanned,
    (target, asked): (u64, u64),
    cx: &RunContext,
) -> Result<Cut> {
    let (lo, hi) = sc.corners;
    let participating = sc.participating;
    let extent = pipeline::extent(lo, hi);
    let diagonal = pipeline::diagonal(extent);
    let quantum = floor::quantum(lo, hi, diagonal, |max_abs| {
        Source::coarsest_step(inputs, max_abs)
    });
    // About 32 coarse cells a shard: enough to cut shards of about the target size; a
    // given count is cut at finer cells (few large shards must come out even).
    let (target, cells) = if asked > 0 {
        let cells = (32 * asked).clamp(1 << 15, 1 << 21) as usize;
        (participating.div_ceil(asked).max(1), cells)
    } else {
        let cells = (participating / (target / 32).max(1)).clamp(1, 1 << 21) as usize;
        (target, cells)
    };
    let grid = Grid::new(extent, cells);
    let mut counts = vec![0u64; grid.cells()];
    cx.progress.stage("counting", sc.state.len() as u64);
    pipeline::scan(inputs, pipeline::Ignore::of(cfg), cx, |r| {
        if !r.ignored {
            let p = r.p;
            counts[grid.cell_of([p[0] - lo[0], p[1] - lo[1], p[2] - lo[2]])] += 1;
        }
    })?;
    cx.progress.finish();
    let mut shards = if asked > 0 {
        cut_into(&grid, &counts, asked)
    } else {
        cut(&grid, &counts, target)
    };
    // The shift method's values reach steps + 2 lists away (smoothing, normals).
    let reach = match &cfg.params.method {
        Method::Shift(p) => (p.steps() + 2) as f64,
        _ => 1.0,
    };
    // A radius count reads exactly the points within r: that is the whole halo (a
    // little more, as the certificate is strict), whatever the shard's density.
    if let Method::Radius(p) = &cfg.params.method {
        return Ok(Cut {
            diagonal,
            quantum,
            grid,
            target,
            shards,
            halo: p.radius * 1.01 + 1e-9 * diagonal,
        });
    }
    let halo = first_halo(&grid, &counts) * reach;
    if asked > 0 {
        // Few large shards of fine cells: a halo each that their points' k nearest
        // seldom exceed (see `halo`).
        let k = cfg.params.method.k().unwrap_or(1);
        let halos = halo::first_halos(&grid, &counts, &shards, k, reach, halo);
        for (sh, h) in shards.iter_mut().zip(halos) {
            sh.halo = h;
        }
    }
    Ok(Cut {
        diagonal,
        quantum,
        grid,
        target,
        shards,
        halo,
    })
}

/// The run id: a hash of the arguments, the inputs' identities, the outputs as
/// resolved here (the same relative `-o` from another folder is another run: it writes
/// elsewhere) and the shard size.
pub(super) fn run_id_of(
    args: &[String],
    ids: &[PlanInput],
    abs_outputs: &[PathBuf],
    target: u64,
    asked: u64,
) -> u64 {
    let mut id_text = format!("{FORMAT}\0{}\0", args.join("\0"));
    for i in ids {
        id_text += &format!(
            "{}\0{}\0{}\0{}\0",
            i.path.display(),
            i.size,
            i.mtime_ns,
            i.head_hash
        );
    }
    for o in abs_outputs {
        id_text += &format!("{}\0", o.display());
    }
    id_text += &format!("{target}");
    if asked > 0 {
        id_text += &format!("\0shards={asked}");
    }
    fnv(id_text.as_bytes(), FNV0)
}

/// Writes the plan's files (the states before pass 1, pass 1's alive count, then
/// `plan.json`), refusing a folder that holds another run: its files would be mixed in.
pub(super) fn commit_plan(
    shared: &Path,
    plan: &ShardPlan,
    state: &[PointState],
    temps: &Temps,
) -> Result<()> {
    let pj = shared.join("plan.json");
    if pj.exists() {
        let old = read_plan_file(&pj)?;
        if old.run != plan.run {
            return Err(Error::bad(
                &pj,
                format!(
                    "holds another run ({}, this one is {}): use an empty --shared folder",
                    old.run, plan.run
                ),
            ));
        }
    }
    check_folder(shared, plan)?;
    let bytes: Vec<u8> = state.iter().map(|s| s.byte()).collect();
    write_bin(&shared.join("state-0.bin"), plan, 0, 0, &bytes, temps)?;
    known_alive(shared, plan, 1, plan.participating, temps)?;
    let mut text = serde_json::to_string_pretty(plan).expect("plan serialises");
    text.push('\n');
    write_file(&pj, text.as_bytes(), temps)
}

/// The first file (or empty folder) under `dir` that is not a temporary file, depth first.
pub(super) fn first_entry(dir: &Path) -> Result<Option<PathBuf>> {
    let entries: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .flatten()
        .filter(|e| !is_temp(&e.file_name().to_string_lossy()))
        .collect();
    let Some(e) = entries.into_iter().min_by_key(|e| e.file_name()) else {
        return Ok(None);
    };
    let p = e.path();
    if e.file_type().is_ok_and(|t| t.is_dir())
        && let Some(q) = first_entry(&p)?
    {
        return Ok(Some(q));
    }
    Ok(Some(p))
}

/// Refuses (exit 2, before any point is read) a shared folder this process cannot
/// write in: read-only, or not its own.
pub(super) fn writable(shared: &Path) -> Result<()> {
    let probe = shared.join(pointsieve_io::names::temp_name("probe"));
    match std::fs::File::create(&probe) {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            Ok(())
        }
        Err(e) => Err(Error::Config(format!(
            "--shared {}: cannot write there ({e})",
            shared.display()
        ))),
    }
}

/// What differs between a plan and a command (arguments, absolute input and output
/// paths, shard size), for the message refusing to resume it; `None` if nothing does.
pub(super) fn differs(
    old: &ShardPlan,
    args: &[String],
    inputs: &[PathBuf],
    outputs: &[PathBuf],
    (target, asked): (u64, u64),
) -> Option<String> {
    let list = |v: &mut dyn Iterator<Item = &Path>| {
        v.map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let old_inputs: Vec<PathBuf> = old.inputs.iter().map(|i| i.path.clone()).collect();
    if old_inputs != inputs {
        return Some(format!(
            "its inputs are {}, this command's {}",
            list(&mut old_inputs.iter().map(PathBuf::as_path)),
            list(&mut inputs.iter().map(PathBuf::as_path))
        ));
    }
    if old.outputs != outputs {
        return Some(format!(
            "its outputs are {}, this command's {}",
            list(&mut old.outputs.iter().map(PathBuf::as_path)),
            list(&mut outputs.iter().map(PathBuf::as_path))
        ));
    }
    if old.args != args {
        return Some(format!(
            "its arguments are {:?}, this command's {:?}",
            old.args.join(" "),
            args.join(" ")
        ));
    }
    if asked > 0 || old.shards_asked > 0 {
        if old.shards_asked != asked {
            return Some(format!(
                "it has {} shards asked, this command {asked}",
                old.shards_asked
            ));
        }
    } else if old.shard_points != target {
        return Some(format!(
            "its shards hold {} points, this command's {target}",
            old.shard_points
        ));
    }
    None
}

/// Cuts the coarse grid into boxes of at most `target` points (single cells are never
/// cut): a k-d split at the count median along the longest axis, in a fixed order.
pub(super) fn cut(grid: &Grid, counts: &[u64], target: u64) -> Vec<PlanShard> {
    let count = |lo: [usize; 3], hi: [usize; 3]| -> u64 {
        let mut n = 0;
        for z in lo[2]..hi[2] {
            for y in lo[1]..hi[1] {
                for x in lo[0]..hi[0] {
                    n += counts[grid.index([x, y, z])];
                }
            }
        }
        n
    };
    let mut out = Vec::new();
    let mut stack = vec![([0usize; 3], grid.dims)];
    while let Some((lo, hi)) = stack.pop() {
        let total = count(lo, hi);
        if total == 0 {
            continue;
        }
        let wide: Vec<usize> = (0..3).filter(|&a| hi[a] - lo[a] > 1).collect();
        if total <= target || wide.is_empty() {
            out.push(PlanShard {
                lo,
                hi,
                points: total,
                halo: 0.0,
            });
            continue;
        }
        let axis = *wide
            .iter()
            .max_by_key(|&&a| (hi[a] - lo[a], std::cmp::Reverse(a)))
            .expect("a wide axis");
        let mut acc = 0;
        let mut at = lo[axis] + 1;
        for v in lo[axis]..hi[axis] {
            let (mut l, mut h) = (lo, hi);
            l[axis] = v;
            h[axis] = v + 1;
            acc += count(l, h);
            if acc * 2 >= total {
                at = (v + 1).clamp(lo[axis] + 1, hi[axis] - 1);
                break;
            }
        }
        let (mut left_hi, mut right_lo) = (hi, lo);
        left_hi[axis] = at;
        right_lo[axis] = at;
        stack.push((right_lo, hi));
        stack.push((lo, left_hi));
    }
    out
}

/// Cuts the coarse grid into `n` boxes of about equal points (fewer if it has fewer
/// occupied cells): a split of a box of k shards along its longest axis at the cell
/// where ⌈k/2⌉/k of its points lie on the left, in a fixed order.
pub(super) fn cut_into(grid: &Grid, counts: &[u64], n: u64) -> Vec<PlanShard> {
    // Points per slab of one axis of a box, in one walk over its cells.
    let slabs = |lo: [usize; 3], hi: [usize; 3], axis: usize| -> Vec<u64> {
        let mut v = vec![0u64; hi[axis] - lo[axis]];
        for z in lo[2]..hi[2] {
            for y in lo[1]..hi[1] {
                for x in lo[0]..hi[0] {
                    let c = [x, y, z];
                    v[c[axis] - lo[axis]] += counts[grid.index(c)];
                }
            }
        }
        v
    };
    let mut out = Vec::new();
    let mut stack = vec![([0usize; 3], grid.dims, n)];
    while let Some((lo, hi, k)) = stack.pop() {
        let wide: Vec<usize> = (0..3).filter(|&a| hi[a] - lo[a] > 1).collect();
        let axis = wide
            .iter()
            .copied()
            .max_by_key(|&a| (hi[a] - lo[a], std::cmp::Reverse(a)))
            .unwrap_or(0);
        let per = slabs(lo, hi, axis);
        let total: u64 = per.iter().sum();
        if total == 0 {
            continue;
        }
        if k <= 1 || wide.is_empty() {
            out.push(PlanShard {
                lo,
                hi,
                points: total,
                halo: 0.0,
            });
            continue;
        }
        let left = k.div_ceil(2);
        // The first cut at or past the left share (u128: no overflow of points × k).
        let mut acc = 0u64;
        let mut at = hi[axis] - 1;
        for (i, c) in per.iter().enumerate() {
            acc += c;
            if acc as u128 * k as u128 >= total as u128 * left as u128 {
                at = (lo[axis] + i + 1).clamp(lo[axis] + 1, hi[axis] - 1);
                break;
            }
        }
        let (mut left_hi, mut right_lo) = (hi, lo);
        left_hi[axis] = at;
        right_lo[axis] = at;
        stack.push((right_lo, hi, k - left));
        stack.push((lo, left_hi, left));
    }
    out
}

/// A first halo from the cell counts: points are taken to lie on surfaces, so a cell
/// holding c points has a spacing of about cell/√c; the first halo is one spacing of the
/// cell that holds the median point (counted by points, not cells: the many sparse cells
/// of noise above a surface would otherwise set it). Only speed depends on it: a step
/// whose core points reach further reloads with the halo they need (their k-th distance
/// among the loaded points bounds the true one), and records it for its replays.
pub(super) fn first_halo(grid: &Grid, counts: &[u64]) -> f64 {
    let mut occ: Vec<u64> = counts.iter().copied().filter(|&c| c > 0).collect();
    if occ.is_empty() {
        return grid.cell;
    }
    occ.sort_unstable();
    let total: u64 = occ.iter().sum();
    let mut acc = 0;
    let c = occ
        .iter()
        .find(|&&c| {
            acc += c;
            acc * 2 >= total
        })
        .copied()
        .unwrap_or(1);
    let spacing = grid.cell / (c as f64).sqrt();
    spacing.max(grid.cell * 1e-6)
}
