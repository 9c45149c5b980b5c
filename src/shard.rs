//! Sharded runs: a denoise cut into steps that any engine (Dask, Slurm arrays,
//! Kubernetes jobs) can run on machines sharing one folder, with output bytes equal
//! to `pointsieve denoise`.
//!
//! ```text
//!  plan   inputs ──▶ bounds (the global origin), coarse cell counts ──▶ shards
//!                    SHARED/plan.json, SHARED/state-0.bin (state by id)
//!  shard  per pass p, per shard i: core box + halo read from the inputs, alive after
//!         pass p-1 (state.bin) ──▶ the same engine and detector as a one-machine run
//!         on those points; each reduction writes this shard's partial
//!         (pass-p/reduce-K/shard-i.bin) and stops with exit 3 until `merge` wrote
//!         the global value (pass-p/reduce-K.bin); then the rerun gets past it
//!         ("replay"). Owned results: pass-p/shard-i.bin
//!  merge  --key K: sums the partials (exact integers, any order);
//!         --key end: states after pass p (pass-p/state.bin) and whether another runs
//!  write  the outputs through the one-machine output code, staged and committed
//!         (without --input: also --report, --plot and --map, from the passes' end.json)
//! ```
//!
//! Exactness: a shard's engine sees only its loaded points, so a core point's result is
//! accepted only when its k-th neighbour of the pass is strictly nearer than the loaded
//! box's nearest face (faces beyond the cloud are open), checked before any partial is
//! written; otherwise the step reloads with twice the halo. Coordinates are the same
//! f64 values about the same origin as in a one-machine run, ties are broken by global
//! id (the loaded points keep their id order), and the reductions are the engine's
//! fixed-point sums, so every value equals the one-machine value bit for bit.
//!
//! Supported: every method (radius: the plan's halo is the radius, and the counts are
//! certified against it), `--report`, `--plot`, `--map`, `--truth-class` and a `.vpc`
//! with `-o DIR` (`write`; `report`: each result carries its pass's statistics and its
//! own points' histogram, summed by `merge --key end`); `--mode smooth` is refused. For the shift method a core point's score is accepted only if no point
//! within steps + 1 hops along the k-NN lists has an uncertified list (its smoothing
//! steps and its normal read those points). A detector with phases (the adaptive rule)
//! is brought to its phase by replaying the merged ends of the passes before
//! (`Detector::replay`: removed counts and ε), unless a following step keeps its engine
//! from the pass before (`step`: the merged states replace the engine's own, and only the
//! stale k-NN lists are recomputed).
//! Every file carries the run id (a hash of the arguments and the inputs' identities);
//! a file of another run, or an unknown file, in the shared folder is an error naming it.

use crate::config::{Config, Method, Mode};
use crate::pipeline;
use crate::plan::OutputPlan;
use crate::run::RunContext;
use pointsieve_core::error::ShardStop;
use pointsieve_core::floor;
use pointsieve_core::ids::PointState;
use pointsieve_core::points::Region;
use pointsieve_core::run::Cancel;
use pointsieve_core::stats::Moments;
use pointsieve_core::{Error, Result};
use pointsieve_engine::Engine;
use pointsieve_engine::engine::{PassEnd, PassesSummary, Reduce, ShardView};
use pointsieve_engine::scratch::Scratch;
use pointsieve_engine::store::Grid;
use pointsieve_io::output::Decisions;
use pointsieve_io::{Source, Temps};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

mod balls;
mod halo;
mod plan;
mod report;
mod step;
mod wait;
mod write;

pub use plan::{PlanSummary, ShardSize, default_shard_points, plan};
pub use report::PassStats;
use step::ShardStep;
pub use wait::Follow;
pub use write::{WriteSummary, write};

/// Version of the files in the shared folder.
const FORMAT: u32 = 4;
/// First bytes of every binary file of a sharded run.
const MAGIC: &[u8; 8] = b"PSSHARD1";
/// Bytes of the header of every binary file: magic, run id, pass, shard.
const HEADER: usize = 32;
/// Bytes of the trailer of every binary file: the CRC-32 of all the bytes before it, so
/// that a damaged file (a flipped bit, a partial copy) is named instead of merged. The
/// state files are mapped (a step reads only its records' pages), so only their header
/// and length are checked.
const TRAILER: usize = 4;

/// One input as the plan saw it: a changed or foreign file is refused by every step.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PlanInput {
    /// Absolute path.
    pub path: PathBuf,
    /// Size in bytes.
    pub size: u64,
    /// Modification time, nanoseconds since the epoch.
    pub mtime_ns: i128,
    /// FNV-1a hash of the first 64 KiB (the header and the first records).
    pub head_hash: String,
    /// Records.
    pub count: u64,
    /// Bounds of its participating points about the origin, as f64 bits (an empty
    /// input has lo > hi): a step reads only the inputs that reach its loaded box.
    pub lo_bits: [u64; 3],
    /// Upper bounds, as f64 bits.
    pub hi_bits: [u64; 3],
}

impl PlanInput {
    /// True if some of its participating points may lie in the closed box `[lo, hi]`.
    fn reaches(&self, lo: [f64; 3], hi: [f64; 3]) -> bool {
        let (a, b) = (
            self.lo_bits.map(f64::from_bits),
            self.hi_bits.map(f64::from_bits),
        );
        (0..3).all(|x| a[x] <= hi[x] && b[x] >= lo[x])
    }
}

/// One shard: a box of cells of the plan's coarse grid; its core points are the points
/// in those cells.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PlanShard {
    /// First cell per axis.
    pub lo: [usize; 3],
    /// One past the last cell per axis.
    pub hi: [usize; 3],
    /// Participating points in its core.
    pub points: u64,
    /// Its first halo when the plan bounded it from the cell counts (0: the plan's
    /// `halo`).
    #[serde(default)]
    pub halo: f64,
}

/// `SHARED/plan.json`: everything the steps need, written once by [`plan`].
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ShardPlan {
    /// Version of the folder's files.
    pub format: u32,
    /// The run id (hex): every file of the run carries it.
    pub run: String,
    /// The `plan` arguments (re-parsed by every step into the same configuration).
    pub args: Vec<String>,
    /// The folder relative paths in `args` are relative to.
    pub cwd: PathBuf,
    /// The inputs in order (`.vpc` files expanded).
    pub inputs: Vec<PlanInput>,
    /// One output per input.
    pub outputs: Vec<PathBuf>,
    /// Records over all inputs.
    pub points: u64,
    /// Points that take part.
    pub participating: u64,
    /// The global origin (minimum corner of the participating points), as f64 bits.
    pub origin_bits: [u64; 3],
    /// The maximum corner, as f64 bits.
    pub hi_bits: [u64; 3],
    /// The origin, readable (not read back).
    pub origin: [f64; 3],
    /// Bounding-box diagonal, as f64 bits.
    pub diagonal_bits: u64,
    /// Smallest coordinate step of the inputs, as f64 bits.
    pub quantum_bits: u64,
    /// Coarse grid cell edge, as f64 bits (global coordinates about the origin).
    pub cell_bits: u64,
    /// Coarse grid cells per axis.
    pub dims: [usize; 3],
    /// First halo of every shard (doubled while a core point is not certified).
    pub halo: f64,
    /// Target core points per shard.
    pub shard_points: u64,
    /// The shard count asked for (`--shards`), 0 when cut by `shard_points`.
    #[serde(default)]
    pub shards_asked: u64,
    /// The shards.
    pub shards: Vec<PlanShard>,
    /// Most passes.
    pub passes: usize,
    /// The run writes a report, a plot or a map (`--report`, `--plot`, `--map`): they
    /// cover every output, so `write` runs once, without `--input`.
    #[serde(default)]
    pub reports: bool,
}

impl ShardPlan {
    fn run_id(&self) -> u64 {
        u64::from_str_radix(&self.run, 16).unwrap_or(0)
    }
    fn origin(&self) -> [f64; 3] {
        self.origin_bits.map(f64::from_bits)
    }
    fn extent(&self) -> [f64; 3] {
        let (lo, hi) = (self.origin(), self.hi_bits.map(f64::from_bits));
        [0, 1, 2].map(|a| hi[a] - lo[a])
    }
    fn grid(&self) -> Grid {
        Grid {
            lo: [0.0; 3],
            extent: self.extent(),
            cell: f64::from_bits(self.cell_bits),
            dims: self.dims,
        }
    }
}

/// FNV-1a, 64 bits (stable across builds and machines, unlike std's hasher).
fn fnv(bytes: &[u8], mut h: u64) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}
const FNV0: u64 = 0xcbf29ce484222325;

fn identity(path: &Path) -> Result<PlanInput> {
    use std::io::Read as _;
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    let mtime_ns = meta
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_nanos() as i128);
    let mut head = Vec::with_capacity(65536);
    std::fs::File::open(path)
        .and_then(|f| f.take(65536).read_to_end(&mut head))
        .map_err(|e| Error::io(path, e))?;
    Ok(PlanInput {
        path: path.to_path_buf(),
        size: meta.len(),
        mtime_ns,
        head_hash: format!("{:016x}", fnv(&head, FNV0)),
        count: 0,
        lo_bits: [0; 3],
        hi_bits: [0; 3],
    })
}

/// The configuration of a sharded run: what `plan` refuses beyond `denoise`'s checks.
fn check_supported(cfg: &Config, op: &OutputPlan) -> Result<()> {
    let no = |what: &str| Err(Error::Config(format!("sharded runs: {what}")));
    if cfg.output.mode == Mode::Smooth {
        return no("--mode smooth is not supported");
    }
    // The mixed-pixel test judges cones from a station, which cross every spatial
    // shard: it runs on one machine only.
    if crate::scanner::applies(cfg, op) {
        return no(
            "the mixed-pixel test (--scanner, or an E57 input's scan poses) is not \
             supported (it runs on one machine); give --scanner off to shard without it",
        );
    }
    if op.to_stdout || op.inputs.iter().any(|i| i.is_stdin()) {
        return no("standard input and -o - are not supported (every worker reads the files)");
    }
    Ok(())
}

/// The most passes of the run: the detector's (the adaptive shift rule adds its
/// cluster pass and plane rounds to `--passes`).
fn max_passes(cfg: &Config) -> Result<usize> {
    let scratch = Scratch::heap();
    Ok(pointsieve_engine::detect::build(&cfg.params, 0, &scratch)?.max_passes())
}

/// A detector brought to where the run is before pass `pass` (see
/// [`pointsieve_engine::detect::Detector::replay`]), from the merged ends of the passes
/// before it.
fn replay_to(d: &mut dyn pointsieve_engine::detect::Detector, ends: &[PassEndFile]) -> Result<()> {
    for e in ends {
        if !d.replay(e.removed, e.eps) {
            return Err(Error::Internal(format!(
                "the detector ends the run after pass {}, which the merge continued",
                e.pass
            )));
        }
    }
    Ok(())
}

/// The merged ends of passes 1 to `pass` - 1.
fn ends_before(shared: &Path, plan: &ShardPlan, pass: usize) -> Result<Vec<PassEndFile>> {
    (1..pass)
        .map(|q| {
            read_end(shared, plan, q)?.ok_or_else(|| {
                Error::Config(format!(
                    "--pass {pass}: pass {q} has not ended (merge --pass {q} --key end)"
                ))
            })
        })
        .collect()
}

fn read_plan_file(path: &Path) -> Result<ShardPlan> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let plan: ShardPlan = serde_json::from_str(&text)
        .map_err(|e| Error::bad(path, format!("not a plan of a sharded run: {e}")))?;
    if plan.format != FORMAT {
        return Err(Error::bad(
            path,
            format!(
                "plan format {} (this pointsieve reads {FORMAT})",
                plan.format
            ),
        ));
    }
    Ok(plan)
}

/// Reads `SHARED/plan.json` and checks the folder and the inputs: every file in the
/// folder must be one of the run's, and every input must be the file the plan read.
pub fn load(shared: &Path) -> Result<ShardPlan> {
    // Not retried by a driver (exit 2): a wrong or unmounted folder stays so.
    if !shared.is_dir() {
        return Err(Error::Config(format!(
            "{}: not a folder (the shared folder of a planned run; every worker must see it)",
            shared.display()
        )));
    }
    let pj = shared.join("plan.json");
    if !pj.exists() {
        return Err(Error::bad(
            &pj,
            "missing: not the shared folder of a planned run (run `pointsieve plan` first)",
        ));
    }
    let plan = read_plan_file(&pj)?;
    check_folder(shared, &plan)?;
    for i in &plan.inputs {
        if !i.path.exists() {
            return Err(Error::bad(
                &i.path,
                "input of the plan is missing on this machine (every worker must see the inputs at the same path)",
            ));
        }
        let mut now = identity(&i.path)?;
        now.count = i.count;
        now.lo_bits = i.lo_bits;
        now.hi_bits = i.hi_bits;
        if now != *i {
            return Err(Error::bad(
                &i.path,
                "changed since the plan was made (size, time or header differ): plan again",
            ));
        }
    }
    Ok(plan)
}

/// The paths relative to the plan's folder made absolute, and the inputs as planned.
pub fn fix_paths(cfg: &mut Config, plan: &ShardPlan) {
    cfg.inputs = cfg.inputs.iter().map(|p| plan.cwd.join(p)).collect();
    cfg.output.path = plan.cwd.join(&cfg.output.path);
    cfg.report = cfg.report.as_ref().map(|p| plan.cwd.join(p));
    cfg.plot = cfg.plot.as_ref().map(|p| plan.cwd.join(p));
    cfg.map = cfg.map.as_ref().map(|p| plan.cwd.join(p));
}

/// True for a temporary file of a staged write, a lock or a step's scratch (a killed
/// step may leave one; it is never read, and the next write of that file does not
/// depend on it).
fn is_temp(name: &str) -> bool {
    pointsieve_io::names::is_temp(name)
}

/// Every entry of the shared folder must be a file of this run's layout.
fn check_folder(shared: &Path, plan: &ShardPlan) -> Result<()> {
    let shard_file = |n: &str| {
        n.strip_prefix("shard-")
            .and_then(|r| r.strip_suffix(".bin"))
            .and_then(|r| r.parse::<usize>().ok())
            .is_some_and(|i| i < plan.shards.len() && n == format!("shard-{i}.bin"))
    };
    let list = |d: &Path| -> Result<Vec<(String, PathBuf, bool)>> {
        let mut v = Vec::new();
        for e in std::fs::read_dir(d).map_err(|e| Error::io(d, e))? {
            let e = e.map_err(|e| Error::io(d, e))?;
            let name = e.file_name().to_string_lossy().into_owned();
            let is_dir = e.file_type().map(|t| t.is_dir()).unwrap_or(false);
            v.push((name, e.path(), is_dir));
        }
        Ok(v)
    };
    let foreign = |p: &Path| {
        Err(Error::bad(
            p,
            format!(
                "not a file of sharded run {} (stale or foreign): remove it, or use an empty --shared folder",
                plan.run
            ),
        ))
    };
    for (name, path, is_dir) in list(shared)? {
        if is_temp(&name) || (!is_dir && (name == "plan.json" || name == "state-0.bin")) {
            continue;
        }
        let pass = name
            .strip_prefix("pass-")
            .and_then(|r| r.parse::<usize>().ok())
            .filter(|&p| p >= 1 && p <= plan.passes && name == format!("pass-{p}"));
        if !is_dir || pass.is_none() {
            return foreign(&path);
        }
        for (n2, p2, d2) in list(&path)? {
            let ok = is_temp(&n2)
                || (!d2 && (n2 == "state.bin" || n2 == "end.json" || shard_file(&n2)))
                || (!d2
                    && n2
                        .strip_prefix("halo-")
                        .is_some_and(|r| shard_file(&format!("shard-{r}"))))
                || (!d2 && n2.starts_with("reduce-") && n2.ends_with(".bin"))
                || (d2 && n2.starts_with("reduce-"));
            if !ok {
                return foreign(&p2);
            }
            if d2 {
                for (n3, p3, d3) in list(&p2)? {
                    if !(is_temp(&n3) || (!d3 && shard_file(&n3))) {
                        return foreign(&p3);
                    }
                }
            }
        }
    }
    Ok(())
}

fn write_file(path: &Path, bytes: &[u8], temps: &Temps) -> Result<()> {
    crate::run::stage_bytes(path, bytes, temps)?.commit()
}

/// Writes `body` under the header of the run, staged and renamed into place (a rerun
/// overwrites the file with the same bytes).
fn write_bin(
    path: &Path,
    plan: &ShardPlan,
    pass: usize,
    shard: usize,
    body: &[u8],
    temps: &Temps,
) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
    }
    let mut b = Vec::with_capacity(HEADER + body.len() + TRAILER);
    b.extend_from_slice(MAGIC);
    b.extend_from_slice(&plan.run_id().to_le_bytes());
    b.extend_from_slice(&(pass as u64).to_le_bytes());
    b.extend_from_slice(&(shard as u64).to_le_bytes());
    b.extend_from_slice(body);
    let crc = crc32fast::hash(&b);
    b.extend_from_slice(&crc.to_le_bytes());
    write_file(path, &b, temps)
}

/// Reads a file of the run; `None` if it does not exist. A file of another run, pass or
/// shard is an error naming it.
fn read_bin(path: &Path, plan: &ShardPlan, pass: usize, shard: usize) -> Result<Option<Vec<u8>>> {
    let b = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(path, e)),
    };
    let u = |o: usize| u64::from_le_bytes(b[o..o + 8].try_into().expect("8 bytes"));
    if b.len() < HEADER + TRAILER || &b[..8] != MAGIC {
        return Err(Error::bad(path, "not a file of a sharded run"));
    }
    let end = b.len() - TRAILER;
    let stored = u32::from_le_bytes(b[end..].try_into().expect("4 bytes"));
    if crc32fast::hash(&b[..end]) != stored {
        return Err(Error::bad(
            path,
            "damaged (its checksum does not match: a flipped bit, a partial copy): remove it and run the step that writes it again",
        ));
    }
    if u(8) != plan.run_id() {
        return Err(Error::bad(
            path,
            format!(
                "belongs to run {:016x}, not {} (stale or foreign): remove it",
                u(8),
                plan.run
            ),
        ));
    }
    if u(16) != pass as u64 || u(24) != shard as u64 {
        return Err(Error::bad(
            path,
            format!(
                "holds pass {} shard {}, expected pass {pass} shard {shard}",
                u(16),
                u(24)
            ),
        ));
    }
    Ok(Some(b[HEADER..end].to_vec()))
}

fn moments_bytes(m: &Moments) -> Vec<u8> {
    let mut b = Vec::with_capacity(56);
    b.extend_from_slice(&m.n.to_le_bytes());
    b.extend_from_slice(&m.sum.to_le_bytes());
    b.extend_from_slice(&m.sum_sq.0.to_le_bytes());
    b.extend_from_slice(&m.sum_sq.1.to_le_bytes());
    b
}

fn moments_of(path: &Path, b: &[u8]) -> Result<Moments> {
    if b.len() != 56 {
        return Err(Error::bad(path, "truncated partial"));
    }
    let u128_at = |o: usize| u128::from_le_bytes(b[o..o + 16].try_into().expect("16 bytes"));
    Ok(Moments {
        n: u64::from_le_bytes(b[..8].try_into().expect("8 bytes")),
        sum: u128_at(8),
        sum_sq: (u128_at(24), u128_at(40)),
    })
}

fn pass_dir(shared: &Path, pass: usize) -> PathBuf {
    shared.join(format!("pass-{pass}"))
}

/// Reduction keys name files: letters, digits and dashes only.
fn check_key(key: &str) -> Result<()> {
    if key.is_empty() || !key.chars().all(|c| c.is_ascii_alphanumeric() || c == '-') {
        return Err(Error::Config(format!("--key {key:?}: not a reduction key")));
    }
    Ok(())
}

/// `SHARED/pass-p/end.json`: how pass p ended.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PassEndFile {
    /// The run id.
    pub run: String,
    /// The pass.
    pub pass: usize,
    /// Points removed in it.
    pub removed: u64,
    /// Alive points after it.
    pub alive: u64,
    /// The threshold (0 when the pass judged nothing).
    pub threshold: f64,
    /// ε of the pass (0 when it computed none): later passes' detectors get it back.
    pub eps: f64,
    /// Whether another pass runs.
    pub next: bool,
    /// What the pass reports (its histogram summed over the shards), for `--report`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stats: Option<PassStats>,
}

/// The states after pass `pass` (0: the plan's), by global id.
fn states_after(shared: &Path, plan: &ShardPlan, pass: usize) -> Result<Vec<u8>> {
    let path = if pass == 0 {
        shared.join("state-0.bin")
    } else {
        pass_dir(shared, pass).join("state.bin")
    };
    let b = read_bin(&path, plan, pass, 0)?.ok_or_else(|| {
        Error::bad(
            &path,
            format!("missing: pass {pass} has not been merged (run merge --pass {pass} --key end)"),
        )
    })?;
    if b.len() as u64 != plan.points {
        return Err(Error::bad(&path, "truncated state file"));
    }
    Ok(b)
}

/// The states after pass `pass` mapped (only the pages of the records a step reads are
/// read from the shared folder), header checked.
fn map_states(
    shared: &Path,
    plan: &ShardPlan,
    pass: usize,
) -> Result<impl std::ops::Deref<Target = [u8]>> {
    let path = if pass == 0 {
        shared.join("state-0.bin")
    } else {
        pass_dir(shared, pass).join("state.bin")
    };
    let file = std::fs::File::open(&path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            Error::bad(
                &path,
                format!(
                    "missing: pass {pass} has not been merged (run merge --pass {pass} --key end)"
                ),
            )
        } else {
            Error::io(&path, e)
        }
    })?;
    let map = pointsieve_io::mmap::map_file(&path, &file)?
        .ok_or_else(|| Error::bad(&path, "empty state file"))?;
    let b = &map[..];
    if b.len() as u64 != (HEADER + TRAILER) as u64 + plan.points || &b[..8] != MAGIC {
        return Err(Error::bad(
            &path,
            "truncated or not a state file of a sharded run",
        ));
    }
    let u = |o: usize| u64::from_le_bytes(b[o..o + 8].try_into().expect("8 bytes"));
    if u(8) != plan.run_id() || u(16) != pass as u64 {
        return Err(Error::bad(
            &path,
            format!(
                "belongs to run {:016x} pass {}, not {} pass {pass} (stale or foreign): remove it",
                u(8),
                u(16),
                plan.run
            ),
        ));
    }
    Ok(map)
}

fn read_end(shared: &Path, plan: &ShardPlan, pass: usize) -> Result<Option<PassEndFile>> {
    let path = pass_dir(shared, pass).join("end.json");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(&path, e)),
    };
    let end: PassEndFile =
        serde_json::from_str(&text).map_err(|e| Error::bad(&path, format!("unreadable: {e}")))?;
    if end.run != plan.run || end.pass != pass {
        return Err(Error::bad(
            &path,
            format!(
                "belongs to run {} pass {}, not {} pass {pass} (stale or foreign): remove it",
                end.run, end.pass, plan.run
            ),
        ));
    }
    Ok(Some(end))
}

/// Checks that pass `pass` is one the run gets to.
fn check_pass_runs(shared: &Path, plan: &ShardPlan, pass: usize) -> Result<()> {
    if pass == 0 || pass > plan.passes {
        return Err(Error::Config(format!(
            "--pass {pass}: the run has passes 1 to {}",
            plan.passes
        )));
    }
    if pass > 1 {
        match read_end(shared, plan, pass - 1)? {
            Some(e) if e.next => {}
            Some(_) => {
                return Err(Error::Config(format!(
                    "--pass {pass}: the run ended after pass {}",
                    pass - 1
                )));
            }
            None => {
                return Err(Error::Config(format!(
                    "--pass {pass}: pass {} has not ended (merge --pass {} --key end)",
                    pass - 1,
                    pass - 1
                )));
            }
        }
    }
    Ok(())
}

/// What one shard step did.
#[derive(Debug, Clone, Default)]
pub struct StepSummary {
    /// Core points of the shard (alive at the start of the pass; summed over the passes).
    pub core: u64,
    /// Points held in the last attempt of each pass (the plan's box), summed.
    pub held: u64,
    /// Balls (core points whose k nearest reach beyond the near box, SOR) in the last
    /// attempt of each pass, summed.
    pub balls: u64,
    /// Points the engine computed in the last attempt of each pass (core and halo:
    /// the whole held box, or for SOR the near box and the balls), summed.
    pub loaded: u64,
    /// Records read from the inputs (those that reach the loaded box), every load.
    pub read: u64,
    /// Attempts (1 + reloads with a doubled halo).
    pub attempts: u32,
    /// Passes run on the engine kept from the pass before (`--follow`; see the
    /// module `step`): their k-NN lists were only updated, not recomputed.
    pub kept: usize,
    /// The halo of the last attempt.
    pub halo: f64,
    /// Core points removed.
    pub removed: u64,
    /// Reductions answered from merged values.
    pub reductions: usize,
    /// Passes run (more than one only with `--follow`).
    pub passes: usize,
    /// Seconds spent waiting for the other shards (`--follow`), merges included.
    pub waited: f64,
    /// Seconds of the merges this step made (`--follow`: the last shard to arrive
    /// merges), the serial part of a following run.
    pub merged: f64,
    /// Merges this step made (`--follow`).
    pub merges: usize,
    /// Seconds.
    pub seconds: f64,
}

/// One record of a shard's result: global id, state after the pass, score.
const RECORD: usize = 17;
/// Bytes before the records of a shard's result: end kind, scored flag, threshold bits,
/// ε bits, record count.
const RESULT_HEAD: usize = 26;

/// `pointsieve shard SHARED --shard i --pass p`: pass p on shard i (see the module
/// documentation). Stops with [`NeedsMerge`] (the CLI's exit 3) until every reduction
/// of the pass is merged; then writes `pass-p/shard-i.bin`.
///
/// With `follow` (`--follow`) the step instead waits for each merged value, and the
/// last shard to write its partial (or its result) makes the merge itself; it then goes
/// on with the next passes until the run ends, keeping its loaded points in memory. No
/// pass is computed twice, but every shard of the run must be running at once.
pub fn step(
    cfg: &Config,
    shared: &Path,
    plan: &ShardPlan,
    shard: usize,
    pass: usize,
    follow: Option<Follow>,
    cx: &RunContext,
) -> Result<StepSummary> {
    let t0 = Instant::now();
    let sh = plan.shards.get(shard).ok_or_else(|| {
        Error::Config(format!(
            "--shard {shard}: the plan has shards 0 to {}",
            plan.shards.len().saturating_sub(1)
        ))
    })?;
    check_pass_runs(shared, plan, pass)?;
    check_supported(cfg, &OutputPlan::make(cfg)?)?;
    let inputs: Vec<Source> = plan
        .inputs
        .iter()
        .map(|i| Source::open(&i.path))
        .collect::<Result<_>>()?;
    let mut sum = StepSummary::default();
    let mut loaded = None;
    let mut pass = pass;
    let mut waits = wait::Waits::new(follow);
    loop {
        let step = ShardStep {
            cfg,
            shared,
            plan,
            shard,
            sh,
            pass,
            inputs: &inputs,
        };
        step.run(&mut loaded, &mut waits, &mut sum, cx)?;
        sum.passes += 1;
        if follow.is_none() || !waits.end_of_pass(cfg, shared, plan, pass, cx)?.next {
            break;
        }
        pass += 1;
    }
    sum.waited = waits.seconds;
    sum.merged = waits.merged;
    sum.merges = waits.merges;
    sum.seconds = t0.elapsed().as_secs_f64();
    Ok(sum)
}

/// What `merge` did.
#[derive(Debug, Clone)]
pub struct MergeSummary {
    /// For `--key end`: how the pass ended.
    pub end: Option<PassEndFile>,
    /// For a reduction: the merged count.
    pub n: u64,
    /// Seconds.
    pub seconds: f64,
}

/// `pointsieve merge SHARED --pass p --key K`: sums every shard's partial of reduction
/// K into `pass-p/reduce-K.bin`; with `--key end`, assembles the states after pass p
/// from the shards' results into `pass-p/state.bin` and writes `pass-p/end.json`
/// (whether another pass runs, decided as the one-machine pass loop decides it).
pub fn merge(
    cfg: &Config,
    shared: &Path,
    plan: &ShardPlan,
    pass: usize,
    key: &str,
    temps: &Temps,
) -> Result<MergeSummary> {
    let t0 = Instant::now();
    check_pass_runs(shared, plan, pass)?;
    check_key(key)?;
    let dir = pass_dir(shared, pass);
    if key != "end" {
        let mut m = Moments::default();
        for i in 0..plan.shards.len() {
            let p = dir
                .join(format!("reduce-{key}"))
                .join(format!("shard-{i}.bin"));
            let b = read_bin(&p, plan, pass, i)?.ok_or_else(|| {
                Error::bad(
                    &p,
                    format!("missing: shard {i} has not reached reduction {key} of pass {pass}"),
                )
            })?;
            m.merge(&moments_of(&p, &b)?);
        }
        write_bin(
            &dir.join(format!("reduce-{key}.bin")),
            plan,
            pass,
            usize::MAX,
            &moments_bytes(&m),
            temps,
        )?;
        return Ok(MergeSummary {
            end: None,
            n: m.n,
            seconds: t0.elapsed().as_secs_f64(),
        });
    }
    let mut state = states_after(shared, plan, pass - 1)?;
    let mut kind: Option<ResultHead> = None;
    let mut removed = 0u64;
    let mut stats: Option<PassStats> = None;
    for i in 0..plan.shards.len() {
        let p = dir.join(format!("shard-{i}.bin"));
        let b = read_bin(&p, plan, pass, i)?.ok_or_else(|| {
            Error::bad(
                &p,
                format!("missing: shard {i} has not finished pass {pass}"),
            )
        })?;
        let (this, records, st) = parse_result(&p, &b)?;
        match stats.as_mut() {
            None => stats = Some(st),
            Some(all) => all.add(&p, &st)?,
        }
        // Every shard must end the pass alike: the end, threshold and ε (not the
        // scored flag).
        let this = ResultHead {
            scored: false,
            ..this
        };
        if kind.is_some_and(|k| k != this) {
            return Err(Error::bad(
                &p,
                "ends the pass otherwise than shard 0 (a foreign or stale file)",
            ));
        }
        kind = Some(this);
        for ResultRecord {
            id: g, state: s, ..
        } in records
        {
            let at = state
                .get_mut(g as usize)
                .filter(|v| PointState::from_byte(**v).is_alive());
            let Some(at) = at else {
                return Err(Error::bad(
                    &p,
                    format!("point {g} was not alive before pass {pass}"),
                ));
            };
            *at = s;
            if PointState::from_byte(s).removed_pass().is_some() {
                removed += 1;
            }
        }
    }
    let ResultHead {
        end: end_kind,
        threshold_bits,
        eps_bits,
        ..
    } = kind.unwrap_or_default();
    let stopped = end_kind == 0;
    let next = if stopped || pass >= plan.passes {
        false
    } else {
        // The detector's own judgement, as the one-machine pass loop asks it (after the
        // passes before this one, for a detector with phases).
        let scratch = Scratch::heap();
        let mut d = pointsieve_engine::detect::build(&cfg.params, 0, &scratch)?;
        replay_to(d.as_mut(), &ends_before(shared, plan, pass)?)?;
        d.another_pass(removed)
    };
    write_bin(&dir.join("state.bin"), plan, pass, 0, &state, temps)?;
    let alive = state
        .iter()
        .filter(|&&s| PointState::from_byte(s).is_alive())
        .count() as u64;
    if next {
        // The next pass's first reduction, known now: its steps need no round for it.
        known_alive(shared, plan, pass + 1, alive, temps)?;
    }
    let end = PassEndFile {
        run: plan.run.clone(),
        pass,
        removed,
        alive,
        threshold: f64::from_bits(threshold_bits),
        eps: f64::from_bits(eps_bits),
        next,
        stats,
    };
    let mut text = serde_json::to_string_pretty(&end).expect("end serialises");
    text.push('\n');
    write_file(&dir.join("end.json"), text.as_bytes(), temps)?;
    Ok(MergeSummary {
        end: Some(end),
        n: removed,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// Writes the merged alive count of pass `pass` (the engine's first reduction of every
/// pass) where `merge` would: it is known once the states before the pass are (the sum
/// of the shards' owned alive points is every alive point), so the steps need no round
/// for it.
fn known_alive(
    shared: &Path,
    plan: &ShardPlan,
    pass: usize,
    alive: u64,
    temps: &Temps,
) -> Result<()> {
    let m = Moments {
        n: alive,
        ..Moments::default()
    };
    let path = pass_dir(shared, pass).join("reduce-alive.bin");
    write_bin(&path, plan, pass, usize::MAX, &moments_bytes(&m), temps)
}

/// The head of a shard's result.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct ResultHead {
    /// How the pass ended: 0 stopped, 1 removed points.
    pub(crate) end: u8,
    /// Whether the shard computed scores.
    pub(crate) scored: bool,
    /// The pass's threshold, as bits.
    pub(crate) threshold_bits: u64,
    /// The pass's ε, as bits.
    pub(crate) eps_bits: u64,
}

/// One core point of a shard's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ResultRecord {
    /// Its global id.
    pub(crate) id: u64,
    /// Its state after the pass ([`PointState::byte`]).
    pub(crate) state: u8,
    /// Its score in the pass.
    pub(crate) score: f64,
}

/// A shard's result: its head, its records and the pass's statistics.
type ParsedResult = (ResultHead, Vec<ResultRecord>, PassStats);

fn parse_result(path: &Path, b: &[u8]) -> Result<ParsedResult> {
    let bad = || Error::bad(path, "truncated shard result");
    if b.len() < RESULT_HEAD {
        return Err(bad());
    }
    let u = |o: usize| u64::from_le_bytes(b[o..o + 8].try_into().expect("8 bytes"));
    let n = u(18) as usize;
    let end = n
        .checked_mul(RECORD)
        .and_then(|r| r.checked_add(RESULT_HEAD))
        .filter(|&e| e <= b.len())
        .ok_or_else(bad)?;
    let stats = report::decode(path, &b[end..])?;
    let recs = (0..n)
        .map(|r| {
            let o = RESULT_HEAD + r * RECORD;
            ResultRecord {
                id: u(o),
                state: b[o + 8],
                score: f64::from_bits(u(o + 9)),
            }
        })
        .collect();
    let head = ResultHead {
        end: b[0],
        scored: b[1] != 0,
        threshold_bits: u(2),
        eps_bits: u(10),
    };
    Ok((head, recs, stats))
}

/// Why a shard step stopped before the end of its pass: the global value of reduction
/// `key` of pass `pass` is not merged yet. Its partial is written; run `merge` for it,
/// then the step again. It reaches the caller as [`Error::Stopped`] ([`NeedsMerge::of`]).
#[derive(Debug, Clone, PartialEq)]
pub struct NeedsMerge {
    /// The pass.
    pub pass: usize,
    /// The reduction.
    pub key: String,
}

impl NeedsMerge {
    /// The needs-merge stop an error carries, if it is one.
    pub fn of(e: &Error) -> Option<&NeedsMerge> {
        match e {
            Error::Stopped(b) => b.downcast_ref(),
            _ => None,
        }
    }
}

impl std::fmt::Display for NeedsMerge {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "needs merge: pass {} key {}", self.pass, self.key)
    }
}

impl std::error::Error for NeedsMerge {}
