//! LAS/LAZ inputs written as LAS, LAZ or COPC (each record's bytes copied and patched
//! where the mode says) or converted to PLY (the common fields as typed properties).

use super::{
    Job, Kind, LasOut, Mode, SCORE_BYTES, Written, copc_notes, each_written, find, mode_props,
    output_count, quantise, stale_score_note,
};
use crate::copc::{self, Crs};
use crate::extra_bytes::{self, SIEVE_PASS, SIEVE_SHIFT, ScoreAt};
use crate::las::{self, Format, Header, LasInput};
use crate::ply::{ScalarType, put};
use pointsieve_core::{Error, Result};

/// LAS to LAS, LAZ or COPC: records copied, patched where the mode changes them.
pub(super) fn las_to_las(job: &Job, inp: &LasInput, kind: Kind) -> Result<Written> {
    let (out, mode, d, cx) = (job.out, job.mode, job.d, job.cx);
    // An earlier score run's fields are reused in place (score mode) or zeroed.
    let earlier = match extra_bytes::score_fields(inp, cx.spell) {
        Ok(at) => at,
        Err(m) if mode == Mode::Score => return Err(Error::bad(&inp.path, m)),
        Err(_) => None,
    };
    let patch = Patch::new(job, &inp.header, kind, earlier);
    let mut w = open_las_out(job, inp, kind, &patch)?;
    let mut buf = vec![0u8; patch.rl_out];
    each_written(job.src, job.base, mode, d, cx, true, |g, removed, rec| {
        if !patch.touches(job, g, removed) {
            return w.write(rec);
        }
        patch.apply(job, g, removed, rec, &mut buf);
        w.write(&buf)
    })?;
    let points = w.count();
    let staged = w.finish(cx.cancel)?;
    let mut notes = match patch.conv {
        Some(c) => copc_notes(out, patch.f, c.to(), copc::crs_of(&inp.vlrs, &inp.evlrs)),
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

/// How each input record becomes an output record: the COPC conversion (if any), the
/// record lengths, and where the score fields go.
struct Patch<'a> {
    h: &'a Header,
    /// The input's point format, and the output's (6–8 for COPC).
    f: Format,
    fo: Format,
    conv: Option<copc::Convert>,
    /// Input record length, after conversion, and written.
    rl: usize,
    rl_conv: usize,
    rl_out: usize,
    /// Where the score fields are written: appended (a score run on a file without them)
    /// or the earlier run's, moved by the conversion.
    at: Option<ScoreAt>,
    /// Score mode appends the fields to a file that has none.
    appends: bool,
}

impl<'a> Patch<'a> {
    fn new(job: &Job, h: &'a Header, kind: Kind, earlier: Option<ScoreAt>) -> Patch<'a> {
        let f = h.format;
        let rl = h.record_len as usize;
        // COPC: every record converted to point format 6-8 first, then patched.
        let conv = (kind == Kind::Copc).then(|| copc::Convert::new(f, h.record_len));
        let rl_conv = conv.map_or(rl, |c| c.out_len());
        let appends = job.mode == Mode::Score && earlier.is_none();
        let at = if appends {
            Some(ScoreAt {
                shift: rl_conv,
                pass: rl_conv + 4,
            })
        } else {
            earlier.map(|a| match conv {
                Some(c) => ScoreAt {
                    shift: c.extra_at(a.shift),
                    pass: c.extra_at(a.pass),
                },
                None => a,
            })
        };
        Patch {
            h,
            f,
            fo: conv.map_or(f, |c| c.to()),
            conv,
            rl,
            rl_conv,
            rl_out: rl_conv + if appends { SCORE_BYTES } else { 0 },
            at,
            appends,
        }
    }

    /// Whether the record is written other than as read.
    fn touches(&self, job: &Job, g: usize, removed: bool) -> bool {
        let by_mode = match job.mode {
            Mode::Classify | Mode::Withheld => removed,
            Mode::Smooth => job.d.state[g].takes_part(),
            Mode::Score => true,
            Mode::Remove => false,
        };
        by_mode || self.at.is_some() || self.conv.is_some()
    }

    /// Writes record `g` (`rec` as read) into `b` as the output holds it.
    fn apply(&self, job: &Job, g: usize, removed: bool, rec: &[u8], b: &mut [u8]) {
        let (h, fo, d) = (self.h, self.fo, job.d);
        match &self.conv {
            Some(c) => c.apply(rec, &mut b[..self.rl_conv]),
            None => b[..self.rl].copy_from_slice(rec),
        }
        match job.mode {
            Mode::Classify if removed => fo.set_class(b, job.class),
            Mode::Withheld if removed => fo.set_withheld(b),
            Mode::Smooth if d.state[g].takes_part() => {
                let v = self.f.xyz(rec);
                let orig = [0, 1, 2].map(|a| v[a] as f64 * h.scale[a] + h.offset[a]);
                let p = d.xyz(g, orig);
                fo.set_xyz(
                    b,
                    [0, 1, 2].map(|a| quantise(p[a], h.scale[a], h.offset[a])),
                );
            }
            _ => {}
        }
        if let Some(at) = self.at {
            let (s, p) = if job.mode == Mode::Score {
                (d.score32(g), d.pass(g))
            } else {
                (0.0, 0)
            };
            b[at.shift..at.shift + 4].copy_from_slice(&s.to_le_bytes());
            b[at.pass] = p;
        }
    }
}

/// The LAS/LAZ/COPC writer for `patch`'s records: the input's header, VLRs and EVLRs,
/// with the score fields' Extra Bytes descriptors when a score run appends them.
fn open_las_out(job: &Job, inp: &LasInput, kind: Kind, patch: &Patch) -> Result<LasOut> {
    let (out, temps) = (job.out, job.cx.temps);
    if patch.appends {
        let mut hs = inp.header.clone();
        hs.record_len += SCORE_BYTES as u16;
        let vlrs = las::vlrs_with_extra_bytes(inp, &extra_bytes::score_descriptors());
        LasOut::open(
            kind,
            out,
            &hs,
            patch.fo,
            patch.rl_out,
            &vlrs,
            &inp.evlrs,
            temps,
        )
    } else {
        LasOut::open(
            kind,
            out,
            &inp.header,
            patch.fo,
            patch.rl_out,
            &inp.vlrs,
            &inp.evlrs,
            temps,
        )
    }
}

/// LAS to PLY: coordinates as doubles, the common fields as typed properties, the mode's
/// properties appended.
pub(super) fn las_to_ply(job: &Job, inp: &LasInput) -> Result<Written> {
    let (src, out, mode, d, cx) = (job.src, job.out, job.mode, job.d, job.cx);
    let fields = PlyFields::of(inp.header.format);
    let names = mode_props(fields.names(), mode, cx.spell)?;
    let n_out = output_count(src, job.base, mode, d);
    let (props, rl_out, mut w) = super::PlyOut::vertices(out, src, &names, n_out, cx.temps)?;
    let by = |n: &str| find(&props, &[n]).cloned();
    let score = by(SIEVE_SHIFT).zip(by(SIEVE_PASS));
    let mut buf = vec![0u8; rl_out];
    each_written(src, job.base, mode, d, cx, true, |g, removed, rec| {
        let class = if mode == Mode::Classify && removed {
            job.class
        } else {
            fields.f.class(rec)
        };
        fields.record(rec, d.xyz(g, src.xyz(rec)), class, &mut buf);
        if let Some((s, p)) = &score {
            put(&mut buf, s, d.score32(g) as f64);
            put(&mut buf, p, d.pass(g) as f64);
        }
        w.vertex(&buf)
    })?;
    let staged = w.finish()?;
    Ok(Written {
        staged,
        points: n_out,
        notes: fields.notes(out, inp),
    })
}

/// The LAS fields a PLY conversion carries, by point format: GPS time and colour where
/// the format has them, and their byte offsets in a record.
struct PlyFields {
    f: Format,
    gps: bool,
    rgb: bool,
    gps_at: usize,
    rgb_at: usize,
}

impl PlyFields {
    fn of(f: Format) -> PlyFields {
        PlyFields {
            f,
            gps: matches!(f.0, 1 | 3 | 4 | 5 | 6 | 7 | 8 | 9 | 10),
            rgb: matches!(f.0, 2 | 3 | 5 | 7 | 8 | 10),
            gps_at: if f.extended() { 22 } else { 20 },
            rgb_at: match f.0 {
                2 => 20,
                3 | 5 => 28,
                7 | 8 | 10 => 30,
                _ => 0,
            },
        }
    }

    /// The PLY properties, in record order.
    fn names(&self) -> Vec<(String, ScalarType)> {
        let mut names: Vec<(String, ScalarType)> = vec![
            ("x".into(), ScalarType::F64),
            ("y".into(), ScalarType::F64),
            ("z".into(), ScalarType::F64),
            ("intensity".into(), ScalarType::U16),
            ("return_number".into(), ScalarType::U8),
            ("number_of_returns".into(), ScalarType::U8),
            ("classification".into(), ScalarType::U8),
        ];
        if self.gps {
            names.push(("gps_time".into(), ScalarType::F64));
        }
        if self.rgb {
            for c in ["red", "green", "blue"] {
                names.push((c.into(), ScalarType::U16));
            }
        }
        names
    }

    /// Writes the carried fields of `rec` (at position `q`, with class `class`) into the
    /// start of `buf`, in the order of [`PlyFields::names`].
    fn record(&self, rec: &[u8], q: [f64; 3], class: u8, buf: &mut [u8]) {
        let f = self.f;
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
        buf[o + 2] = class;
        o += 3;
        if self.gps {
            buf[o..o + 8].copy_from_slice(&rec[self.gps_at..self.gps_at + 8]);
            o += 8;
        }
        if self.rgb {
            buf[o..o + 6].copy_from_slice(&rec[self.rgb_at..self.rgb_at + 6]);
        }
    }

    /// What the conversion carried, and that a CRS is not: PLY has no place for one.
    fn notes(&self, out: &std::path::Path, inp: &LasInput) -> Vec<String> {
        let mut notes = vec![format!(
            "{}: LAS converted to PLY (x, y, z as double; intensity, returns, class{}{})",
            out.display(),
            if self.gps { ", GPS time" } else { "" },
            if self.rgb { ", colour" } else { "" }
        )];
        if copc::crs_of(&inp.vlrs, &inp.evlrs) != Crs::None {
            notes.push(format!(
                "{}: PLY has no coordinate reference system: the input's CRS is not carried over",
                out.display()
            ));
        }
        notes
    }
}
