//! One input file, LAS/LAZ, PLY or E57, behind one interface for the engine: records stream
//! in blocks; each record yields its absolute coordinates and, where the format has
//! them, its class and withheld flag.

use crate::e57::{self, E57Input};
use crate::las::LasInput;
use crate::ply::{PlyInput, ScalarType};
use pointsieve_core::{Error, Fault, Result};
use std::io::Read;
use std::path::Path;

/// An opened input file.
pub enum Source {
    /// LAS or LAZ.
    Las(LasInput),
    /// PLY (records are normalised little-endian vertex records).
    Ply {
        /// The opened file.
        ply: PlyInput,
        /// Where a vertex record holds a uchar `classification` (or `class`) property.
        class_at: Option<usize>,
    },
    /// E57: every scan's valid points in world coordinates ([`e57::Record`]s).
    E57(E57Input),
}

impl Source {
    /// Opens a file, choosing the reader by its first bytes (not its name).
    pub fn open(path: &Path) -> Result<Source> {
        crate::las::check_regular(path)?;
        let mut magic = [0u8; 8];
        let n = std::fs::File::open(path)
            .and_then(|mut f| f.read(&mut magic))
            .map_err(|e| Error::bad_as(path, Fault::Unreadable, format!("cannot open: {e}")))?;
        if n >= 3 && &magic[..3] == b"ply" {
            let p =
                PlyInput::open(path).map_err(|m| Error::bad_as(path, m.fault(), m.to_string()))?;
            // A uchar "classification"/"class" property takes part in --ignore-class and --truth-class.
            let class = p
                .properties
                .iter()
                .find(|q| {
                    (q.name == "classification" || q.name == "class") && q.ty == ScalarType::U8
                })
                .map(|q| q.offset);
            return Ok(Source::Ply {
                ply: p,
                class_at: class,
            });
        }
        if n == 8 && &magic == e57::MAGIC {
            return Ok(Source::E57(E57Input::open(path)?));
        }
        Ok(Source::Las(LasInput::open(path)?))
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        match self {
            Source::Las(l) => &l.path,
            Source::Ply { ply, .. } => ply.path(),
            Source::E57(e) => &e.path,
        }
    }

    /// Warnings about the file found on opening (LAS: a header count chosen over
    /// another, records the header does not count); each names the file.
    pub fn warnings(&self) -> &[String] {
        match self {
            Source::Las(l) => &l.warnings,
            Source::Ply { .. } | Source::E57(_) => &[],
        }
    }

    /// Notes on what the file's outputs change (LAS: a COPC index dropped; E57: invalid
    /// points skipped).
    pub fn notes(&self) -> &[String] {
        match self {
            Source::Las(l) => &l.notes,
            Source::E57(e) => &e.notes,
            Source::Ply { .. } => &[],
        }
    }

    /// Number of records (points, vertices).
    pub fn count(&self) -> u64 {
        match self {
            Source::Las(l) => l.header.count,
            Source::Ply { ply: p, .. } => p.vertex_count,
            Source::E57(e) => e.count,
        }
    }

    /// Bytes per record as streamed.
    pub fn record_len(&self) -> usize {
        match self {
            Source::Las(l) => l.header.record_len as usize,
            Source::Ply { ply: p, .. } => p.record_len,
            Source::E57(_) => e57::RECORD_LEN,
        }
    }

    /// The coordinate step of this input at magnitude `max_abs` (the largest |coordinate|
    /// of the cloud): LAS, its smallest scale factor; PLY, 1 for integer coordinates and
    /// 4 ulps of the coarsest float type of x, y, z at `max_abs` (f32: 2⁻²¹, f64: 2⁻⁵⁰ of
    /// it), so the threshold floor of half a step is two ulps: what coordinates stored in
    /// that type can tell apart.
    pub fn step(&self, max_abs: f64) -> f64 {
        match self {
            Source::Las(l) => l
                .header
                .scale
                .iter()
                .map(|s| s.abs())
                .fold(f64::INFINITY, f64::min),
            Source::Ply { ply: p, .. } => p
                .coordinate_types()
                .iter()
                .map(|t| match t {
                    ScalarType::F32 => pointsieve_core::floor::float_step(max_abs, 23),
                    ScalarType::F64 => pointsieve_core::floor::float_step(max_abs, 52),
                    _ => 1.0,
                })
                .fold(0.0, f64::max),
            // World coordinates are computed in f64 (a pose applied), whatever the
            // file's own coordinate type.
            Source::E57(_) => pointsieve_core::floor::float_step(max_abs, 52),
        }
    }

    /// The coordinate step of a cloud of several inputs at magnitude `max_abs`: the
    /// coarsest of theirs (a PLY among LAS tiles must not switch the threshold floor
    /// off). `core::floor::quantum` makes the floor's quantum of it.
    pub fn coarsest_step(inputs: &[Source], max_abs: f64) -> f64 {
        inputs.iter().map(|i| i.step(max_abs)).fold(0.0, f64::max)
    }

    /// Absolute coordinates of a record.
    #[inline]
    pub fn xyz(&self, rec: &[u8]) -> [f64; 3] {
        match self {
            Source::Las(l) => {
                let h = &l.header;
                let v = h.format.xyz(rec);
                [0, 1, 2].map(|a| v[a] as f64 * h.scale[a] + h.offset[a])
            }
            Source::Ply { ply: p, .. } => p.xyz(rec),
            Source::E57(_) => e57::Record::xyz_of(rec),
        }
    }

    /// Class of a record (PLY: its uchar classification property, or 0; E57: 0).
    #[inline]
    pub fn class(&self, rec: &[u8]) -> u8 {
        match self {
            Source::Las(l) => l.header.format.class(rec),
            Source::Ply { class_at: c, .. } => c.map(|o| rec[o]).unwrap_or(0),
            Source::E57(_) => 0,
        }
    }

    /// The scan a record belongs to, for E57 (its index in the file); `None` for LAS and PLY.
    #[inline]
    pub fn scan_index(&self, rec: &[u8]) -> Option<u16> {
        match self {
            Source::E57(_) => Some(u16::from_le_bytes([rec[32], rec[33]])),
            _ => None,
        }
    }

    /// Each scan's position (its pose's translation) for E57; empty for LAS and PLY.
    pub fn scan_positions(&self) -> Vec<[f64; 3]> {
        match self {
            Source::E57(e) => e.scans.iter().map(|s| s.translation).collect(),
            _ => Vec::new(),
        }
    }

    /// Withheld flag (never set for PLY and E57).
    #[inline]
    pub fn withheld(&self, rec: &[u8]) -> bool {
        match self {
            Source::Las(l) => l.header.format.withheld(rec),
            Source::Ply { .. } | Source::E57(_) => false,
        }
    }

    /// "LAZ 1.4 format 8", "PLY binary_little_endian" and the like.
    pub fn describe(&self) -> String {
        match self {
            Source::Las(l) => format!(
                "{} {}.{} format {}",
                if l.header.compressed { "LAZ" } else { "LAS" },
                l.header.version.0,
                l.header.version.1,
                l.header.format.0
            ),
            Source::Ply { ply: p, .. } => format!("PLY {}", p.format.ply_name()),
            Source::E57(e) => format!("E57, {} scan(s)", e.scans.len()),
        }
    }

    /// All records, in order and in their streamed layout, when the file is memory-mapped
    /// so (uncompressed LAS): they can be read again without a copy. `None` for LAZ and PLY.
    pub fn mapped_records(&self) -> Option<&[u8]> {
        match self {
            Source::Las(l) => l.mapped_records(),
            Source::Ply { .. } | Source::E57(_) => None,
        }
    }

    /// Streams the records in order in bounded blocks: `f(first_record, records)`.
    pub fn for_each_block(&self, mut f: impl FnMut(u64, &[u8]) -> Result<()>) -> Result<()> {
        match self {
            Source::Las(l) => l.for_each_block(f),
            Source::Ply { ply: p, .. } => {
                let mut inner: Option<Error> = None;
                let r = p.for_each_block(|first, b| {
                    f(first, b).map_err(|e| {
                        inner = Some(e);
                        String::from("stopped")
                    })
                });
                match (r, inner) {
                    (_, Some(e)) => Err(e),
                    (Err(m), None) => Err(Error::bad_as(p.path(), m.fault(), m.to_string())),
                    (Ok(()), None) => Ok(()),
                }
            }
            Source::E57(e) => e.for_each_block(f, |m| Error::bad(&e.path, m)),
        }
    }
}
