//! `pointsieve info`: what a file holds and what a denoise run would cost.

use pointsieve_core::Result;
use pointsieve_engine::detect::{Needs, max_loaded_points};
use pointsieve_io::las::LasInput;
use std::fmt::Write as _;
use std::path::Path;

/// The CRS of a file: the WKT VLR if present, else an EPSG code from the GeoTIFF keys.
pub fn crs(input: &LasInput) -> Option<String> {
    if let Some(v) = input
        .vlrs
        .iter()
        .chain(&input.evlrs)
        .find(|v| v.user_id == "LASF_Projection" && v.record_id == 2112)
    {
        let wkt = String::from_utf8_lossy(v.payload())
            .trim_end_matches('\0')
            .to_string();
        let name = wkt.split('"').nth(1).unwrap_or("").to_string();
        let epsg = top_level_epsg(&wkt);
        return Some(match epsg {
            Some(e) => format!("{name} (EPSG:{e}, WKT)"),
            None => format!("{name} (WKT)"),
        });
    }
    let keys = input
        .vlrs
        .iter()
        .find(|v| v.user_id == "LASF_Projection" && v.record_id == 34735)?;
    let p = keys.payload();
    let u16_at = |o: usize| p.get(o..o + 2).map(|b| u16::from_le_bytes([b[0], b[1]]));
    let n = u16_at(6)? as usize;
    for k in 0..n {
        let o = 8 + 8 * k;
        let (id, loc, val) = (u16_at(o)?, u16_at(o + 2)?, u16_at(o + 6)?);
        if loc == 0 && (id == 3072 || id == 2048) && val != 32767 {
            let what = if id == 3072 {
                "projected"
            } else {
                "geographic"
            };
            return Some(format!("EPSG:{val} ({what}, GeoTIFF keys)"));
        }
    }
    Some("GeoTIFF keys without an EPSG code".into())
}

/// The EPSG code of the top-level WKT element (AUTHORITY or ID directly inside it, not
/// the one of a unit or datum nested deeper).
fn top_level_epsg(wkt: &str) -> Option<String> {
    let b = wkt.as_bytes();
    let mut depth = 0usize;
    for i in 0..b.len() {
        match b[i] {
            b'[' | b'(' => depth += 1,
            b']' | b')' => depth = depth.saturating_sub(1),
            _ => {}
        }
        if depth == 1
            && let Some(rest) = wkt.get(i..)
        {
            for tag in ["AUTHORITY[\"EPSG\",", "ID[\"EPSG\","] {
                if let Some(r) = rest.strip_prefix(tag) {
                    let code: String = r
                        .trim_start_matches('"')
                        .chars()
                        .take_while(|c| c.is_ascii_digit())
                        .collect();
                    if !code.is_empty() {
                        return Some(code);
                    }
                }
            }
        }
    }
    None
}

/// Names and sizes of the extra-bytes fields described by the file.
pub fn extra_fields(input: &LasInput) -> Vec<String> {
    let mut out = Vec::new();
    for v in input
        .vlrs
        .iter()
        .filter(|v| v.user_id == "LASF_Spec" && v.record_id == 4)
    {
        for d in v.payload().chunks_exact(192) {
            let name = String::from_utf8_lossy(&d[4..36])
                .trim_end_matches('\0')
                .to_string();
            let ty = match d[2] {
                0 => format!("{} undocumented bytes", d[3]),
                1 => "u8".into(),
                2 => "i8".into(),
                3 => "u16".into(),
                4 => "i16".into(),
                5 => "u32".into(),
                6 => "i32".into(),
                7 => "u64".into(),
                8 => "i64".into(),
                9 => "f32".into(),
                10 => "f64".into(),
                t => format!("type {t}"),
            };
            out.push(format!("{name} ({ty})"));
        }
    }
    out
}

/// A human-readable description of a LAS/LAZ file, with a run cost estimate for a
/// memory budget of `memory` bytes and k neighbours.
pub fn describe(path: &Path, memory: u64, k: usize) -> Result<String> {
    let f = LasInput::open(path)?;
    let h = &f.header;
    let mut s = String::new();
    let _ = writeln!(s, "{}", path.display());
    let _ = writeln!(
        s,
        "  {} {}.{}, point format {}, {} bytes per record ({} extra)",
        if h.compressed { "LAZ" } else { "LAS" },
        h.version.0,
        h.version.1,
        h.format.0,
        h.record_len,
        h.extra_bytes()
    );
    let _ = writeln!(s, "  points: {}", h.count);
    for w in &f.warnings {
        let _ = writeln!(s, "  warning: {w}");
    }
    for n in &f.notes {
        let _ = writeln!(s, "  note: {n}");
    }
    let nonzero: Vec<String> = h
        .by_return
        .iter()
        .enumerate()
        .filter(|(_, c)| **c > 0)
        .map(|(i, c)| format!("{}: {c}", i + 1))
        .collect();
    let _ = writeln!(s, "  points by return (header): {}", nonzero.join(", "));
    let _ = writeln!(s, "  scale {:?}, offset {:?}", h.scale, h.offset);
    let _ = writeln!(s, "  bounds min {:?} max {:?}", h.bounds.0, h.bounds.1);
    let _ = writeln!(s, "  CRS: {}", crs(&f).unwrap_or_else(|| "none".into()));
    for v in &f.vlrs {
        let _ = writeln!(
            s,
            "  VLR {} {} ({} bytes) {}",
            v.user_id,
            v.record_id,
            v.payload().len(),
            v.description
        );
    }
    for v in &f.evlrs {
        let _ = writeln!(
            s,
            "  EVLR {} {} ({} bytes) {}",
            v.user_id,
            v.record_id,
            v.payload().len(),
            v.description
        );
    }
    let extra = extra_fields(&f);
    if !extra.is_empty() {
        let _ = writeln!(s, "  extra bytes: {}", extra.join(", "));
    }
    // Class histogram and withheld count: one streaming read.
    let mut classes = [0u64; 256];
    let mut withheld = 0u64;
    let rl = h.record_len as usize;
    f.for_each_block(|_, b| {
        for r in b.chunks_exact(rl) {
            classes[h.format.class(r) as usize] += 1;
            withheld += h.format.withheld(r) as u64;
        }
        Ok(())
    })?;
    let hist: Vec<String> = classes
        .iter()
        .enumerate()
        .filter(|(_, c)| **c > 0)
        .map(|(i, c)| format!("{i}: {c}"))
        .collect();
    let _ = writeln!(s, "  classes: {}", hist.join(", "));
    let _ = writeln!(s, "  withheld: {withheld}");
    // Cost: chunk plan from the budget (as the pipeline computes it).
    let chunk = max_loaded_points(memory, Needs::Graph { k });
    let chunks = h.count.div_ceil(chunk).max(1);
    let _ = writeln!(
        s,
        "  a default denoise (shift, k = {k}) with --memory {} MiB: at least {chunks} chunk(s) of up to {chunk} loaded points (core and halo; the halo is the 90th percentile of the k-th neighbour distance, sampled); per-point arrays (about 220 bytes a point) in scratch files beside the output beyond {} MiB of heap",
        memory >> 20,
        memory >> 21
    );
    Ok(s)
}
