//! E57 inputs written as LAS/LAZ/COPC or PLY: world coordinates, intensity, colour and
//! the scan's index (`point_source_id` in LAS, `scan_index` in PLY).

use super::{
    Job, Kind, LasGrid, LasOut, Mode, SCORE_BYTES, Setting, Written, check_conversion_class,
    converted_head, each_written, find, las_grid, las_header, mode_props, output_count,
};
use crate::copc;
use crate::e57::{E57Input, Record};
use crate::extra_bytes::{SIEVE_PASS, SIEVE_SHIFT};
use crate::las::Format;
use crate::ply::{ScalarType, put};
use pointsieve_core::Result;

/// E57 to LAS/LAZ (LAS 1.2, point format 2 with colour, else 0) or COPC.
pub(super) fn e57_to_las(job: &Job, e: &E57Input, kind: Kind) -> Result<Written> {
    let Job {
        src,
        base,
        out,
        mode,
        class,
        d,
        cx,
    } = *job;
    check_conversion_class(job, kind, "E57")?;
    let g = las_grid(job)?;
    let has_rgb = e.scans.iter().any(|s| s.color);
    let lf = Format(if has_rgb { 2 } else { 0 });
    let (h, vlrs) = las_header(mode, lf, &g);
    let fields = E57Fields {
        lf,
        has_rgb,
        record_len: h.record_len as usize,
    };
    let conv = (kind == Kind::Copc).then(|| copc::Convert::new(lf, h.record_len));
    let (fo, rl_w) = conv.map_or((lf, h.record_len as usize), |c| (c.to(), c.out_len()));
    let mut w = LasOut::open(kind, out, &h, fo, rl_w, &vlrs, &[], cx.temps)?;
    let mut crec = vec![0u8; rl_w];
    let mut rec = vec![0u8; h.record_len as usize];
    each_written(src, base, mode, d, cx, true, |gid, removed, v| {
        fields.record(job, &g, gid, removed, v, &mut rec);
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
        None => format!("LAS 1.2 point format {}", lf.0),
    };
    Ok(Written {
        staged,
        points,
        notes: vec![conversion_note(job, &g, &target)],
    })
}

/// What a LAS record of a converted E57 holds: its point format (2 with colour, else 0)
/// and length (with the score fields in score mode).
struct E57Fields {
    lf: Format,
    has_rgb: bool,
    record_len: usize,
}

impl E57Fields {
    /// Fills `rec` (zeroed first) with the LAS record of the E57 record `v` of point
    /// `gid`, quantised to the grid `g`.
    fn record(&self, job: &Job, g: &LasGrid, gid: usize, removed: bool, v: &[u8], rec: &mut [u8]) {
        let (mode, d, lf) = (job.mode, job.d, self.lf);
        let r = Record::get(v);
        converted_head(lf, rec, job, g, d.xyz(gid, r.xyz), removed, 0);
        rec[12..14].copy_from_slice(&r.intensity.to_le_bytes());
        rec[18..20].copy_from_slice(&r.scan.to_le_bytes());
        if self.has_rgb {
            for k in 0..3 {
                rec[20 + 2 * k..22 + 2 * k].copy_from_slice(&r.rgb[k].to_le_bytes());
            }
        }
        if mode == Mode::Score {
            let at = self.record_len - SCORE_BYTES;
            rec[at..at + 4].copy_from_slice(&d.score32(gid).to_le_bytes());
            rec[at + 4] = d.pass(gid);
        }
    }
}

/// The note of an E57 converted to LAS/COPC (`target`): the grid `g`, where its step came
/// from, and what the conversion keeps.
fn conversion_note(job: &Job, g: &LasGrid, target: &str) -> String {
    let (out, cx, offset) = (job.out, job.cx, g.offset);
    format!(
        "{}: E57 converted to {target}: scale {:e}, offset [{:.6}, {:.6}, {:.6}] ({}; \
         coordinates rounded by at most half a step), scan index in point_source_id, no CRS",
        out.display(),
        g.scale,
        offset[0],
        offset[1],
        offset[2],
        if cx.las_scale.is_some() {
            format!("scale from {}", (cx.spell)(Setting::LasScale))
        } else {
            "picked from the data written".to_string()
        }
    )
}

/// E57 to PLY (binary little-endian): x, y, z as double, intensity and colour as ushort
/// (0..65535), the scan's index as `scan_index`.
pub(super) fn e57_to_ply(job: &Job, e: &E57Input) -> Result<Written> {
    let Job {
        src,
        base,
        out,
        mode,
        class,
        d,
        cx,
    } = *job;
    let has_i = e.scans.iter().any(|s| s.intensity);
    let has_rgb = e.scans.iter().any(|s| s.color);
    let mut names: Vec<(String, ScalarType)> = ["x", "y", "z"]
        .iter()
        .map(|n| (n.to_string(), ScalarType::F64))
        .collect();
    if has_i {
        names.push(("intensity".into(), ScalarType::U16));
    }
    if has_rgb {
        for c in ["red", "green", "blue"] {
            names.push((c.into(), ScalarType::U16));
        }
    }
    names.push(("scan_index".into(), ScalarType::U16));
    let names = mode_props(names, mode, cx.spell)?;
    let n_out = output_count(src, base, mode, d);
    let (props, rl_out, mut w) = super::PlyOut::vertices(out, src, &names, n_out, cx.temps)?;
    let by = |n: &str| find(&props, &[n]).cloned();
    let (xs, int, scan, cls) = (
        ["x", "y", "z"].map(|n| by(n).expect("x, y, z laid out")),
        by("intensity"),
        by("scan_index").expect("scan_index laid out"),
        by("classification"),
    );
    let rgb = ["red", "green", "blue"].map(by);
    let (sh, ps) = (by(SIEVE_SHIFT), by(SIEVE_PASS));
    let mut buf = vec![0u8; rl_out];
    each_written(src, base, mode, d, cx, true, |g, removed, v| {
        let r = Record::get(v);
        let q = d.xyz(g, r.xyz);
        for a in 0..3 {
            put(&mut buf, &xs[a], q[a]);
        }
        if let Some(p) = &int {
            put(&mut buf, p, r.intensity as f64);
        }
        for (k, p) in rgb.iter().enumerate() {
            if let Some(p) = p {
                put(&mut buf, p, r.rgb[k] as f64);
            }
        }
        put(&mut buf, &scan, r.scan as f64);
        if let Some(p) = &cls {
            put(&mut buf, p, if removed { class as f64 } else { 0.0 });
        }
        if let (Some(s), Some(pp)) = (&sh, &ps) {
            put(&mut buf, s, d.score32(g) as f64);
            put(&mut buf, pp, d.pass(g) as f64);
        }
        w.vertex(&buf)
    })?;
    let staged = w.finish()?;
    let notes = vec![format!(
        "{}: E57 converted to PLY (x, y, z as double{}{}, scan_index)",
        out.display(),
        if has_i { "; intensity" } else { "" },
        if has_rgb { "; colour as 0..65535" } else { "" },
    )];
    Ok(Written {
        staged,
        points: n_out,
        notes,
    })
}
