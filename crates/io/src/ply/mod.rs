//! PLY (Stanford polygon format) input and output: `ascii`, `binary_little_endian`
//! and `binary_big_endian`, read in streamed blocks and written record by record.
//!
//! Vertices travel as *normalised records*: each vertex packed as its properties in
//! header order, each in little-endian binary of its declared type, whatever the
//! file's format (so an ascii or big-endian file yields the same bytes as the
//! `binary_little_endian` file with the same header). Every vertex property is kept.
//!
//! Every other element is kept as the file holds it: [`PlyInput::out_elements`] declares
//! it again with its properties and types, and [`PlyInput::for_each_raw`] streams its
//! records raw (binary bytes, or ascii lines) for a writer of the same format. Of the
//! `face` element the `vertex_indices` (or `vertex_index`) list is also decoded
//! ([`PlyInput::for_each_face`]). Records that refer to vertices (the face list, an
//! `edge`'s `vertex1`/`vertex2`, any other element's `vertex_indices` list) can be
//! renumbered in place ([`PlyInput::remap_record`]) when vertices are removed.
//!
//! Nothing is allocated from a count in the file without first bounding it by the
//! file size, and every malformed file gives a [`PlyError`] of its kind naming what is
//! wrong (the header line, the vertex or face index, or the byte offset). Messages do
//! not contain the path: the caller adds it.
//!
//! The parts: `header` (parse and check the header against the file size:
//! [`PlyInput::open`]), `read` (vertex blocks, raw records, faces; the ascii and
//! binary readers), `remap` (renumbering vertex references), `write`
//! ([`PlyWriter`]); this module holds the types they share.
//!
//! Ascii bodies are read line by line: one element instance per line (blank lines
//! are skipped), values separated by any ASCII whitespace; integer properties accept
//! integral float spellings (`3.0`), float properties accept integers.

use pointsieve_core::Fault;
use std::path::PathBuf;

mod header;
mod read;
mod remap;
#[cfg(test)]
mod tests;
mod write;

use read::*;
pub use write::{OutElement, PlyWriter};

/// What is wrong with a PLY file, or what failed while reading or writing one. The
/// message names where (header line, element instance, byte offset), not the path.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PlyError {
    /// Opening, reading, seeking, writing or syncing failed (the system's error).
    #[error("{0}")]
    Io(String),
    /// The header is malformed, or declares what is not supported.
    #[error("{0}")]
    Header(String),
    /// The header declares what is not supported (a version, a list of vertex
    /// coordinates).
    #[error("{0}")]
    Unsupported(String),
    /// The file ends before the records its header declares.
    #[error("{0}")]
    Truncated(String),
    /// The body does not hold what the header declares: a value is malformed or out
    /// of range, a vertex index is beyond the vertices.
    #[error("{0}")]
    Body(String),
    /// A writer was given what its header cannot declare, or records that do not
    /// match the counts it declared.
    #[error("{0}")]
    Usage(String),
    /// The caller's callback failed; its message is carried unchanged.
    #[error("{0}")]
    Caller(String),
}

impl PlyError {
    /// The same kind of error with its message rewritten (context added).
    pub fn map(self, f: impl FnOnce(String) -> String) -> PlyError {
        match self {
            PlyError::Io(m) => PlyError::Io(f(m)),
            PlyError::Header(m) => PlyError::Header(f(m)),
            PlyError::Unsupported(m) => PlyError::Unsupported(f(m)),
            PlyError::Truncated(m) => PlyError::Truncated(f(m)),
            PlyError::Body(m) => PlyError::Body(f(m)),
            PlyError::Usage(m) => PlyError::Usage(f(m)),
            PlyError::Caller(m) => PlyError::Caller(f(m)),
        }
    }
}

impl PlyError {
    /// The kind of fault of the file this error is about, as every reader reports it.
    pub fn fault(&self) -> Fault {
        match self {
            PlyError::Io(_) => Fault::Unreadable,
            PlyError::Unsupported(_) => Fault::Unsupported,
            PlyError::Truncated(_) => Fault::Truncated,
            PlyError::Header(_) | PlyError::Body(_) | PlyError::Usage(_) | PlyError::Caller(_) => {
                Fault::Malformed
            }
        }
    }
}

/// Most vertices handed to the callback of [`PlyInput::for_each_block`] at once.
const BLOCK_RECORDS: usize = 50_000;
/// Most bytes in one block (caps the block buffer for very wide records).
const BLOCK_BYTES: usize = 16 << 20;
/// Longest header accepted.
const MAX_HEADER: usize = 4 << 20;
/// Longest ascii body line accepted.
const MAX_LINE: usize = 16 << 20;

/// PLY storage format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyFormat {
    /// `format ascii 1.0`: whitespace-separated text, one element instance a line.
    Ascii,
    /// `format binary_little_endian 1.0`.
    BinaryLittleEndian,
    /// `format binary_big_endian 1.0`.
    BinaryBigEndian,
}

impl PlyFormat {
    /// The name used on the header's `format` line.
    pub fn ply_name(self) -> &'static str {
        match self {
            PlyFormat::Ascii => "ascii",
            PlyFormat::BinaryLittleEndian => "binary_little_endian",
            PlyFormat::BinaryBigEndian => "binary_big_endian",
        }
    }

    fn from_name(s: &str) -> Option<PlyFormat> {
        match s {
            "ascii" => Some(PlyFormat::Ascii),
            "binary_little_endian" => Some(PlyFormat::BinaryLittleEndian),
            "binary_big_endian" => Some(PlyFormat::BinaryBigEndian),
            _ => None,
        }
    }
}

/// Scalar property types.
///
/// Both spellings are accepted on input (`char`/`int8`, `uchar`/`uint8`,
/// `short`/`int16`, `ushort`/`uint16`, `int`/`int32`, `uint`/`uint32`,
/// `float`/`float32`, `double`/`float64`); the classic one is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScalarType {
    /// Signed 8-bit integer (`char`, `int8`).
    I8,
    /// Unsigned 8-bit integer (`uchar`, `uint8`).
    U8,
    /// Signed 16-bit integer (`short`, `int16`).
    I16,
    /// Unsigned 16-bit integer (`ushort`, `uint16`).
    U16,
    /// Signed 32-bit integer (`int`, `int32`).
    I32,
    /// Unsigned 32-bit integer (`uint`, `uint32`).
    U32,
    /// 32-bit IEEE float (`float`, `float32`).
    F32,
    /// 64-bit IEEE float (`double`, `float64`).
    F64,
}

impl ScalarType {
    /// Size in bytes.
    pub fn size(self) -> usize {
        match self {
            ScalarType::I8 | ScalarType::U8 => 1,
            ScalarType::I16 | ScalarType::U16 => 2,
            ScalarType::I32 | ScalarType::U32 | ScalarType::F32 => 4,
            ScalarType::F64 => 8,
        }
    }

    /// The classic PLY name (`char`, `uchar`, `short`, `ushort`, `int`, `uint`,
    /// `float`, `double`), as written in headers.
    pub fn ply_name(self) -> &'static str {
        match self {
            ScalarType::I8 => "char",
            ScalarType::U8 => "uchar",
            ScalarType::I16 => "short",
            ScalarType::U16 => "ushort",
            ScalarType::I32 => "int",
            ScalarType::U32 => "uint",
            ScalarType::F32 => "float",
            ScalarType::F64 => "double",
        }
    }

    fn from_name(s: &str) -> Option<ScalarType> {
        Some(match s {
            "char" | "int8" => ScalarType::I8,
            "uchar" | "uint8" => ScalarType::U8,
            "short" | "int16" => ScalarType::I16,
            "ushort" | "uint16" => ScalarType::U16,
            "int" | "int32" => ScalarType::I32,
            "uint" | "uint32" => ScalarType::U32,
            "float" | "float32" => ScalarType::F32,
            "double" | "float64" => ScalarType::F64,
            _ => return None,
        })
    }

    fn is_float(self) -> bool {
        matches!(self, ScalarType::F32 | ScalarType::F64)
    }

    /// Inclusive value range of an integer type.
    fn int_range(self) -> (i64, i64) {
        match self {
            ScalarType::I8 => (i8::MIN.into(), i8::MAX.into()),
            ScalarType::U8 => (0, u8::MAX.into()),
            ScalarType::I16 => (i16::MIN.into(), i16::MAX.into()),
            ScalarType::U16 => (0, u16::MAX.into()),
            ScalarType::I32 => (i32::MIN.into(), i32::MAX.into()),
            ScalarType::U32 => (0, u32::MAX.into()),
            ScalarType::F32 | ScalarType::F64 => (i64::MIN, i64::MAX),
        }
    }
}

/// One vertex property (scalar only; a list property on the vertex element is an
/// "unsupported" error).
#[derive(Debug, Clone, PartialEq)]
pub struct Property {
    /// The name from the header (`x`, `red`, `nx`, `intensity`, ...).
    pub name: String,
    /// The declared type.
    pub ty: ScalarType,
    /// Byte offset inside a normalised record.
    pub offset: usize,
}

/// Builds a property list with packed offsets from (name, type) pairs.
pub fn layout(props: &[(&str, ScalarType)]) -> Vec<Property> {
    let mut offset = 0;
    props
        .iter()
        .map(|&(name, ty)| {
            let p = Property {
                name: name.to_string(),
                ty,
                offset,
            };
            offset += ty.size();
            p
        })
        .collect()
}

/// A property of any element: scalar, or list (count type, item type).
#[derive(Debug, Clone, Copy)]
enum Kind {
    Scalar(ScalarType),
    List(ScalarType, ScalarType),
}

#[derive(Debug, Clone)]
struct ElemProp {
    name: String,
    kind: Kind,
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: u64,
    props: Vec<ElemProp>,
}

impl Element {
    /// Bytes per instance in binary, if no property is a list.
    fn fixed_size(&self) -> Option<usize> {
        self.props.iter().try_fold(0, |acc, p| match p.kind {
            Kind::Scalar(t) => Some(acc + t.size()),
            Kind::List(..) => None,
        })
    }

    /// Fewest bytes per instance in binary (lists empty).
    fn min_size(&self) -> usize {
        self.props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(t) | Kind::List(t, _) => t.size(),
            })
            .sum()
    }
}

/// An opened PLY file: the parsed header, read again from disk by each pass.
#[derive(Debug)]
pub struct PlyInput {
    /// Storage format of the body.
    pub format: PlyFormat,
    /// Number of vertices declared (and, for binary files, present).
    pub vertex_count: u64,
    /// The vertex properties in header order, with their normalised offsets.
    pub properties: Vec<Property>,
    /// Bytes per normalised record (sum of the property sizes).
    pub record_len: usize,
    /// Text of the header's `comment` lines (after `comment `), in order.
    pub comments: Vec<String>,
    /// Text of the header's `obj_info` lines (after `obj_info `), in order.
    pub obj_info: Vec<String>,
    path: PathBuf,
    elements: Vec<Element>,
    vertex_elem: usize,
    /// (element index, property index) of the face index list.
    face: Option<(usize, usize)>,
    /// Every element other than the vertices whose records refer to vertices, with
    /// the referring properties (see [`is_vertex_ref`]): the face element's list and,
    /// for example, an `edge` element's `vertex1` and `vertex2`. In element order.
    refs: Vec<(usize, Vec<usize>)>,
    /// Offset and type of x, y, z in a normalised record.
    xyz: [(usize, ScalarType); 3],
    header_len: u64,
    header_lines: u64,
}

impl PlyInput {
    /// The file's path.
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }
}

/// The value of property `p` in a normalised record, as f64 (NaN if the record is too
/// short): the one scalar decoder of the crate.
#[inline]
pub fn get(rec: &[u8], p: &Property) -> f64 {
    le_f64(rec, p.offset, p.ty)
}

/// Stores `v` into property `p` of a normalised record: integers rounded and clamped to
/// the type's range, floats converted.
pub fn put(rec: &mut [u8], p: &Property, v: f64) {
    let b = &mut rec[p.offset..p.offset + p.ty.size()];
    if p.ty.is_float() {
        if p.ty == ScalarType::F32 {
            b.copy_from_slice(&(v as f32).to_le_bytes());
        } else {
            b.copy_from_slice(&v.to_le_bytes());
        }
        return;
    }
    let (lo, hi) = p.ty.int_range();
    // The ranges are within ±2^32, exact in f64.
    let i = v.round().clamp(lo as f64, hi as f64) as i64;
    b.copy_from_slice(&i.to_le_bytes()[..p.ty.size()]);
}

/// A value of a little-endian record as f64 (NaN if out of the slice).
#[inline]
fn le_f64(rec: &[u8], off: usize, ty: ScalarType) -> f64 {
    let Some(b) = rec.get(off..off + ty.size()) else {
        return f64::NAN;
    };
    let mut a = [0u8; 8];
    a[..b.len()].copy_from_slice(b);
    value_f64(a, ty)
}

/// The value in the first `ty.size()` bytes of `a` (little-endian) as f64.
#[inline]
fn value_f64(a: [u8; 8], ty: ScalarType) -> f64 {
    let [b0, b1, b2, b3, ..] = a;
    match ty {
        ScalarType::I8 => f64::from(b0 as i8),
        ScalarType::U8 => f64::from(b0),
        ScalarType::I16 => f64::from(i16::from_le_bytes([b0, b1])),
        ScalarType::U16 => f64::from(u16::from_le_bytes([b0, b1])),
        ScalarType::I32 => f64::from(i32::from_le_bytes([b0, b1, b2, b3])),
        ScalarType::U32 => f64::from(u32::from_le_bytes([b0, b1, b2, b3])),
        ScalarType::F32 => f64::from(f32::from_le_bytes([b0, b1, b2, b3])),
        ScalarType::F64 => f64::from_le_bytes(a),
    }
}

/// An integer value in file byte order (floats are truncated; never used for them).
fn int_at(b: &[u8], ty: ScalarType, big: bool) -> i64 {
    let mut a = [0u8; 8];
    let n = ty.size().min(b.len());
    a[..n].copy_from_slice(&b[..n]);
    if big {
        a[..n].reverse();
    }
    let [b0, b1, b2, b3, ..] = a;
    match ty {
        ScalarType::I8 => i64::from(b0 as i8),
        ScalarType::U8 => i64::from(b0),
        ScalarType::I16 => i64::from(i16::from_le_bytes([b0, b1])),
        ScalarType::U16 => i64::from(u16::from_le_bytes([b0, b1])),
        ScalarType::I32 => i64::from(i32::from_le_bytes([b0, b1, b2, b3])),
        ScalarType::U32 => i64::from(u32::from_le_bytes([b0, b1, b2, b3])),
        ScalarType::F32 | ScalarType::F64 => value_f64(a, ty) as i64,
    }
}

/// Whether a property of an element other than the vertices refers to vertices: a
/// scalar named `vertex` and digits (the PLY edge's `vertex1`, `vertex2`) or a list
/// named `vertex_indices` or `vertex_index` (faces, strips).
fn is_vertex_ref(name: &str, kind: Kind) -> bool {
    match kind {
        Kind::Scalar(_) => name
            .strip_prefix("vertex")
            .is_some_and(|d| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit())),
        Kind::List(..) => name == "vertex_indices" || name == "vertex_index",
    }
}

/// A token for an error message, shortened if long.
pub(crate) fn clip(s: &str) -> String {
    if s.chars().count() <= 40 {
        s.to_string()
    } else {
        format!("{}...", s.chars().take(40).collect::<String>())
    }
}
