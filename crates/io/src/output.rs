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

use crate::copc::{self, CopcWriter, Crs};
use crate::extra_bytes::{self, SIEVE_PASS, SIEVE_SHIFT};
use crate::las::{self, Format, Header, LasInput, LasWriter, Vlr};
use crate::ply::{
    OutElement, PlyError, PlyFormat, PlyWriter, Property, ScalarType, get, layout, put,
};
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
        (Source::Las(l), Kind::Las | Kind::Laz | Kind::Copc) => las_to_las(&job, l, kind),
        (Source::Las(l), Kind::Ply) => las_to_ply(&job, l),
        (Source::Ply(..), Kind::Ply) => ply_to_ply(&job),
        (Source::Ply(..), Kind::Las | Kind::Laz | Kind::Copc) => ply_to_las(&job, kind),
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
        && let Source::Ply(p, path, _) = src
    {
        let ty = |n: &str| p.properties.iter().find(|q| q.name == n).map(|q| q.ty);
        let shift_ok =
            ty(SIEVE_SHIFT).is_none_or(|t| matches!(t, ScalarType::F32 | ScalarType::F64));
        let pass_ok =
            ty(SIEVE_PASS).is_none_or(|t| !matches!(t, ScalarType::F32 | ScalarType::F64));
        if !shift_ok || !pass_ok {
            return Err(Error::bad(
                path,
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

fn las_to_las(job: &Job, inp: &LasInput, kind: Kind) -> Result<Written> {
    let Job {
        src,
        base,
        out,
        mode,
        class,
        d,
        cx,
    } = *job;
    let h = &inp.header;
    let f = h.format;
    let rl = h.record_len as usize;
    // An earlier score run's fields are reused in place (score mode) or zeroed.
    let earlier = match extra_bytes::score_fields(inp, cx.spell) {
        Ok(at) => at,
        Err(m) if mode == Mode::Score => return Err(Error::bad(&inp.path, m)),
        Err(_) => None,
    };
    // COPC: every record converted to point format 6-8 first, then patched.
    let conv = (kind == Kind::Copc).then(|| copc::Convert::new(f, h.record_len));
    let fo = conv.map_or(f, |c| c.to());
    let rl_conv = conv.map_or(rl, |c| c.out_len());
    let (mut w, at) = match (mode, earlier) {
        (Mode::Score, None) => {
            let mut hs = h.clone();
            hs.record_len += SCORE_BYTES as u16;
            let vlrs = las::vlrs_with_extra_bytes(inp, &extra_bytes::score_descriptors());
            let w = LasOut::open(
                kind,
                out,
                &hs,
                fo,
                rl_conv + SCORE_BYTES,
                &vlrs,
                &inp.evlrs,
                cx.temps,
            )?;
            (
                w,
                Some(extra_bytes::ScoreAt {
                    shift: rl_conv,
                    pass: rl_conv + 4,
                }),
            )
        }
        (_, at) => {
            let w = LasOut::open(kind, out, h, fo, rl_conv, &inp.vlrs, &inp.evlrs, cx.temps)?;
            let moved = |a: extra_bytes::ScoreAt| match conv {
                Some(c) => extra_bytes::ScoreAt {
                    shift: c.extra_at(a.shift),
                    pass: c.extra_at(a.pass),
                },
                None => a,
            };
            (w, at.map(moved))
        }
    };
    let rl_out = if mode == Mode::Score && earlier.is_none() {
        rl_conv + SCORE_BYTES
    } else {
        rl_conv
    };
    let mut buf = vec![0u8; rl_out];
    each_written(src, base, mode, d, cx, true, |g, removed, rec| {
        let touched = match mode {
            Mode::Classify | Mode::Withheld => removed,
            Mode::Smooth => d.state[g].takes_part(),
            Mode::Score => true,
            Mode::Remove => false,
        } || at.is_some();
        if !touched && conv.is_none() {
            return w.write(rec);
        }
        let b = &mut buf[..];
        match &conv {
            Some(c) => c.apply(rec, &mut b[..rl_conv]),
            None => b[..rl].copy_from_slice(rec),
        }
        match mode {
            Mode::Classify if removed => fo.set_class(b, class),
            Mode::Withheld if removed => fo.set_withheld(b),
            Mode::Smooth if d.state[g].takes_part() => {
                let v = f.xyz(rec);
                let orig = [0, 1, 2].map(|a| v[a] as f64 * h.scale[a] + h.offset[a]);
                let p = d.xyz(g, orig);
                fo.set_xyz(
                    b,
                    [0, 1, 2].map(|a| quantise(p[a], h.scale[a], h.offset[a])),
                );
            }
            _ => {}
        }
        if let Some(at) = at {
            let (s, p) = if mode == Mode::Score {
                (d.score32(g), d.pass(g))
            } else {
                (0.0, 0)
            };
            b[at.shift..at.shift + 4].copy_from_slice(&s.to_le_bytes());
            b[at.pass] = p;
        }
        w.write(b)
    })?;
    let points = w.count();
    let staged = w.finish(cx.cancel)?;
    let mut notes = match conv {
        Some(c) => copc_notes(out, f, c.to(), copc::crs_of(&inp.vlrs, &inp.evlrs)),
        None => vec![],
    };
    if earlier.is_some() && mode != Mode::Score {
        notes.push(stale_score_note(out, cx.spell));
    }
    Ok(Written {
        staged,
        points,
        notes,
    })
}

#[inline]
fn quantise(v: f64, scale: f64, offset: f64) -> i32 {
    ((v - offset) / scale)
        .round()
        .clamp(i32::MIN as f64, i32::MAX as f64) as i32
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

fn ply_to_ply(job: &Job) -> Result<Written> {
    let Job {
        src,
        base,
        out,
        mode,
        class,
        d,
        cx,
    } = *job;
    let Source::Ply(p, _, _) = src else {
        unreachable!()
    };
    let names: Vec<(String, ScalarType)> = p
        .properties
        .iter()
        .map(|q| (q.name.clone(), q.ty))
        .collect();
    let names = mode_props(names, mode, cx.spell)?;
    let refs: Vec<(&str, ScalarType)> = names.iter().map(|(n, t)| (n.as_str(), *t)).collect();
    let props = layout(&refs);
    let rl_in = p.record_len;
    let rl_out: usize = props.iter().map(|q| q.ty.size()).sum();
    let n_out = output_count(src, base, mode, d);
    let n_v = p.vertex_count as usize;
    // In remove mode, records that refer to a removed vertex (faces, edges) are
    // dropped and the others renumbered: counted here, before the header is written.
    let remap: Option<Vec<u64>> = (mode == Mode::Remove).then(|| {
        let mut next = 0u64;
        (0..n_v)
            .map(|v| {
                if d.removed(base + v) {
                    u64::MAX
                } else {
                    next += 1;
                    next - 1
                }
            })
            .collect()
    });
    // (element, records kept, records dropped) of each element renumbered.
    let mut kept: Vec<(usize, u64, u64)> = Vec::new();
    // Face indices are checked in every mode (one decoder for them) and, in remove
    // mode, the faces that lost a vertex counted.
    let (mut keep_faces, mut lost_faces) = (0u64, 0u64);
    p.for_each_face(|idx| {
        if remap
            .as_ref()
            .is_some_and(|m| idx.iter().any(|&v| m[v as usize] == u64::MAX))
        {
            lost_faces += 1;
        } else {
            keep_faces += 1;
        }
        Ok(())
    })
    .map_err(|m| Error::bad(src.path(), m.to_string()))?;
    if let Some(m) = &remap {
        if let Some(fe) = p.face_element() {
            kept.push((fe, keep_faces, lost_faces));
        }
        // The other elements that refer to vertices: every index checked, and the
        // records that will be dropped (edges that lost a vertex) counted.
        let mut scratch = Vec::new();
        for e in p.ref_elements().filter(|&e| p.face_element() != Some(e)) {
            let (mut keep, mut lost) = (0u64, 0u64);
            each_raw(p, src.path(), e, cx, |i, rec| {
                match p.remap_record(e, rec, m, &mut scratch) {
                    Ok(true) => keep += 1,
                    Ok(false) => lost += 1,
                    Err(msg) => {
                        let name = crate::ply::clip(p.element_name(e));
                        return Err(Error::bad(src.path(), format!("{name} {i}: {msg}")));
                    }
                }
                Ok(())
            })?;
            kept.push((e, keep, lost));
        }
    }
    // Every element of the input, in order, with its properties and types.
    let counts: Vec<(usize, u64)> = kept.iter().map(|&(e, k, _)| (e, k)).collect();
    let elements = p.out_elements(n_out, &counts);
    let mut w = PlyOut::create(
        out,
        p.format,
        &props,
        &elements,
        &p.comments,
        &p.obj_info,
        cx.temps,
    )?;
    let xyz = [
        find(&props, &["x"]),
        find(&props, &["y"]),
        find(&props, &["z"]),
    ];
    let cls = find(&props, &["classification", "class"]).cloned();
    let (sh, ps) = (
        find(&props, &[SIEVE_SHIFT]).cloned(),
        find(&props, &[SIEVE_PASS]).cloned(),
    );
    let earlier = [SIEVE_SHIFT, SIEVE_PASS]
        .iter()
        .any(|n| find(&p.properties, &[n]).is_some());
    let mut buf = vec![0u8; rl_out];
    let mut face = Vec::new();
    for e in 0..p.element_len() {
        if e != p.vertex_element() {
            let remap = remap.as_ref().filter(|_| kept.iter().any(|k| k.0 == e));
            each_raw(p, src.path(), e, cx, |_, rec| match remap {
                Some(m) => {
                    if p.remap_record(e, rec, m, &mut face)
                        .map_err(|m| Error::bad(src.path(), m.to_string()))?
                    {
                        w.raw(&face)?;
                    }
                    Ok(())
                }
                None => w.raw(rec),
            })?;
            continue;
        }
        each_written(src, base, mode, d, cx, true, |g, removed, rec| {
            buf[..rl_in].copy_from_slice(rec);
            buf[rl_in..].fill(0);
            if mode == Mode::Classify
                && let Some(c) = &cls
                && removed
            {
                put(&mut buf, c, class as f64);
            }
            if mode == Mode::Smooth {
                let q = d.xyz(g, src.xyz(rec));
                for a in 0..3 {
                    put(&mut buf, xyz[a].expect("x, y, z checked on open"), q[a]);
                }
            }
            // Score mode fills the fields; other modes zero an earlier run's.
            let (s, pp) = if mode == Mode::Score {
                (d.score32(g) as f64, d.pass(g) as f64)
            } else {
                (0.0, 0.0)
            };
            if let Some(q) = &sh {
                put(&mut buf, q, s);
            }
            if let Some(q) = &ps {
                put(&mut buf, q, pp);
            }
            w.vertex(&buf)
        })?;
    }
    let staged = w.finish()?;
    let mut notes = vec![];
    for &(e, _, dropped) in &kept {
        if dropped == 0 {
            continue;
        }
        let what = if p.face_element() == Some(e) {
            "faces".to_string()
        } else {
            let name = crate::ply::clip(p.element_name(e));
            format!("'{name}' records")
        };
        notes.push(format!(
            "{}: dropped {dropped} {what} that lost a vertex",
            out.display()
        ));
    }
    if earlier && mode != Mode::Score {
        notes.push(stale_score_note(out, cx.spell));
    }
    Ok(Written {
        staged,
        points: n_out,
        notes,
    })
}

fn las_to_ply(job: &Job, inp: &LasInput) -> Result<Written> {
    let Job {
        src,
        base,
        out,
        mode,
        class,
        d,
        cx,
    } = *job;
    let h = &inp.header;
    let f = h.format;
    let gps = matches!(f.0, 1 | 3 | 4 | 5 | 6 | 7 | 8 | 9 | 10);
    let rgb = matches!(f.0, 2 | 3 | 5 | 7 | 8 | 10);
    let mut names: Vec<(String, ScalarType)> = vec![
        ("x".into(), ScalarType::F64),
        ("y".into(), ScalarType::F64),
        ("z".into(), ScalarType::F64),
        ("intensity".into(), ScalarType::U16),
        ("return_number".into(), ScalarType::U8),
        ("number_of_returns".into(), ScalarType::U8),
        ("classification".into(), ScalarType::U8),
    ];
    if gps {
        names.push(("gps_time".into(), ScalarType::F64));
    }
    if rgb {
        for c in ["red", "green", "blue"] {
            names.push((c.into(), ScalarType::U16));
        }
    }
    let names = mode_props(names, mode, cx.spell)?;
    let refs: Vec<(&str, ScalarType)> = names.iter().map(|(n, t)| (n.as_str(), *t)).collect();
    let props = layout(&refs);
    let rl_out: usize = props.iter().map(|q| q.ty.size()).sum();
    let n_out = output_count(src, base, mode, d);
    let mut w = PlyOut::create(
        out,
        PlyFormat::BinaryLittleEndian,
        &props,
        &[OutElement {
            name: "vertex".into(),
            count: n_out,
            decl: None,
        }],
        &[format!("converted from {} by pointsieve", src.describe())],
        &[],
        cx.temps,
    )?;
    let gps_at = if f.extended() { 22 } else { 20 };
    let rgb_at = match f.0 {
        2 => 20,
        3 | 5 => 28,
        7 | 8 | 10 => 30,
        _ => 0,
    };
    let by = |n: &str| find(&props, &[n]).cloned();
    let (sh, ps) = (by(SIEVE_SHIFT), by(SIEVE_PASS));
    let mut buf = vec![0u8; rl_out];
    each_written(src, base, mode, d, cx, true, |g, removed, rec| {
        let q = d.xyz(g, src.xyz(rec));
        let mut o = 0;
        for v in q {
            buf[o..o + 8].copy_from_slice(&v.to_le_bytes());
            o += 8;
        }
        buf[o..o + 2].copy_from_slice(&rec[12..14]);
        o += 2;
        buf[o] = f.return_number(rec);
        buf[o + 1] = if f.extended() {
            rec[14] >> 4
        } else {
            (rec[14] >> 3) & 7
        };
        buf[o + 2] = if mode == Mode::Classify && removed {
            class
        } else {
            f.class(rec)
        };
        o += 3;
        if gps {
            buf[o..o + 8].copy_from_slice(&rec[gps_at..gps_at + 8]);
            o += 8;
        }
        if rgb {
            buf[o..o + 6].copy_from_slice(&rec[rgb_at..rgb_at + 6]);
        }
        if let (Some(s), Some(pp)) = (&sh, &ps) {
            put(&mut buf, s, d.score32(g) as f64);
            put(&mut buf, pp, d.pass(g) as f64);
        }
        w.vertex(&buf)
    })?;
    let staged = w.finish()?;
    let mut notes = vec![format!(
        "{}: LAS converted to PLY (x, y, z as double; intensity, returns, class{}{})",
        out.display(),
        if gps { ", GPS time" } else { "" },
        if rgb { ", colour" } else { "" }
    )];
    // PLY has no place for a CRS: say so rather than lose it silently.
    if crate::copc::crs_of(&inp.vlrs, &inp.evlrs) != Crs::None {
        notes.push(format!(
            "{}: PLY has no coordinate reference system: the input's CRS is not carried over",
            out.display()
        ));
    }
    Ok(Written {
        staged,
        points: n_out,
        notes,
    })
}

/// One unit in the last place of `v` (its magnitude) in a float of `mantissa` bits.
fn ulp(v: f64, mantissa: i32) -> f64 {
    let m = v.abs().max(f64::MIN_POSITIVE);
    2f64.powi(m.log2().floor() as i32 - mantissa)
}

/// The precision of a PLY coordinate type at magnitude `m`: half a step of the type
/// there (integers: 0.5; f32, f64: half an ulp).
fn type_precision(ty: ScalarType, m: f64) -> f64 {
    match ty {
        ScalarType::F32 => 0.5 * ulp(m, 23),
        ScalarType::F64 => 0.5 * ulp(m, 52),
        _ => 0.5,
    }
}

fn ply_to_las(job: &Job, kind: Kind) -> Result<Written> {
    let Job {
        src,
        base,
        out,
        mode,
        class,
        d,
        cx,
    } = *job;
    let Source::Ply(p, _, class_at) = src else {
        unreachable!()
    };
    if mode == Mode::Classify && class > 31 && kind != Kind::Copc {
        return Err(Error::Config(format!(
            "{} {class}: PLY converts to LAS point format 0/2, classes 0-31",
            (cx.spell)(Setting::Class)
        )));
    }
    // Bounds of the points written (remove mode: the kept ones; smooth mode: their
    // smoothed positions), to pick the scale and offset.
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
    // The step asked for, or the finest power of ten that keeps the extent within 2³⁰
    // steps (at least 1e-9).
    let scale = match cx.las_scale {
        Some(s) => {
            // Quantised from the minimum corner: 0..=extent/s must fit LAS's i32.
            // (+1: the offset is floored to a step, which can add one.)
            if extent / s + 1.0 >= i32::MAX as f64 {
                return Err(Error::Config(format!(
                    "{}: {} {s:e} is too fine for {}: its extent of {extent:.6} \
                     needs more than 2^31 steps (LAS coordinates are 32-bit integers)",
                    out.display(),
                    (cx.spell)(Setting::LasScale),
                    src.path().display()
                )));
            }
            s
        }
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
    // The largest rounding error, before anything is written, against the input's own
    // precision: half a step of its coordinate type at the largest magnitude written,
    // plus a few f64 ulps for the arithmetic of the conversion itself.
    let mut err = [0.0f64; 3];
    each_written(src, base, mode, d, cx, false, |g, _, rec| {
        let q = d.xyz(g, src.xyz(rec));
        for a in 0..3 {
            let back = quantise(q[a], scale, offset[a]) as f64 * scale + offset[a];
            err[a] = err[a].max((back - q[a]).abs());
        }
        Ok(())
    })?;
    let types = p.coordinate_types();
    let mut worst: Option<(usize, f64)> = None;
    let mut ratio = 1.0;
    for a in 0..3 {
        let m = lo[a].abs().max(hi[a].abs());
        let allowed = type_precision(types[a], m) + 8.0 * ulp(m, 52);
        if err[a] / allowed > ratio {
            ratio = err[a] / allowed;
            worst = Some((a, allowed));
        }
    }
    let max_err = err.iter().fold(0.0f64, |m, &e| m.max(e));
    // A step the user chose is taken with its rounding (reported in the note).
    if let Some((a, allowed)) = worst
        && !cx.allow_precision_loss
        && cx.las_scale.is_none()
    {
        return Err(Error::Config(format!(
            "{}: converting {} to LAS at scale {scale:e} would round {} by up to {:.3e}, more \
             than the input's own precision ({:.3e}: half a step of its {} coordinates at \
             {:.6e}); nothing written ({} to write it anyway)",
            out.display(),
            src.path().display(),
            ["x", "y", "z"][a],
            err[a],
            allowed,
            types[a].ply_name(),
            lo[a].abs().max(hi[a].abs()),
            (cx.spell)(Setting::AllowPrecisionLoss)
        )));
    }
    let rgb = ["red", "green", "blue"].map(|n| find(&p.properties, &[n]).cloned());
    let has_rgb = rgb.iter().all(|c| c.is_some());
    let intensity = find(&p.properties, &["intensity", "scalar_intensity"]).cloned();
    let fmt = if has_rgb { 2 } else { 0 };
    let mut h = las::new_header(fmt, [scale; 3], offset);
    let mut vlrs = vec![];
    if mode == Mode::Score {
        h.record_len += SCORE_BYTES as u16;
        h.raw[105..107].copy_from_slice(&h.record_len.to_le_bytes());
        let payload: Vec<u8> = extra_bytes::score_descriptors().concat();
        vlrs.push(las::make_vlr(
            "LASF_Spec",
            4,
            "Extra Bytes Record",
            &payload,
        ));
    }
    let conv = (kind == Kind::Copc).then(|| copc::Convert::new(las::Format(fmt), h.record_len));
    let (fo, rl_w) = conv.map_or((las::Format(fmt), h.record_len as usize), |c| {
        (c.to(), c.out_len())
    });
    let mut w = LasOut::open(kind, out, &h, fo, rl_w, &vlrs, &[], cx.temps)?;
    let mut crec = vec![0u8; rl_w];
    let rgb_max = rgb
        .iter()
        .flatten()
        .map(|c| if c.ty == ScalarType::U8 { 257.0 } else { 1.0 })
        .next()
        .unwrap_or(1.0);
    let lf = las::Format(fmt);
    let mut rec = vec![0u8; h.record_len as usize];
    each_written(src, base, mode, d, cx, true, |g, removed, v| {
        rec.fill(0);
        let q = d.xyz(g, src.xyz(v));
        lf.set_xyz(
            &mut rec,
            [0, 1, 2].map(|a| quantise(q[a], scale, offset[a])),
        );
        if let Some(i) = &intensity {
            rec[12..14]
                .copy_from_slice(&(get(v, i).round().clamp(0.0, 65535.0) as u16).to_le_bytes());
        }
        rec[14] = 1 | (1 << 3);
        let c = class_at.map(|o| v[o]).unwrap_or(0);
        lf.set_class(
            &mut rec,
            if mode == Mode::Classify && removed {
                class
            } else {
                c
            },
        );
        if mode == Mode::Withheld && removed {
            lf.set_withheld(&mut rec);
        }
        if has_rgb {
            for (k, c) in rgb.iter().enumerate() {
                let val = (get(v, c.as_ref().unwrap()) * rgb_max)
                    .round()
                    .clamp(0.0, 65535.0) as u16;
                rec[20 + 2 * k..22 + 2 * k].copy_from_slice(&val.to_le_bytes());
            }
        }
        if mode == Mode::Score {
            let at = h.record_len as usize - SCORE_BYTES;
            rec[at..at + 4].copy_from_slice(&d.score32(g).to_le_bytes());
            rec[at + 4] = d.pass(g);
        }
        match &conv {
            Some(c) => {
                c.apply(&rec, &mut crec);
                if mode == Mode::Classify && removed {
                    fo.set_class(&mut crec, class);
                }
                w.write(&crec)
            }
            None => w.write(&rec),
        }
    })?;
    let points = w.count();
    let staged = w.finish(cx.cancel)?;
    let target = match conv {
        Some(c) => format!("COPC (LAS 1.4) point format {}", c.to().0),
        None => format!("LAS 1.2 point format {fmt}"),
    };
    let mut notes = vec![format!(
        "{}: PLY converted to {target}: scale {scale:e}, offset [{:.6}, {:.6}, {:.6}] ({}); largest rounding error {max_err:.3e}{}",
        out.display(),
        offset[0],
        offset[1],
        offset[2],
        if cx.las_scale.is_some() {
            format!(
                "scale from {}, offset picked from the data written",
                (cx.spell)(Setting::LasScale)
            )
        } else {
            "picked from the data written".to_string()
        },
        match (worst.is_some(), cx.las_scale.is_some()) {
            (true, true) => format!(
                ", more than the input's own precision ({})",
                (cx.spell)(Setting::LasScale)
            ),
            (true, false) => format!(
                ", more than the input's own precision ({})",
                (cx.spell)(Setting::AllowPrecisionLoss)
            ),
            _ => String::new(),
        }
    )];
    if kind == Kind::Copc {
        notes.push(format!(
            "{}: PLY has no CRS, so the COPC file has none",
            out.display()
        ));
    }
    Ok(Written {
        staged,
        points,
        notes,
    })
}
