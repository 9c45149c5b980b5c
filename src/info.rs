//! `pointsieve info`: what a file holds and what a denoise run would cost.

use pointsieve_core::{Error, Result};
use pointsieve_engine::detect::{Needs, max_loaded_points};
use pointsieve_io::Source;
use pointsieve_io::crs::describe as crs;
use pointsieve_io::e57::E57Input;
use pointsieve_io::extra_bytes;
use pointsieve_io::las::LasInput;
use pointsieve_io::ply::PlyInput;
use std::fmt::Write as _;
use std::path::Path;

/// Names and sizes of the extra-bytes fields described by the file.
pub fn extra_fields(input: &LasInput) -> Vec<String> {
    extra_bytes::fields(input)
        .iter()
        .map(|f| format!("{} ({})", f.name, extra_bytes::type_name(f.code, f.options)))
        .collect()
}

/// The cost line of `info`: the chunk plan of a default denoise.
fn cost_line(s: &mut String, count: u64, memory: u64, k: usize) {
    let chunk = max_loaded_points(memory, Needs::Graph { k });
    let chunks = count.div_ceil(chunk).max(1);
    let _ = writeln!(
        s,
        "  a default denoise (shift, k = {k}) with --memory {} MiB: at least {chunks} chunk(s) of up to {chunk} loaded points (core and halo; the halo is the 90th percentile of the k-th neighbour distance, sampled); per-point arrays (about 237 bytes a point) in scratch files beside the output beyond {} MiB of heap",
        memory >> 20,
        memory >> 21
    );
}

/// The class histogram line (`classes: 2: 10, 7: 3`).
fn classes_line(s: &mut String, classes: &[u64; 256]) {
    let hist: Vec<String> = classes
        .iter()
        .enumerate()
        .filter(|(_, c)| **c > 0)
        .map(|(i, c)| format!("{i}: {c}"))
        .collect();
    let _ = writeln!(s, "  classes: {}", hist.join(", "));
}

/// `info` of a PLY: the same facts as for LAS where PLY has them.
fn describe_ply(src: &Source, p: &PlyInput, memory: u64, k: usize) -> Result<String> {
    let mut s = String::new();
    let _ = writeln!(s, "{}", src.path().display());
    let _ = writeln!(
        s,
        "  PLY {}, {} bytes per vertex record",
        p.format.ply_name(),
        p.record_len
    );
    let _ = writeln!(s, "  points: {}", p.vertex_count);
    let props: Vec<String> = p
        .properties
        .iter()
        .map(|q| format!("{} {}", q.ty.ply_name(), q.name))
        .collect();
    let _ = writeln!(s, "  properties: {}", props.join(", "));
    for e in p.element_summaries() {
        let _ = writeln!(s, "  element {e}");
    }
    for c in &p.comments {
        let _ = writeln!(s, "  comment {c}");
    }
    for c in &p.obj_info {
        let _ = writeln!(s, "  obj_info {c}");
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut classes = [0u64; 256];
    let rl = p.record_len;
    src.for_each_block(|_, b| {
        for r in b.chunks_exact(rl) {
            let q = src.xyz(r);
            for a in 0..3 {
                lo[a] = lo[a].min(q[a]);
                hi[a] = hi[a].max(q[a]);
            }
            classes[src.class(r) as usize] += 1;
        }
        Ok(())
    })?;
    if p.vertex_count == 0 {
        lo = [0.0; 3];
        hi = [0.0; 3];
    }
    let _ = writeln!(s, "  bounds min {lo:?} max {hi:?}");
    let _ = writeln!(s, "  CRS: none (PLY has none)");
    if let Source::Ply {
        class_at: Some(_), ..
    } = src
    {
        classes_line(&mut s, &classes);
    }
    cost_line(&mut s, p.vertex_count, memory, k);
    Ok(s)
}

/// `info` of an E57: its scans (name, points, invalid records, pose, grid, fields) and
/// the bounds of its points in world coordinates.
fn describe_e57(src: &Source, e: &E57Input, memory: u64, k: usize) -> Result<String> {
    let mut s = String::new();
    let _ = writeln!(s, "{}", src.path().display());
    let _ = writeln!(s, "  E57, {} scan(s)", e.scans.len());
    let _ = writeln!(s, "  points: {} (valid, every scan)", e.count);
    for (i, c) in e.scans.iter().enumerate() {
        let q = c.rotation;
        let t = c.translation;
        let _ = writeln!(
            s,
            "  scan {i}: {:?}: {} points of {} records ({} invalid), {}",
            c.name,
            c.points(),
            c.records,
            c.invalid,
            if c.spherical {
                "spherical"
            } else {
                "cartesian"
            }
        );
        let _ = writeln!(
            s,
            "    pose: rotation (w, x, y, z) [{}, {}, {}, {}], translation [{}, {}, {}]",
            q[0], q[1], q[2], q[3], t[0], t[1], t[2]
        );
        match c.grid {
            Some((r, k)) => {
                let _ = writeln!(s, "    grid: {r} rows x {k} columns");
            }
            None => {
                let _ = writeln!(s, "    grid: none");
            }
        }
        let _ = writeln!(s, "    fields: {}", c.fields.join(", "));
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    src.for_each_block(|_, b| {
        for r in b.chunks_exact(src.record_len()) {
            let q = src.xyz(r);
            for a in 0..3 {
                lo[a] = lo[a].min(q[a]);
                hi[a] = hi[a].max(q[a]);
            }
        }
        Ok(())
    })?;
    if e.count == 0 {
        lo = [0.0; 3];
        hi = [0.0; 3];
    }
    let _ = writeln!(s, "  bounds min {lo:?} max {hi:?} (world, poses applied)");
    match &e.coordinate_metadata {
        Some(m) => {
            let _ = writeln!(s, "  coordinate metadata: {m} (not carried to outputs)");
        }
        None => {
            let _ = writeln!(s, "  CRS: none");
        }
    }
    cost_line(&mut s, e.count, memory, k);
    Ok(s)
}

/// A point as `[x, y, z]` with each coordinate to the decimals of its axis's scale factor,
/// so that header bounds print as the file stores them, not as the nearest
/// f64's shortest expansion (`848935.2000000001`).
fn at_scale(p: [f64; 3], scale: [f64; 3]) -> String {
    let parts: Vec<String> = (0..3)
        .map(|a| {
            // The fewest decimals that hold a multiple of the scale (0.01 → 2, 0.25 → 2).
            let s = scale[a].abs();
            let d = (0..=12)
                .find(|&d| {
                    let m = s * 10f64.powi(d);
                    (m - m.round()).abs() <= 1e-9 * m.max(1.0)
                })
                .unwrap_or(12) as usize;
            format!("{:.*}", d, p[a])
        })
        .collect();
    format!("[{}]", parts.join(", "))
}

/// A human-readable description of a LAS, LAZ or PLY file (recognised by its first
/// bytes), with a run cost estimate for a memory budget of `memory` bytes and k
/// neighbours.
pub fn describe(path: &Path, memory: u64, k: usize) -> Result<String> {
    if crate::stdin::is_stdin(path) {
        return Err(Error::Config(
            "info reads files, not standard input (-): save the stream to a file first".into(),
        ));
    }
    if crate::vpc::is_vpc(path) {
        return describe_vpc(path, memory, k);
    }
    let src = Source::open(path)?;
    let f = match &src {
        Source::Las(l) => l,
        Source::Ply { ply: p, .. } => return describe_ply(&src, p, memory, k),
        Source::E57(e) => return describe_e57(&src, e, memory, k),
    };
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
    let _ = writeln!(
        s,
        "  bounds min {} max {}",
        at_scale(h.bounds.0, h.scale),
        at_scale(h.bounds.1, h.scale)
    );
    let _ = writeln!(s, "  CRS: {}", crs(f).unwrap_or_else(|| "none".into()));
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
    let extra = extra_fields(f);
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
    classes_line(&mut s, &classes);
    let _ = writeln!(s, "  withheld: {withheld}");
    cost_line(&mut s, h.count, memory, k);
    Ok(s)
}

/// `info` of a virtual point cloud: each tile (its href, the file it resolves to, its
/// format and point count, the count the `.vpc` lists), then the totals. A tile that
/// cannot be opened is listed as missing (a denoise of the `.vpc` would refuse it).
fn describe_vpc(path: &Path, memory: u64, k: usize) -> Result<String> {
    let vpc = crate::vpc::Vpc::read(path)?;
    let mut s = String::new();
    let _ = writeln!(s, "{}", path.display());
    let _ = writeln!(
        s,
        "  virtual point cloud: {} tile(s); CRS declared: {}",
        vpc.tiles.len(),
        vpc.crs().unwrap_or_else(|| "none".into())
    );
    let mut opened = Vec::new();
    let (mut points, mut listed, mut missing) = (0u64, 0u64, 0usize);
    let mut all_listed = true;
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut ply = false;
    for (i, t) in vpc.tiles.iter().enumerate() {
        match t.count {
            Some(c) => listed += c,
            None => all_listed = false,
        }
        let listed_s = t
            .count
            .map_or_else(|| "not listed".into(), |c| format!("listed {c}"));
        match Source::open(&t.path) {
            Ok(src) => {
                let differs = t.count.is_some_and(|c| c != src.count());
                let _ = writeln!(
                    s,
                    "  tile {}: {} ({}): {}, {} points ({listed_s}{})",
                    i + 1,
                    t.href,
                    t.path.display(),
                    src.describe(),
                    src.count(),
                    if differs { ", differs" } else { "" }
                );
                points += src.count();
                match &src {
                    Source::Las(l) => {
                        for a in 0..3 {
                            lo[a] = lo[a].min(l.header.bounds.0[a]);
                            hi[a] = hi[a].max(l.header.bounds.1[a]);
                        }
                    }
                    Source::Ply { .. } | Source::E57(_) => ply = true,
                }
                opened.push(src);
            }
            Err(e) => {
                missing += 1;
                let _ = writeln!(s, "  tile {}: {}: MISSING ({e})", i + 1, t.href);
            }
        }
    }
    let _ = writeln!(
        s,
        "  points: {points} in {} readable tile(s) (the .vpc lists {listed}{})",
        opened.len(),
        if all_listed {
            ""
        } else {
            "; some tiles list no count"
        }
    );
    if missing > 0 {
        let _ = writeln!(
            s,
            "  missing tiles: {missing} (a denoise of this .vpc would refuse to start)"
        );
    }
    if lo[0].is_finite() {
        let _ = writeln!(
            s,
            "  bounds min {lo:?} max {hi:?} (LAS headers{})",
            if ply {
                "; PLY and E57 tiles not included"
            } else {
                ""
            }
        );
    }
    let crs_line = match crate::pipeline::check_crs(&opened) {
        Ok(()) => opened
            .iter()
            .find_map(|o| match o {
                Source::Las(l) => crs(l),
                Source::Ply { .. } | Source::E57(_) => None,
            })
            .unwrap_or_else(|| "none".into()),
        Err(e) => format!("mixed: {e}"),
    };
    let _ = writeln!(s, "  CRS of the tiles: {crs_line}");
    cost_line(&mut s, points, memory, k);
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::at_scale;

    /// Regression: bounds printed as `848935.2000000001` (the f64 nearest the header's value).
    #[test]
    fn bounds_print_at_the_files_scale() {
        let p = [848935.2000000001, 4e5 + 0.5, -3.25];
        assert_eq!(
            at_scale(p, [0.01, 0.1, 0.25]),
            "[848935.20, 400000.5, -3.25]"
        );
        assert_eq!(
            at_scale([1.0, 2.0, 3.0], [1.0, 10.0, 0.001]),
            "[1, 2, 3.000]"
        );
    }
}
