//! Writing the results: one output per input, in its record order, in the format the
//! output's extension names (.las, .laz, .copc.laz, .ply), so a denoise can also convert.
//!
//! Same-format outputs copy each record's bytes and change only what the mode says
//! (class, withheld flag, coordinates for `smooth`, two appended fields for `score`).
//! Conversions map the common fields (coordinates, intensity, class, colour, GPS time).
//! COPC converts every record to point format 6–8 ([`copc::Convert`]) and reorders the
//! records by octree node.

mod e57;
mod e57_write;
mod from_las;
mod from_ply;

use crate::copc::{self, CopcWriter, Crs};
use crate::extra_bytes::{self, SIEVE_PASS, SIEVE_SHIFT};
use crate::las::{self, Format, Header, LasWriter, Vlr};
use crate::ply::{OutElement, PlyError, PlyFormat, PlyWriter, Property, ScalarType};
use crate::source::Source;
use crate::staged::{Staged, Temps};
use pointsieve_core::ids::PointState;
use pointsieve_core::run::{Cancel, Progress};
use pointsieve_core::{Error, Result};
use std::path::Path;

/// What the output holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Kept points only.
    Remove,
    /// All points; removed ones get the noise class.
    Classify,
    /// All points; removed ones get the withheld flag.
    Withheld,
    /// All points plus extra bytes `sieve_shift` and `sieve_pass`.
    Score,
    /// All points with their λ/μ-smoothed coordinates (the classic smoothing result).
    Smooth,
}

impl Mode {
    /// The name users give to `--mode`.
    pub fn name(self) -> &'static str {
        match self {
            Mode::Remove => "remove",
            Mode::Classify => "classify",
            Mode::Withheld => "withheld",
            Mode::Score => "score",
            Mode::Smooth => "smooth",
        }
    }
}

/// A setting of the output that a message of this crate names. The crate says which
/// setting; the front end says how its user spells it (the CLI's `--las-scale`, Python's
/// `las_scale=`), through the [`Spell`] it passes in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Setting {
    /// The output [`Mode`].
    Mode,
    /// The class given to removed points in classify mode.
    Class,
    /// The LAS coordinate step asked for a PLY written as LAS ([`WriteCx::las_scale`]).
    LasScale,
    /// Writing a PLY as LAS even when it rounds by more than the input's own precision
    /// ([`WriteCx::allow_precision_loss`]).
    AllowPrecisionLoss,
}

impl Setting {
    /// The setting's name (`las_scale`): the field of the app's output configuration.
    pub fn name(self) -> &'static str {
        match self {
            Setting::Mode => "mode",
            Setting::Class => "class",
            Setting::LasScale => "las_scale",
            Setting::AllowPrecisionLoss => "allow_precision_loss",
        }
    }
}

/// How the front end spells a [`Setting`] in a message (`Setting::LasScale` →
/// `--las-scale`).
pub type Spell = fn(Setting) -> String;

/// What writing needs from the run: cancellation, progress, the temporary-file registry.
pub struct WriteCx<'a> {
    /// Stops at the next block once requested.
    pub cancel: &'a Cancel,
    /// Counts written records.
    pub progress: &'a dyn Progress,
    /// Where temporary outputs are registered.
    pub temps: &'a Temps,
    /// PLY to LAS/LAZ: write even when rounding to the LAS grid loses more than the
    /// input's own precision (`--allow-precision-loss`).
    pub allow_precision_loss: bool,
    /// PLY to LAS/LAZ/COPC: the LAS coordinate step asked for (`--las-scale`); None:
    /// the finest power of ten that fits the data.
    pub las_scale: Option<f64>,
    /// How the messages spell a setting.
    pub spell: Spell,
}

/// Bytes `--mode score` appends to every LAS record: sieve_shift (f32) and sieve_pass (u8).
pub const SCORE_BYTES: usize = 5;

/// What the engine decided, by global id.
pub struct Decisions<'a> {
    /// State per point, by global id.
    pub state: &'a [PointState],
    /// Last score per point, by global id (empty unless `--mode score`).
    pub score: &'a [f64],
    /// Smoothed coordinates (global frame) for `--mode smooth`.
    pub smoothed: Option<[&'a [f64]; 3]>,
    /// The global origin the smoothed coordinates are relative to.
    pub origin: [f64; 3],
}

impl Decisions<'_> {
    #[inline]
    fn removed(&self, g: usize) -> bool {
        self.state[g].removed_pass().is_some()
    }
    /// sieve_pass: the pass that removed the point, 0 if kept or ignored.
    #[inline]
    fn pass(&self, g: usize) -> u8 {
        self.state[g].removed_pass().unwrap_or(0)
    }
    /// sieve_shift: the last score (0 if the point took no part). Only in score mode.
    #[inline]
    fn score32(&self, g: usize) -> f32 {
        if !self.state[g].takes_part() {
            0.0
        } else {
            self.score[g] as f32
        }
    }
    /// Absolute output coordinates: smoothed if asked and the point took part.
    #[inline]
    fn xyz(&self, g: usize, original: [f64; 3]) -> [f64; 3] {
        match self.smoothed {
            Some(s) if self.state[g].takes_part() => [0, 1, 2].map(|a| s[a][g] + self.origin[a]),
            _ => original,
        }
    }
}

/// Output format, from the extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// LAS.
    Las,
    /// LAZ.
    Laz,
    /// COPC (`.copc.laz`): LAS 1.4 LAZ, point formats 6–8, records by octree node.
    Copc,
    /// PLY (binary little-endian unless the input was a PLY, whose format is kept).
    Ply,
    /// E57 (from E57 inputs only: their scans, poses and fields).
    E57,
}

impl Kind {
    /// The format's name (`--format`).
    pub fn name(self) -> &'static str {
        match self {
            Kind::Las => "las",
            Kind::Laz => "laz",
            Kind::Copc => "copc",
            Kind::Ply => "ply",
            Kind::E57 => "e57",
        }
    }

    /// The file name ending of the format (`.copc.laz` for COPC).
    pub fn suffix(self) -> &'static str {
        match self {
            Kind::Las => ".las",
            Kind::Laz => ".laz",
            Kind::Copc => ".copc.laz",
            Kind::Ply => ".ply",
            Kind::E57 => ".e57",
        }
    }

    /// `name` without its format's ending (`tile.copc.laz` → `tile`, `a.b.las` → `a.b`);
    /// a name without a known ending is kept whole.
    pub fn stem(name: &str) -> &str {
        let lower = name.to_ascii_lowercase();
        for k in [Kind::Copc, Kind::Las, Kind::Laz, Kind::Ply, Kind::E57] {
            let s = k.suffix();
            if lower.ends_with(s) && name.len() > s.len() {
                return &name[..name.len() - s.len()];
            }
        }
        name
    }

    /// The output kind of a path, if its extension is known.
    pub fn of(path: &Path) -> Option<Kind> {
        let name = path.file_name()?.to_string_lossy().to_ascii_lowercase();
        if name.ends_with(".copc.laz") && name.len() > ".copc.laz".len() {
            return Some(Kind::Copc);
        }
        match path
            .extension()?
            .to_string_lossy()
            .to_ascii_lowercase()
            .as_str()
        {
            "las" => Some(Kind::Las),
            "laz" => Some(Kind::Laz),
            "ply" => Some(Kind::Ply),
            "e57" => Some(Kind::E57),
            _ => None,
        }
    }
}

/// What one output came to: its staged file (renamed by the run's commit step), the
/// points written and notes for the user (conversions, dropped faces).
pub struct Written {
    /// The finished temporary file.
    pub staged: Staged,
    /// Points written.
    pub points: u64,
    /// Notes for the user.
    pub notes: Vec<String>,
}

/// One output to write: the input, its first global id, the output path, the mode,
/// the engine's decisions and the run's context (one argument list for every writer).
#[derive(Clone, Copy)]
struct Job<'a> {
    src: &'a Source,
    base: usize,
    out: &'a Path,
    mode: Mode,
    class: u8,
    d: &'a Decisions<'a>,
    cx: &'a WriteCx<'a>,
}

/// Writes the output of one input. `base` is the input's first global id.
pub fn write(
    src: &Source,
    base: usize,
    out: &Path,
    mode: Mode,
    class: u8,
    d: &Decisions,
    cx: &WriteCx,
) -> Result<Written> {
    let kind = Kind::of(out)
        .ok_or_else(|| Error::Config(format!("{}: unknown output format", out.display())))?;
    let job = Job {
        src,
        base,
        out,
        mode,
        class,
        d,
        cx,
    };
    match (src, kind) {
        (Source::Las(l), Kind::Las | Kind::Laz | Kind::Copc) => from_las::las_to_las(&job, l, kind),
        (Source::Las(l), Kind::Ply) => from_las::las_to_ply(&job, l),
        (Source::Ply { .. }, Kind::Ply) => from_ply::ply_to_ply(&job),
        (Source::Ply { .. }, Kind::Las | Kind::Laz | Kind::Copc) => {
            from_ply::ply_to_las(&job, kind)
        }
        (Source::E57(e), Kind::Las | Kind::Laz | Kind::Copc) => e57::e57_to_las(&job, e, kind),
        (Source::E57(e), Kind::Ply) => e57::e57_to_ply(&job, e),
        (Source::E57(e), Kind::E57) => e57_write::e57_to_e57(&job, e),
        (_, Kind::E57) => Err(Error::bad(
            src.path(),
            format!("{}: E57 output takes E57 inputs only", out.display()),
        )),
    }
}

/// Refuses, before any work, an input whose output `out` cannot be written in `mode`: a
/// COPC output of an input whose CRS is given only as GeoTIFF keys (COPC's point formats
/// need WKT, and converting needs a CRS database), or of 2^32 points or more; a score
/// output of a LAS whose `sieve_*` extra bytes cannot be updated in place.
pub fn check_output(src: &Source, out: &Path, mode: Mode, spell: Spell) -> Result<()> {
    if mode == Mode::Score
        && matches!(Kind::of(out), Some(Kind::Las | Kind::Laz | Kind::Copc))
        && let Source::Las(l) = src
        && let Err(m) = extra_bytes::score_fields(l, spell)
    {
        return Err(Error::bad(&l.path, m));
    }
    // A PLY's earlier score fields are rewritten in place, in their own types.
    if mode == Mode::Score
        && Kind::of(out) == Some(Kind::Ply)
        && let Source::Ply { ply: p, .. } = src
    {
        let ty = |n: &str| p.properties.iter().find(|q| q.name == n).map(|q| q.ty);
        let shift_ok =
            ty(SIEVE_SHIFT).is_none_or(|t| matches!(t, ScalarType::F32 | ScalarType::F64));
        let pass_ok =
            ty(SIEVE_PASS).is_none_or(|t| !matches!(t, ScalarType::F32 | ScalarType::F64));
        if !shift_ok || !pass_ok {
            return Err(Error::bad(
                p.path(),
                format!(
                    "its {SIEVE_SHIFT}/{SIEVE_PASS} properties ({}) are not as an earlier \
                     {} score wrote them ({SIEVE_SHIFT} a float, {SIEVE_PASS} an integer): \
                     they cannot hold the scores",
                    [SIEVE_SHIFT, SIEVE_PASS]
                        .iter()
                        .filter_map(|n| ty(n).map(|t| format!("{n} {}", t.ply_name())))
                        .collect::<Vec<_>>()
                        .join(", "),
                    spell(Setting::Mode)
                ),
            ));
        }
    }
    if Kind::of(out) == Some(Kind::E57) && !matches!(src, Source::E57(_)) {
        return Err(Error::bad(
            src.path(),
            format!(
                "{}: E57 output takes E57 inputs only (write .las, .laz, .copc.laz or .ply)",
                out.display()
            ),
        ));
    }
    if Kind::of(out) == Some(Kind::Copc) && src.count() >= u32::MAX as u64 {
        return Err(Error::bad(
            src.path(),
            format!(
                "{} points: a COPC output ({}) holds fewer than 2^32",
                src.count(),
                out.display()
            ),
        ));
    }
    if Kind::of(out) == Some(Kind::Copc)
        && let Source::Las(l) = src
        && copc::crs_of(&l.vlrs, &l.evlrs) == Crs::GeoTiffOnly
    {
        return Err(Error::bad(
            &l.path,
            format!(
                "its CRS is given only as GeoTIFF keys, which COPC (LAS 1.4 point formats \
                 6-8) cannot hold; {} needs a WKT CRS (convert the input first, e.g. \
                 `pdal translate` with a_srs, or write .las/.laz)",
                out.display()
            ),
        ));
    }
    Ok(())
}

/// A LAS-family output: LAS/LAZ streamed to the file, or COPC (the octree is built when
/// it is finished).
enum LasOut {
    Las(LasWriter),
    Copc(CopcWriter),
}

impl LasOut {
    /// Opens `out`: `h` is the header template (record length included for LAS), `fo`
    /// and `rl` the record format and length given to `write`.
    #[allow(clippy::too_many_arguments)]
    fn open(
        kind: Kind,
        out: &Path,
        h: &Header,
        fo: Format,
        rl: usize,
        vlrs: &[Vlr],
        evlrs: &[Vlr],
        temps: &Temps,
    ) -> Result<LasOut> {
        Ok(match kind {
            Kind::Copc => LasOut::Copc(CopcWriter::create(out, h, fo, rl, vlrs, evlrs, temps)?),
            _ => LasOut::Las(LasWriter::with_header(
                out,
                h,
                vlrs,
                evlrs,
                kind == Kind::Laz,
                temps,
            )?),
        })
    }
    #[inline]
    fn write(&mut self, rec: &[u8]) -> Result<()> {
        match self {
            LasOut::Las(w) => w.write(rec),
            LasOut::Copc(w) => w.write(rec),
        }
    }
    fn count(&self) -> u64 {
        match self {
            LasOut::Las(w) => w.count(),
            LasOut::Copc(w) => w.count(),
        }
    }
    fn finish(self, cancel: &Cancel) -> Result<Staged> {
        match self {
            LasOut::Las(w) => w.finish(),
            LasOut::Copc(w) => w.finish(cancel),
        }
    }
}

/// The notes of a COPC output: the point format conversion and a missing CRS.
fn copc_notes(out: &Path, from: Format, to: Format, crs: Crs) -> Vec<String> {
    let mut notes = vec![];
    if from != to {
        notes.push(format!(
            "{}: point format {} converted to COPC point format {} (LAS 1.4 layout; {})",
            out.display(),
            from.0,
            to.0,
            match from.0 {
                0 | 2 => "GPS time 0",
                4 | 5 | 9 | 10 => "waveform packets dropped",
                _ => "all fields kept",
            }
        ));
    }
    if crs == Crs::None {
        notes.push(format!(
            "{}: the input has no CRS, so the COPC file has none",
            out.display()
        ));
    }
    notes
}

/// The one record loop of every writer: streams the input's records in order and hands
/// each one the mode writes to `emit(global id, removed, record)` (remove mode skips the
/// removed points). `progress`: count the records (the writing pass, not a pre-pass).
fn each_written(
    src: &Source,
    base: usize,
    mode: Mode,
    d: &Decisions,
    cx: &WriteCx,
    progress: bool,
    mut emit: impl FnMut(usize, bool, &[u8]) -> Result<()>,
) -> Result<()> {
    let rl = src.record_len();
    src.for_each_block(|first, block| {
        cx.cancel.check()?;
        if progress {
            cx.progress.inc((block.len() / rl) as u64);
        }
        for (r, rec) in block.chunks_exact(rl).enumerate() {
            let g = base + first as usize + r;
            let removed = d.removed(g);
            if mode == Mode::Remove && removed {
                continue;
            }
            emit(g, removed, rec)?;
        }
        Ok(())
    })
}

/// The note when an input carries an earlier run's score fields and the mode is not
/// `score`: they are written as 0, never left with the earlier run's values.
fn stale_score_note(out: &Path, spell: Spell) -> String {
    format!(
        "{}: the input has {SIEVE_SHIFT}/{SIEVE_PASS} fields from an earlier run; they are \
         written as 0 (only {} score fills them)",
        out.display(),
        spell(Setting::Mode)
    )
}

fn quantise(v: f64, scale: f64, offset: f64) -> i32 {
    ((v - offset) / scale)
        .round()
        .clamp(i32::MIN as f64, i32::MAX as f64) as i32
}

/// A conversion to LAS writes point format 0 or 2, whose class field holds 0–31 (COPC's
/// format 6/7 holds any): refused before any work for a larger classify class. `from`
/// names the input format in the message.
fn check_conversion_class(job: &Job, kind: Kind, from: &str) -> Result<()> {
    if job.mode == Mode::Classify && job.class > 31 && kind != Kind::Copc {
        return Err(Error::Config(format!(
            "{} {}: {from} converts to LAS point format 0/2, classes 0-31",
            (job.cx.spell)(Setting::Class),
            job.class
        )));
    }
    Ok(())
}

/// The head every converted LAS record shares: the position `q` quantised to `g`, one
/// return of one, the class (`job`'s for a removed point in classify mode, else `own`)
/// and the withheld flag of a removed point in withheld mode. `rec` is zeroed first.
#[inline]
#[allow(clippy::too_many_arguments)]
fn converted_head(
    lf: Format,
    rec: &mut [u8],
    job: &Job,
    g: &LasGrid,
    q: [f64; 3],
    removed: bool,
    own: u8,
) {
    rec.fill(0);
    lf.set_xyz(rec, [0, 1, 2].map(|a| quantise(q[a], g.scale, g.offset[a])));
    rec[14] = 1 | (1 << 3);
    let c = if job.mode == Mode::Classify && removed {
        job.class
    } else {
        own
    };
    lf.set_class(rec, c);
    if job.mode == Mode::Withheld && removed {
        lf.set_withheld(rec);
    }
}

/// The LAS grid of a conversion: the bounds of the points written (remove mode: the kept
/// ones; smooth mode: their smoothed positions), the step and the offset.
struct LasGrid {
    lo: [f64; 3],
    hi: [f64; 3],
    scale: f64,
    offset: [f64; 3],
}

/// The grid of the points `job` writes: the step asked for (refused when the extent
/// needs more than 2^31 of them), or the finest power of ten that keeps the extent within
/// 2³⁰ steps (at least 1e-9); the offset is the minimum corner floored to a step.
fn las_grid(job: &Job) -> Result<LasGrid> {
    let Job {
        src,
        base,
        out,
        mode,
        d,
        cx,
        ..
    } = *job;
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    each_written(src, base, mode, d, cx, false, |g, _, rec| {
        let q = d.xyz(g, src.xyz(rec));
        for a in 0..3 {
            lo[a] = lo[a].min(q[a]);
            hi[a] = hi[a].max(q[a]);
        }
        Ok(())
    })?;
    if lo[0] > hi[0] {
        lo = [0.0; 3];
        hi = [0.0; 3];
    }
    let extent = (0..3).map(|a| hi[a] - lo[a]).fold(0.0f64, f64::max);
    let scale = match cx.las_scale {
        // Quantised from the minimum corner: 0..=extent/s must fit LAS's i32 (+1: the
        // offset is floored to a step, which can add one).
        Some(s) if extent / s + 1.0 >= i32::MAX as f64 => {
            return Err(Error::Config(format!(
                "{}: {} {s:e} is too fine for {}: its extent of {extent:.6} needs more \
                 than 2^31 steps (LAS coordinates are 32-bit integers)",
                out.display(),
                (cx.spell)(Setting::LasScale),
                src.path().display()
            )));
        }
        Some(s) => s,
        None => {
            let mut scale = 1e-9f64;
            while extent / scale > (1u64 << 30) as f64 {
                scale *= 10.0;
            }
            scale
        }
    };
    let offset = lo.map(|v| {
        if v.is_finite() {
            (v / scale).floor() * scale
        } else {
            0.0
        }
    });
    Ok(LasGrid {
        lo,
        hi,
        scale,
        offset,
    })
}

/// The LAS 1.2 header of a conversion (a PLY or E57 input) to the grid `g`, and in score mode the extra-bytes VLR of the
/// two score fields.
fn las_header(mode: Mode, fmt: las::Format, g: &LasGrid) -> (Header, Vec<Vlr>) {
    let mut h = las::new_header(fmt.0, [g.scale; 3], g.offset);
    let mut vlrs = vec![];
    if mode == Mode::Score {
        h.record_len += SCORE_BYTES as u16;
        las::raw::put(
            &mut h.raw,
            las::raw::at::RECORD_LEN,
            &h.record_len.to_le_bytes(),
        );
        let payload: Vec<u8> = extra_bytes::score_descriptors().concat();
        vlrs.push(las::make_vlr(
            "LASF_Spec",
            4,
            "Extra Bytes Record",
            &payload,
        ));
    }
    (h, vlrs)
}

/// How many records of this input the output holds.
fn output_count(src: &Source, base: usize, mode: Mode, d: &Decisions) -> u64 {
    let n = src.count() as usize;
    if mode == Mode::Remove {
        (base..base + n).filter(|&g| !d.removed(g)).count() as u64
    } else {
        n as u64
    }
}

fn find<'a>(props: &'a [Property], names: &[&str]) -> Option<&'a Property> {
    props.iter().find(|p| names.contains(&p.name.as_str()))
}

/// Writes a PLY through a [`Staged`] temporary file. Errors name the output.
struct PlyOut {
    w: Option<PlyWriter>,
    staged: Option<Staged>,
    path: std::path::PathBuf,
}

impl PlyOut {
    fn create(
        path: &Path,
        format: PlyFormat,
        props: &[Property],
        elements: &[OutElement],
        comments: &[String],
        info: &[String],
        temps: &Temps,
    ) -> Result<PlyOut> {
        las::check_output(path)?;
        let (staged, file) = Staged::create(path, temps)?;
        let w = PlyWriter::create_elements(file, format, props, elements, comments, info)
            .map_err(|m| Error::io(path, std::io::Error::other(m.to_string())))?;
        Ok(PlyOut {
            w: Some(w),
            staged: Some(staged),
            path: path.to_path_buf(),
        })
    }
    /// A conversion's PLY: one binary little-endian vertex element of the fields `names`
    /// laid out in order, `count` vertices; with its layout and record length.
    fn vertices(
        path: &Path,
        src: &Source,
        names: &[(String, ScalarType)],
        count: u64,
        temps: &Temps,
    ) -> Result<(Vec<Property>, usize, PlyOut)> {
        let refs: Vec<(&str, ScalarType)> = names.iter().map(|(n, t)| (n.as_str(), *t)).collect();
        let props = crate::ply::layout(&refs);
        let record: usize = props.iter().map(|q| q.ty.size()).sum();
        let w = PlyOut::create(
            path,
            PlyFormat::BinaryLittleEndian,
            &props,
            &[OutElement {
                name: "vertex".into(),
                count,
                decl: None,
            }],
            &[format!("converted from {} by pointsieve", src.describe())],
            &[],
            temps,
        )?;
        Ok((props, record, w))
    }
    fn err(&self, m: PlyError) -> Error {
        Error::io(&self.path, std::io::Error::other(m.to_string()))
    }
    fn vertex(&mut self, rec: &[u8]) -> Result<()> {
        let r = self
            .w
            .as_mut()
            .expect("writer used after finish")
            .write_vertex(rec);
        r.map_err(|m| self.err(m))
    }
    fn raw(&mut self, rec: &[u8]) -> Result<()> {
        let r = self
            .w
            .as_mut()
            .expect("writer used after finish")
            .write_raw(rec);
        r.map_err(|m| self.err(m))
    }
    fn finish(mut self) -> Result<Staged> {
        let w = self.w.take().expect("finish once");
        w.finish().map_err(|m| self.err(m))?;
        Ok(self.staged.take().expect("finish once"))
    }
}

/// Properties a mode adds to a PLY: classification (classify, if absent) and the score
/// fields (score, those not already there from an earlier run).
fn mode_props(
    mut props: Vec<(String, ScalarType)>,
    mode: Mode,
    spell: Spell,
) -> Result<Vec<(String, ScalarType)>> {
    let has = |props: &[(String, ScalarType)], n: &str| props.iter().any(|p| p.0 == n);
    match mode {
        Mode::Classify if !has(&props, "classification") && !has(&props, "class") => {
            props.push(("classification".into(), ScalarType::U8));
        }
        Mode::Score => {
            if !has(&props, SIEVE_SHIFT) {
                props.push((SIEVE_SHIFT.into(), ScalarType::F32));
            }
            if !has(&props, SIEVE_PASS) {
                props.push((SIEVE_PASS.into(), ScalarType::U8));
            }
        }
        Mode::Withheld => {
            return Err(Error::Config(format!(
                "{} withheld needs LAS/LAZ output (PLY has no withheld flag)",
                spell(Setting::Mode)
            )));
        }
        _ => {}
    }
    Ok(props)
}

/// Streams the raw records of a PLY element into `f`, carrying `f`'s errors through.
fn each_raw(
    p: &crate::ply::PlyInput,
    path: &Path,
    elem: usize,
    cx: &WriteCx,
    mut f: impl FnMut(u64, &[u8]) -> Result<()>,
) -> Result<()> {
    let mut inner: Option<Error> = None;
    let r = p.for_each_raw(elem, |i, rec| {
        let step = if i % 4096 == 0 {
            cx.cancel.check()
        } else {
            Ok(())
        };
        step.and_then(|_| f(i, rec)).map_err(|e| {
            inner = Some(e);
            String::from("stopped")
        })
    });
    match (r, inner) {
        (_, Some(e)) => Err(e),
        (Err(m), None) => Err(Error::bad(path, m.to_string())),
        (Ok(()), None) => Ok(()),
    }
}
