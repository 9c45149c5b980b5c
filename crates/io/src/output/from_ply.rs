//! PLY inputs written as PLY (every element kept in order, faces and edges renumbered in
//! remove mode) or converted to LAS/LAZ/COPC (a grid picked from the data written and
//! checked against the input's own precision).

use super::{
    Job, Kind, LasGrid, LasOut, Mode, PlyOut, SCORE_BYTES, Setting, Written,
    check_conversion_class, converted_head, each_raw, each_written, find, las_grid, las_header,
    mode_props, output_count, quantise, stale_score_note,
};
use crate::copc;
use crate::extra_bytes::{SIEVE_PASS, SIEVE_SHIFT};
use crate::las;
use crate::ply::{PlyInput, Property, ScalarType, get, layout, put};
use crate::source::Source;
use pointsieve_core::{Error, Result};

/// An element whose records refer to vertices, in remove mode: records kept and dropped.
struct Renumbered {
    element: usize,
    kept: u64,
    dropped: u64,
}

/// PLY to PLY: the input's format, elements and comments; the mode's properties added.
pub(super) fn ply_to_ply(job: &Job) -> Result<Written> {
    let Source::Ply { ply: p, .. } = job.src else {
        unreachable!()
    };
    let names: Vec<(String, ScalarType)> = p
        .properties
        .iter()
        .map(|q| (q.name.clone(), q.ty))
        .collect();
    let names = mode_props(names, job.mode, job.cx.spell)?;
    let refs: Vec<(&str, ScalarType)> = names.iter().map(|(n, t)| (n.as_str(), *t)).collect();
    let props = layout(&refs);
    let n_out = output_count(job.src, job.base, job.mode, job.d);
    let remap = (job.mode == Mode::Remove).then(|| vertex_remap(job, p));
    // Counted before the header is written, which holds every element's count; face
    // indices are checked in every mode (one decoder for them).
    let renumbered = count_references(job, p, remap.as_deref())?;
    let counts: Vec<(usize, u64)> = renumbered.iter().map(|r| (r.element, r.kept)).collect();
    let elements = p.out_elements(n_out, &counts);
    let mut w = PlyOut::create(
        job.out,
        p.format,
        &props,
        &elements,
        &p.comments,
        &p.obj_info,
        job.cx.temps,
    )?;
    for e in 0..p.element_len() {
        if e == p.vertex_element() {
            write_vertices(job, p, &props, &mut w)?;
        } else {
            let remap = remap
                .as_deref()
                .filter(|_| renumbered.iter().any(|r| r.element == e));
            copy_element(job, p, e, remap, &mut w)?;
        }
    }
    let staged = w.finish()?;
    let earlier = [SIEVE_SHIFT, SIEVE_PASS]
        .iter()
        .any(|n| find(&p.properties, &[n]).is_some());
    let mut notes = dropped_notes(job, p, &renumbered);
    if earlier && job.mode != Mode::Score {
        notes.push(stale_score_note(job.out, job.cx.spell));
    }
    Ok(Written {
        staged,
        points: n_out,
        notes,
    })
}

/// Each vertex's index in the output (`u64::MAX`: removed).
fn vertex_remap(job: &Job, p: &PlyInput) -> Vec<u64> {
    let mut next = 0u64;
    (0..p.vertex_count as usize)
        .map(|v| {
            if job.d.removed(job.base + v) {
                u64::MAX
            } else {
                next += 1;
                next - 1
            }
        })
        .collect()
}

/// Checks every vertex reference and, in remove mode (`remap`), counts the records of
/// each referring element that keep all their vertices.
fn count_references(job: &Job, p: &PlyInput, remap: Option<&[u64]>) -> Result<Vec<Renumbered>> {
    let path = job.src.path();
    let (mut keep_faces, mut lost_faces) = (0u64, 0u64);
    p.for_each_face(|idx| {
        if remap.is_some_and(|m| idx.iter().any(|&v| m[v as usize] == u64::MAX)) {
            lost_faces += 1;
        } else {
            keep_faces += 1;
        }
        Ok(())
    })
    .map_err(|m| Error::bad(path, m.to_string()))?;
    let mut out = Vec::new();
    let Some(m) = remap else {
        return Ok(out);
    };
    if let Some(fe) = p.face_element() {
        out.push(Renumbered {
            element: fe,
            kept: keep_faces,
            dropped: lost_faces,
        });
    }
    let mut scratch = Vec::new();
    for e in p.ref_elements().filter(|&e| p.face_element() != Some(e)) {
        let (mut kept, mut dropped) = (0u64, 0u64);
        each_raw(p, path, e, job.cx, |i, rec| {
            match p.remap_record(e, rec, m, &mut scratch) {
                Ok(true) => kept += 1,
                Ok(false) => dropped += 1,
                Err(msg) => {
                    let name = crate::ply::clip(p.element_name(e));
                    return Err(Error::bad(path, format!("{name} {i}: {msg}")));
                }
            }
            Ok(())
        })?;
        out.push(Renumbered {
            element: e,
            kept,
            dropped,
        });
    }
    Ok(out)
}

/// Copies the records of a non-vertex element; with `remap`, renumbered, and those
/// that lost a vertex dropped.
fn copy_element(
    job: &Job,
    p: &PlyInput,
    e: usize,
    remap: Option<&[u64]>,
    w: &mut PlyOut,
) -> Result<()> {
    let path = job.src.path();
    let mut rec_out = Vec::new();
    each_raw(p, path, e, job.cx, |_, rec| match remap {
        Some(m) => {
            if p.remap_record(e, rec, m, &mut rec_out)
                .map_err(|m| Error::bad(path, m.to_string()))?
            {
                w.raw(&rec_out)?;
            }
            Ok(())
        }
        None => w.raw(rec),
    })
}

/// Writes the vertex element: each record's bytes, then what the mode changes (class,
/// smoothed coordinates, the score fields, zero for an earlier run's score fields).
fn write_vertices(job: &Job, p: &PlyInput, props: &[Property], w: &mut PlyOut) -> Result<()> {
    let Job {
        src,
        base,
        mode,
        class,
        d,
        cx,
        ..
    } = *job;
    let rl_in = p.record_len;
    let xyz = [
        find(props, &["x"]),
        find(props, &["y"]),
        find(props, &["z"]),
    ];
    let cls = find(props, &["classification", "class"]);
    let (sh, ps) = (find(props, &[SIEVE_SHIFT]), find(props, &[SIEVE_PASS]));
    let mut buf = vec![0u8; props.iter().map(|q| q.ty.size()).sum()];
    each_written(src, base, mode, d, cx, true, |g, removed, rec| {
        buf[..rl_in].copy_from_slice(rec);
        buf[rl_in..].fill(0);
        if mode == Mode::Classify
            && let Some(c) = cls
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
        if let Some(q) = sh {
            put(&mut buf, q, s);
        }
        if let Some(q) = ps {
            put(&mut buf, q, pp);
        }
        w.vertex(&buf)
    })
}

/// One note for each element that lost records with a removed vertex.
fn dropped_notes(job: &Job, p: &PlyInput, renumbered: &[Renumbered]) -> Vec<String> {
    renumbered
        .iter()
        .filter(|r| r.dropped > 0)
        .map(|r| {
            let what = if p.face_element() == Some(r.element) {
                "faces".to_string()
            } else {
                let name = crate::ply::clip(p.element_name(r.element));
                format!("'{name}' records")
            };
            format!(
                "{}: dropped {} {what} that lost a vertex",
                job.out.display(),
                r.dropped
            )
        })
        .collect()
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

/// How much the grid rounds the points written: the largest error, and the axis (with
/// the error allowed there) where it exceeds the input's own precision.
struct Rounding {
    max_err: f64,
    worst: Option<(usize, f64)>,
}

/// PLY to LAS 1.2 (point format 2 with colour, else 0) or COPC.
pub(super) fn ply_to_las(job: &Job, kind: Kind) -> Result<Written> {
    let Source::Ply { ply: p, class_at } = job.src else {
        unreachable!()
    };
    check_conversion_class(job, kind, "PLY")?;
    let g = las_grid(job)?;
    let rounding = check_rounding(job, p, &g)?;
    let fields = PlyFields::of(p, *class_at);
    let (h, vlrs) = las_header(job.mode, fields.format(), &g);
    let conv = (kind == Kind::Copc).then(|| copc::Convert::new(fields.format(), h.record_len));
    let (fo, rl_w) = conv.map_or((fields.format(), h.record_len as usize), |c| {
        (c.to(), c.out_len())
    });
    let mut w = LasOut::open(kind, job.out, &h, fo, rl_w, &vlrs, &[], job.cx.temps)?;
    let mut crec = vec![0u8; rl_w];
    let mut rec = vec![0u8; h.record_len as usize];
    each_written(
        job.src,
        job.base,
        job.mode,
        job.d,
        job.cx,
        true,
        |gid, removed, v| {
            fields.record(job, &g, gid, removed, v, &mut rec);
            match &conv {
                Some(c) => {
                    c.apply(&rec, &mut crec);
                    if job.mode == Mode::Classify && removed {
                        fo.set_class(&mut crec, job.class);
                    }
                    w.write(&crec)
                }
                None => w.write(&rec),
            }
        },
    )?;
    let points = w.count();
    let staged = w.finish(job.cx.cancel)?;
    let target = match conv {
        Some(c) => format!("COPC (LAS 1.4) point format {}", c.to().0),
        None => format!("LAS 1.2 point format {}", fields.format().0),
    };
    let mut notes = vec![conversion_note(job, &g, &rounding, &target)];
    if kind == Kind::Copc {
        notes.push(format!(
            "{}: PLY has no CRS, so the COPC file has none",
            job.out.display()
        ));
    }
    Ok(Written {
        staged,
        points,
        notes,
    })
}

/// The rounding of the grid, before anything is written, against the input's own
/// precision: half a step of its coordinate type at the largest magnitude written, plus a
/// few f64 ulps for the conversion's own arithmetic. Refused when it exceeds that, unless
/// the user allowed the loss or chose the step.
fn check_rounding(job: &Job, p: &PlyInput, g: &LasGrid) -> Result<Rounding> {
    let Job {
        src,
        base,
        mode,
        d,
        cx,
        out,
        ..
    } = *job;
    let mut err = [0.0f64; 3];
    each_written(src, base, mode, d, cx, false, |gid, _, rec| {
        let q = d.xyz(gid, src.xyz(rec));
        for a in 0..3 {
            let back = quantise(q[a], g.scale, g.offset[a]) as f64 * g.scale + g.offset[a];
            err[a] = err[a].max((back - q[a]).abs());
        }
        Ok(())
    })?;
    let types = p.coordinate_types();
    let mut worst: Option<(usize, f64)> = None;
    let mut ratio = 1.0;
    for a in 0..3 {
        let m = g.lo[a].abs().max(g.hi[a].abs());
        let allowed = type_precision(types[a], m) + 8.0 * ulp(m, 52);
        if err[a] / allowed > ratio {
            ratio = err[a] / allowed;
            worst = Some((a, allowed));
        }
    }
    if let Some((a, allowed)) = worst
        && !cx.allow_precision_loss
        && cx.las_scale.is_none()
    {
        return Err(Error::Config(format!(
            "{}: converting {} to LAS at scale {:e} would round {} by up to {:.3e}, more \
             than the input's own precision ({:.3e}: half a step of its {} coordinates at \
             {:.6e}); nothing written ({} to write it anyway)",
            out.display(),
            src.path().display(),
            g.scale,
            ["x", "y", "z"][a],
            err[a],
            allowed,
            types[a].ply_name(),
            g.lo[a].abs().max(g.hi[a].abs()),
            (cx.spell)(Setting::AllowPrecisionLoss)
        )));
    }
    Ok(Rounding {
        max_err: err.iter().fold(0.0f64, |m, &e| m.max(e)),
        worst,
    })
}

/// The PLY properties a LAS record takes: colour (all three or none), intensity, class.
struct PlyFields {
    rgb: [Option<Property>; 3],
    /// 257 for 8-bit colour (to LAS's 16 bits), else 1.
    rgb_max: f64,
    intensity: Option<Property>,
    class_at: Option<usize>,
}

impl PlyFields {
    fn of(p: &PlyInput, class_at: Option<usize>) -> PlyFields {
        let rgb = ["red", "green", "blue"].map(|n| find(&p.properties, &[n]).cloned());
        let rgb = if rgb.iter().all(|c| c.is_some()) {
            rgb
        } else {
            [None, None, None]
        };
        let rgb_max = rgb
            .iter()
            .flatten()
            .map(|c| if c.ty == ScalarType::U8 { 257.0 } else { 1.0 })
            .next()
            .unwrap_or(1.0);
        PlyFields {
            rgb,
            rgb_max,
            intensity: find(&p.properties, &["intensity", "scalar_intensity"]).cloned(),
            class_at,
        }
    }

    fn format(&self) -> las::Format {
        las::Format(if self.rgb[0].is_some() { 2 } else { 0 })
    }

    /// Fills `rec` with the LAS record of PLY vertex `v` (global id `gid`).
    fn record(&self, job: &Job, g: &LasGrid, gid: usize, removed: bool, v: &[u8], rec: &mut [u8]) {
        let (mode, lf) = (job.mode, self.format());
        let q = job.d.xyz(gid, job.src.xyz(v));
        let own = self.class_at.map(|o| v[o]).unwrap_or(0);
        converted_head(lf, rec, job, g, q, removed, own);
        if let Some(i) = &self.intensity {
            rec[12..14]
                .copy_from_slice(&(get(v, i).round().clamp(0.0, 65535.0) as u16).to_le_bytes());
        }
        for (k, c) in self.rgb.iter().enumerate() {
            if let Some(c) = c {
                let val = (get(v, c) * self.rgb_max).round().clamp(0.0, 65535.0) as u16;
                rec[20 + 2 * k..22 + 2 * k].copy_from_slice(&val.to_le_bytes());
            }
        }
        if mode == Mode::Score {
            let at = rec.len() - SCORE_BYTES;
            rec[at..at + 4].copy_from_slice(&job.d.score32(gid).to_le_bytes());
            rec[at + 4] = job.d.pass(gid);
        }
    }
}

/// The note of a conversion: the grid, where it came from, and its rounding.
fn conversion_note(job: &Job, g: &LasGrid, r: &Rounding, target: &str) -> String {
    let spell = job.cx.spell;
    let chosen = job.cx.las_scale.is_some();
    let origin = if chosen {
        format!(
            "scale from {}, offset picked from the data written",
            spell(Setting::LasScale)
        )
    } else {
        "picked from the data written".to_string()
    };
    let beyond = match (r.worst.is_some(), chosen) {
        (true, true) => format!(
            ", more than the input's own precision ({})",
            spell(Setting::LasScale)
        ),
        (true, false) => format!(
            ", more than the input's own precision ({})",
            spell(Setting::AllowPrecisionLoss)
        ),
        _ => String::new(),
    };
    format!(
        "{}: PLY converted to {target}: scale {:e}, offset [{:.6}, {:.6}, {:.6}] ({origin}); \
         largest rounding error {:.3e}{beyond}",
        job.out.display(),
        g.scale,
        g.offset[0],
        g.offset[1],
        g.offset[2],
        r.max_err
    )
}
