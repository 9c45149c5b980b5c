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
//! file size, and every malformed file gives an `Err(String)` naming what is wrong
//! (the header line, the vertex or face index, or the byte offset). Messages do not
//! contain the path: the caller adds it.
//!
//! Ascii bodies are read line by line: one element instance per line (blank lines
//! are skipped), values separated by any ASCII whitespace; integer properties accept
//! integral float spellings (`3.0`), float properties accept integers.

use std::fmt::Write as _;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, ErrorKind, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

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

/// What the header says.
struct Header {
    format: PlyFormat,
    elements: Vec<Element>,
    comments: Vec<String>,
    obj_info: Vec<String>,
    len: u64,
    lines: u64,
}

/// Text after a header keyword, less the one separating blank.
fn keyword_text<'a>(line: &'a str, keyword: &str) -> &'a str {
    let rest = &line.trim_start_matches(|c: char| c.is_ascii_whitespace())[keyword.len()..];
    rest.strip_prefix([' ', '\t']).unwrap_or(rest)
}

fn parse_header(lines: &mut Lines) -> Result<Header, String> {
    if !lines.next_raw(MAX_HEADER)? {
        return Err("not a PLY file: it is empty".into());
    }
    if String::from_utf8_lossy(&lines.buf).trim_end() != "ply" {
        return Err("line 1: not a PLY file (the first line must be 'ply')".into());
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut comments = Vec::new();
    let mut obj_info = Vec::new();
    loop {
        if lines.pos > MAX_HEADER as u64 {
            return Err(format!(
                "end_header missing: no end_header in the first {} bytes",
                MAX_HEADER
            ));
        }
        if !lines.next_raw(MAX_HEADER)? {
            return Err(format!(
                "end_header missing: the file ends after header line {}",
                lines.line
            ));
        }
        let n = lines.line;
        let text = String::from_utf8_lossy(&lines.buf);
        let line = text.trim_end_matches(['\r', '\n']);
        let toks: Vec<&str> = line.split_ascii_whitespace().collect();
        let Some(&key) = toks.first() else {
            continue;
        };
        match key {
            "comment" => comments.push(keyword_text(line, key).to_string()),
            "obj_info" => obj_info.push(keyword_text(line, key).to_string()),
            "format" => {
                if format.is_some() {
                    return Err(format!("line {n}: second format line"));
                }
                let (Some(name), Some(version), None) = (toks.get(1), toks.get(2), toks.get(3))
                else {
                    return Err(format!(
                        "line {n}: malformed format line (expected 'format <type> 1.0')"
                    ));
                };
                let f = PlyFormat::from_name(name).ok_or_else(|| {
                    format!(
                        "line {n}: unknown format '{}' (expected ascii, \
                         binary_little_endian or binary_big_endian)",
                        clip(name)
                    )
                })?;
                if version.parse::<f64>().ok() != Some(1.0) {
                    return Err(format!(
                        "line {n}: unsupported PLY version '{}' (expected 1.0)",
                        clip(version)
                    ));
                }
                format = Some(f);
            }
            "element" => {
                let (Some(name), Some(count), None) = (toks.get(1), toks.get(2), toks.get(3))
                else {
                    return Err(format!(
                        "line {n}: malformed element line (expected 'element <name> <count>')"
                    ));
                };
                let count: u64 = count.parse().map_err(|_| {
                    format!(
                        "line {n}: element count '{}' is not a non-negative integer",
                        clip(count)
                    )
                })?;
                if elements.iter().any(|e| e.name == *name) {
                    return Err(format!("line {n}: duplicate element '{}'", clip(name)));
                }
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            "property" => {
                let Some(elem) = elements.last_mut() else {
                    return Err(format!("line {n}: property before any element line"));
                };
                let ty = |s: &str| {
                    ScalarType::from_name(s)
                        .ok_or_else(|| format!("line {n}: unknown property type '{}'", clip(s)))
                };
                let (kind, name) = match toks[1..] {
                    ["list", ct, it, name] => {
                        let (ct, it) = (ty(ct)?, ty(it)?);
                        if ct.is_float() {
                            return Err(format!(
                                "line {n}: list count type must be an integer type, not {}",
                                ct.ply_name()
                            ));
                        }
                        (Kind::List(ct, it), name)
                    }
                    [t, name] if t != "list" => (Kind::Scalar(ty(t)?), name),
                    _ => {
                        return Err(format!(
                            "line {n}: malformed property line (expected 'property <type> \
                             <name>' or 'property list <count type> <item type> <name>')"
                        ));
                    }
                };
                if elem.props.iter().any(|p| p.name == name) {
                    return Err(format!(
                        "line {n}: duplicate property '{}' in element '{}'",
                        clip(name),
                        clip(&elem.name)
                    ));
                }
                if elem.name == "vertex" && matches!(kind, Kind::List(..)) {
                    return Err(format!(
                        "line {n}: vertex property '{}' is a list: unsupported",
                        clip(name)
                    ));
                }
                if elem.name != "vertex"
                    && is_vertex_ref(name, kind)
                    && let Kind::Scalar(it) | Kind::List(_, it) = kind
                    && it.is_float()
                {
                    let what = if matches!(kind, Kind::List(..)) {
                        "list '{}' must have integer items"
                    } else {
                        "property '{}' must be of an integer type"
                    }
                    .replace("{}", &clip(name));
                    return Err(format!(
                        "line {n}: {} {what}, not {}",
                        clip(&elem.name),
                        it.ply_name()
                    ));
                }
                elem.props.push(ElemProp {
                    name: name.to_string(),
                    kind,
                });
            }
            "end_header" => break,
            other
                if other.parse::<f64>().is_ok()
                    || line
                        .contains(|c: char| (c.is_control() && c != '\t') || c == '\u{fffd}') =>
            {
                return Err(format!(
                    "line {n}: end_header missing (found body data where a header line \
                     was expected)"
                ));
            }
            other => {
                return Err(format!(
                    "line {n}: unknown header keyword '{}'",
                    clip(other)
                ));
            }
        }
    }
    let format = format.ok_or("PLY has no format line")?;
    Ok(Header {
        format,
        elements,
        comments,
        obj_info,
        len: lines.pos,
        lines: lines.line,
    })
}

/// Checks that the body can hold what the header declares (binary: the fixed parts
/// exactly, lists as empty; ascii: two bytes per value), so that no count from the
/// header exceeds what the file can hold.
fn check_body(h: &Header, file_len: u64) -> Result<(), String> {
    let body = u128::from(file_len.saturating_sub(h.len));
    let ascii = h.format == PlyFormat::Ascii;
    // A missing final newline saves one byte in ascii.
    let avail = body + u128::from(ascii);
    let mut need: u128 = 0;
    let mut exact = true;
    for e in &h.elements {
        let min = if ascii {
            2 * e.props.len() as u128
        } else {
            e.min_size() as u128
        };
        let total = need + u128::from(e.count) * min;
        let fixed = !ascii && e.fixed_size().is_some();
        if total > avail {
            if exact && fixed {
                let fit = (avail - need) / min;
                return Err(format!(
                    "{} {fit} of {}: file ends at byte {file_len}",
                    clip(&e.name),
                    e.count
                ));
            }
            return Err(format!(
                "body too short: element '{}' declares {} instances, which need at least \
                 {total} bytes after the header (with the elements before it), but the body \
                 has {body} bytes",
                clip(&e.name),
                e.count
            ));
        }
        need = total;
        exact &= fixed;
    }
    Ok(())
}

impl PlyInput {
    /// Opens `path`, parses and validates the header, and for binary formats checks
    /// that the body is long enough for what the header declares.
    pub fn open(path: &Path) -> Result<PlyInput, String> {
        let file = File::open(path).map_err(|e| format!("cannot open: {e}"))?;
        let file_len = file
            .metadata()
            .map_err(|e| format!("cannot read metadata: {e}"))?
            .len();
        let mut lines = Lines::new(BufReader::with_capacity(64 << 10, file), 0, 0);
        let h = parse_header(&mut lines)?;
        let vertex_elem = h
            .elements
            .iter()
            .position(|e| e.name == "vertex")
            .ok_or("PLY has no vertex element")?;
        let ve = &h.elements[vertex_elem];
        let mut properties = Vec::with_capacity(ve.props.len());
        let mut offset = 0;
        for p in &ve.props {
            let Kind::Scalar(ty) = p.kind else {
                return Err(format!(
                    "vertex property '{}' is a list: unsupported",
                    p.name
                ));
            };
            properties.push(Property {
                name: p.name.clone(),
                ty,
                offset,
            });
            offset += ty.size();
        }
        let mut xyz = [(0, ScalarType::F64); 3];
        for (k, axis) in ["x", "y", "z"].iter().enumerate() {
            let p = properties
                .iter()
                .find(|p| p.name == *axis)
                .ok_or_else(|| format!("PLY has no {axis} property"))?;
            xyz[k] = (p.offset, p.ty);
        }
        let face = h
            .elements
            .iter()
            .position(|e| e.name == "face")
            .and_then(|fe| {
                h.elements[fe]
                    .props
                    .iter()
                    .position(|p| {
                        matches!(p.kind, Kind::List(..))
                            && (p.name == "vertex_indices" || p.name == "vertex_index")
                    })
                    .map(|fp| (fe, fp))
            });
        let refs = h
            .elements
            .iter()
            .enumerate()
            .filter(|&(i, _)| i != vertex_elem)
            .filter_map(|(i, e)| {
                let ps: Vec<usize> = if let Some((fe, fp)) = face
                    && fe == i
                {
                    vec![fp]
                } else {
                    (e.props.iter().enumerate())
                        .filter(|(_, p)| is_vertex_ref(&p.name, p.kind))
                        .map(|(pi, _)| pi)
                        .collect()
                };
                (!ps.is_empty()).then_some((i, ps))
            })
            .collect();
        check_body(&h, file_len)?;
        Ok(PlyInput {
            format: h.format,
            vertex_count: ve.count,
            properties,
            record_len: offset,
            comments: h.comments,
            obj_info: h.obj_info,
            path: path.to_path_buf(),
            vertex_elem,
            face,
            refs,
            xyz,
            header_len: h.len,
            header_lines: h.lines,
            elements: h.elements,
        })
    }

    /// Vertices per block: at most 50 000, fewer for very wide records.
    fn block_records(&self) -> usize {
        BLOCK_RECORDS.min((BLOCK_BYTES / self.record_len.max(1)).max(1))
    }

    /// Streams vertices in order, in blocks of at most 50 000, as normalised records
    /// (each property little-endian in its declared type, packed in header order):
    /// `f(first_vertex_index, bytes)` with `bytes.len()` a multiple of `record_len`.
    /// Fails on a short body, a malformed ascii value or a non-finite x, y or z.
    pub fn for_each_block(
        &self,
        mut f: impl FnMut(u64, &[u8]) -> Result<(), String>,
    ) -> Result<(), String> {
        let n = self.vertex_count;
        if n == 0 {
            return Ok(());
        }
        let rec = self.record_len;
        let per = self.block_records();
        // per.min(n) is bounded by BLOCK_RECORDS and per * rec by BLOCK_BYTES.
        let mut buf = vec![0u8; per.min(usize::try_from(n).unwrap_or(per)) * rec];
        if self.format == PlyFormat::Ascii {
            let mut l = self.lines_at(self.vertex_elem)?;
            let mut first = 0u64;
            let mut filled = 0usize;
            for i in 0..n {
                if !l.next_nonblank()? {
                    return Err(format!(
                        "vertex {i} of {n}: file ends at byte {} (line {})",
                        l.pos, l.line
                    ));
                }
                let r = &mut buf[filled * rec..(filled + 1) * rec];
                parse_vertex_line(&l.buf, &self.properties, r)
                    .map_err(|e| format!("line {} (vertex {i}): {e}", l.line))?;
                if !self.xyz(r).iter().all(|v| v.is_finite()) {
                    return Err(format!(
                        "vertex {i}: coordinate is not finite (line {})",
                        l.line
                    ));
                }
                filled += 1;
                if filled == per {
                    f(first, &buf)?;
                    first += filled as u64;
                    filled = 0;
                }
            }
            if filled > 0 {
                f(first, &buf[..filled * rec])?;
            }
            return Ok(());
        }
        let mut b = self.bin_at(self.vertex_elem)?;
        let big = self.format == PlyFormat::BinaryBigEndian;
        let check = self.xyz.iter().any(|&(_, t)| t.is_float());
        let mut first = 0u64;
        while first < n {
            let m = (n - first).min(per as u64) as usize;
            let block = &mut buf[..m * rec];
            let got = b
                .fill(block)
                .map_err(|e| format!("vertex {first} of {n}: {e}"))?;
            if got < block.len() {
                return Err(format!(
                    "vertex {} of {n}: file ends at byte {}",
                    first + (got / rec) as u64,
                    b.pos
                ));
            }
            if big {
                for r in block.chunks_exact_mut(rec) {
                    for p in &self.properties {
                        r[p.offset..p.offset + p.ty.size()].reverse();
                    }
                }
            }
            if check {
                for (k, r) in block.chunks_exact(rec).enumerate() {
                    if !self.xyz(r).iter().all(|v| v.is_finite()) {
                        return Err(format!(
                            "vertex {}: coordinate is not finite",
                            first + k as u64
                        ));
                    }
                }
            }
            f(first, block)?;
            first += m as u64;
        }
        Ok(())
    }

    /// x, y, z of a normalised record as f64, whatever their declared types
    /// (NaN for a coordinate the slice is too short to hold).
    #[inline]
    pub fn xyz(&self, rec: &[u8]) -> [f64; 3] {
        let [(ox, tx), (oy, ty), (oz, tz)] = self.xyz;
        [
            le_f64(rec, ox, tx),
            le_f64(rec, oy, ty),
            le_f64(rec, oz, tz),
        ]
    }

    /// Number of faces (0 if there is no `face` element with a `vertex_indices` or
    /// `vertex_index` list).
    pub fn face_count(&self) -> u64 {
        self.face.map_or(0, |(fe, _)| self.elements[fe].count)
    }

    /// The header's elements as an output would declare them, in order: the vertex
    /// element (its lines come from the writer's properties) with `vertex_count`, the
    /// elements listed in `counts` (element index, records kept) with those counts,
    /// every other element as it is, with its properties and their types.
    pub fn out_elements(&self, vertex_count: u64, counts: &[(usize, u64)]) -> Vec<OutElement> {
        self.elements
            .iter()
            .enumerate()
            .map(|(i, e)| {
                if i == self.vertex_elem {
                    return OutElement {
                        name: e.name.clone(),
                        count: vertex_count,
                        decl: None,
                    };
                }
                let mut d = String::new();
                for p in &e.props {
                    let _ = match p.kind {
                        Kind::Scalar(t) => writeln!(d, "property {} {}", t.ply_name(), p.name),
                        Kind::List(c, t) => writeln!(
                            d,
                            "property list {} {} {}",
                            c.ply_name(),
                            t.ply_name(),
                            p.name
                        ),
                    };
                }
                let count = counts
                    .iter()
                    .find(|&&(ce, _)| ce == i)
                    .map_or(e.count, |&(_, c)| c);
                OutElement {
                    name: e.name.clone(),
                    count,
                    decl: Some(d),
                }
            })
            .collect()
    }

    /// The declared types of x, y and z.
    pub fn coordinate_types(&self) -> [ScalarType; 3] {
        self.xyz.map(|(_, t)| t)
    }

    /// Number of elements in the header.
    pub fn element_len(&self) -> usize {
        self.elements.len()
    }

    /// Index of the vertex element.
    pub fn vertex_element(&self) -> usize {
        self.vertex_elem
    }

    /// Index of the face element with a `vertex_indices` or `vertex_index` list.
    pub fn face_element(&self) -> Option<usize> {
        self.face.map(|(fe, _)| fe)
    }

    /// The elements whose records refer to vertices (renumbered by
    /// [`PlyInput::remap_record`] when vertices are removed), in element order: the
    /// face element and any other with an integer `vertex<digits>` property (an
    /// `edge`'s `vertex1`, `vertex2`) or a `vertex_indices`/`vertex_index` list.
    pub fn ref_elements(&self) -> impl Iterator<Item = usize> + '_ {
        self.refs.iter().map(|(e, _)| *e)
    }

    /// Name of element `elem`.
    pub fn element_name(&self, elem: usize) -> &str {
        &self.elements[elem].name
    }

    /// One line per element for `info`: name, count and properties with their types.
    pub fn element_summaries(&self) -> Vec<String> {
        self.elements
            .iter()
            .map(|e| {
                let props: Vec<String> = e
                    .props
                    .iter()
                    .map(|p| match p.kind {
                        Kind::Scalar(t) => format!("{} {}", t.ply_name(), p.name),
                        Kind::List(c, t) => {
                            format!("list {} {} {}", c.ply_name(), t.ply_name(), p.name)
                        }
                    })
                    .collect();
                format!("{} {}: {}", e.name, e.count, props.join(", "))
            })
            .collect()
    }

    /// Streams the records of element `elem` (not the vertex element) as the file holds
    /// them: binary bytes in the file's byte order (list counts included), or the ascii
    /// line without its line break and trailing blanks. `f(index, record)`.
    pub fn for_each_raw(
        &self,
        elem: usize,
        mut f: impl FnMut(u64, &[u8]) -> Result<(), String>,
    ) -> Result<(), String> {
        let e = &self.elements[elem];
        let n = e.count;
        if self.format == PlyFormat::Ascii {
            if e.props.is_empty() {
                for i in 0..n {
                    f(i, &[])?;
                }
                return Ok(());
            }
            let mut l = self.lines_at(elem)?;
            for i in 0..n {
                if !l.next_nonblank()? {
                    return Err(format!(
                        "{} {i} of {n}: file ends at byte {} (line {})",
                        clip(&e.name),
                        l.pos,
                        l.line
                    ));
                }
                let end = l
                    .buf
                    .iter()
                    .rposition(|b| !b.is_ascii_whitespace())
                    .map_or(0, |k| k + 1);
                let start = l
                    .buf
                    .iter()
                    .position(|b| !b.is_ascii_whitespace())
                    .unwrap_or(0);
                f(i, &l.buf[start..end])?;
            }
            return Ok(());
        }
        let mut b = self.bin_at(elem)?;
        let mut rec: Vec<u8> = Vec::new();
        for i in 0..n {
            rec.clear();
            let ctx = |m: String| format!("{} {i} of {n}: {m}", clip(&e.name));
            for p in &e.props {
                let (ct, it) = match p.kind {
                    Kind::Scalar(t) => (None, t),
                    Kind::List(ct, it) => (Some(ct), it),
                };
                let items = match ct {
                    None => 1,
                    Some(ct) => {
                        let at = rec.len();
                        rec.resize(at + ct.size(), 0);
                        b.read(&mut rec[at..]).map_err(ctx)?;
                        let c = int_at(&rec[at..], ct, b.big);
                        if c < 0 {
                            return Err(ctx(format!("negative list count {c}")));
                        }
                        c as u64
                    }
                };
                let bytes = items * it.size() as u64;
                if bytes > b.len.saturating_sub(b.pos) {
                    return Err(ctx(format!("file ends at byte {}", b.len)));
                }
                // Bounded by the file size just above.
                let at = rec.len();
                rec.resize(at + bytes as usize, 0);
                b.read(&mut rec[at..]).map_err(ctx)?;
            }
            f(i, &rec)?;
        }
        Ok(())
    }

    /// A record of element `elem` (as [`PlyInput::for_each_raw`] gives it) with its
    /// vertex references renumbered by `map` (`u64::MAX`: the vertex is gone), into
    /// `out` in the same format and types. A record that loses a vertex: a face, or one
    /// with a scalar reference (an edge), is dropped (`Ok(false)`, `out` unspecified);
    /// in a strip's list (element name with `strip`) the vertex becomes a restart mark
    /// -1 (the strip splits there; no leading, trailing or doubled marks); from any other
    /// list (a `range_grid` cell) it is taken out. Every reference is checked: an index
    /// outside `map` is an error, except -1 inside a list (a strip's restart mark), kept.
    pub fn remap_record(
        &self,
        elem: usize,
        rec: &[u8],
        map: &[u64],
        out: &mut Vec<u8>,
    ) -> Result<bool, String> {
        let e = &self.elements[elem];
        let none: &[usize] = &[];
        let refs = (self.refs.iter().find(|(re, _)| *re == elem)).map_or(none, |(_, ps)| ps);
        let is_face = self.face.is_some_and(|(fe, _)| fe == elem);
        let strip = e.name.contains("strip");
        // Some(new index), None if the vertex is gone; -1 in a list stays -1.
        let new = |v: i64, pi: usize, list: bool| -> Result<Option<i64>, String> {
            if list && v == -1 {
                return Ok(Some(-1));
            }
            match usize::try_from(v).ok().and_then(|i| map.get(i)) {
                Some(&m) => Ok((m != u64::MAX).then_some(m as i64)),
                None => Err(format!(
                    "'{}' vertex index {v} out of range ({} vertices)",
                    clip(&e.props[pi].name),
                    map.len()
                )),
            }
        };
        let mut lost = false;
        // Emits the new items of a reference list, from the old ones; gives (a face lost
        // a vertex, items emitted). A strip's marks are held back until a vertex follows
        // one, so none leads, trails or doubles. Nothing is allocated (records stream).
        let relist = |old: &mut dyn Iterator<Item = Result<i64, String>>,
                      pi: usize,
                      emit: &mut dyn FnMut(i64)|
         -> Result<(bool, usize), String> {
            let (mut lost, mut n, mut mark) = (false, 0usize, false);
            for v in old {
                let m = match new(v?, pi, true)? {
                    Some(m) => m,
                    None if is_face => {
                        lost = true;
                        continue;
                    }
                    None if strip => -1,
                    None => continue,
                };
                if strip && m == -1 {
                    mark = n > 0;
                    continue;
                }
                if mark {
                    emit(-1);
                    n += 1;
                    mark = false;
                }
                emit(m);
                n += 1;
            }
            Ok((lost, n))
        };
        out.clear();
        if self.format == PlyFormat::Ascii {
            let s = as_text(rec)?;
            let mut toks = s.split_ascii_whitespace();
            let mut words: Vec<String> = Vec::new();
            for (pi, p) in e.props.iter().enumerate() {
                let is_ref = refs.contains(&pi);
                let missing = || format!("too few values (property '{}' missing)", clip(&p.name));
                match p.kind {
                    Kind::Scalar(_) if is_ref => {
                        let v = parse_int(toks.next().ok_or_else(missing)?)?;
                        match new(v, pi, false)? {
                            Some(m) => words.push(m.to_string()),
                            None => lost = true,
                        }
                    }
                    Kind::Scalar(_) => words.push(toks.next().ok_or_else(missing)?.to_string()),
                    Kind::List(ct, _) => {
                        let c = parse_int(toks.next().ok_or_else(missing)?)?;
                        if c < 0 || c > ct.int_range().1 {
                            return Err(format!(
                                "list '{}' count {c} is out of range for {}",
                                clip(&p.name),
                                ct.ply_name()
                            ));
                        }
                        let slot = words.len();
                        words.push(c.to_string());
                        let mut seen = 0i64;
                        let mut old = (&mut toks).take(c as usize).inspect(|_| seen += 1);
                        if is_ref {
                            let mut ints = (&mut old).map(parse_int);
                            let (l, n) = relist(&mut ints, pi, &mut |v| words.push(v.to_string()))?;
                            lost |= l;
                            words[slot] = n.to_string();
                        } else {
                            words.extend(old.map(str::to_string));
                        }
                        if seen < c {
                            return Err(format!(
                                "list '{}' has fewer than {c} values",
                                clip(&p.name)
                            ));
                        }
                    }
                }
            }
            if toks.next().is_some() {
                return Err("extra values after the last property".into());
            }
            out.extend_from_slice(words.join(" ").as_bytes());
            return Ok(!lost);
        }
        let big = self.format == PlyFormat::BinaryBigEndian;
        let short = || format!("{} record shorter than its properties", clip(&e.name));
        // `v` in type `t` and the file's byte order at `out[at..]` (v is -1 or at most an
        // index of the same property, or a count below the old one, so it fits).
        let put = |out: &mut [u8], t: ScalarType, v: i64| {
            let mut le = v.to_le_bytes();
            if big {
                le[..t.size()].reverse();
            }
            out.copy_from_slice(&le[..t.size()]);
        };
        let push = |out: &mut Vec<u8>, t: ScalarType, v: i64| {
            let at = out.len();
            out.resize(at + t.size(), 0);
            put(&mut out[at..], t, v);
        };
        let mut at = 0usize;
        for (pi, p) in e.props.iter().enumerate() {
            let is_ref = refs.contains(&pi);
            match p.kind {
                Kind::Scalar(t) => {
                    let b = rec.get(at..at + t.size()).ok_or_else(short)?;
                    at += t.size();
                    if !is_ref {
                        out.extend_from_slice(b);
                        continue;
                    }
                    match new(int_at(b, t, big), pi, false)? {
                        Some(m) => push(out, t, m),
                        None => lost = true,
                    }
                }
                Kind::List(ct, it) => {
                    let cb = rec.get(at..at + ct.size()).ok_or_else(short)?;
                    let c = int_at(cb, ct, big);
                    if c < 0 {
                        return Err(format!("negative list count {c}"));
                    }
                    let body = rec
                        .get(at + ct.size()..at + ct.size() + c as usize * it.size())
                        .ok_or_else(short)?;
                    at += ct.size() + body.len();
                    out.extend_from_slice(cb);
                    if !is_ref {
                        out.extend_from_slice(body);
                        continue;
                    }
                    // The count is written once the items are known.
                    let slot = out.len() - ct.size();
                    let mut ints = body.chunks_exact(it.size()).map(|b| Ok(int_at(b, it, big)));
                    let (l, n) = relist(&mut ints, pi, &mut |v| push(out, it, v))?;
                    lost |= l;
                    put(&mut out[slot..slot + ct.size()], ct, n as i64);
                }
            }
        }
        Ok(!lost)
    }

    /// Streams faces in order: `f(vertex_indices)` for each face. Only the
    /// `vertex_indices` (or `vertex_index`) list is read; other face properties are
    /// dropped. Every index is checked to be below `vertex_count`.
    pub fn for_each_face(
        &self,
        mut f: impl FnMut(&[u64]) -> Result<(), String>,
    ) -> Result<(), String> {
        let Some((fe, fp)) = self.face else {
            return Ok(());
        };
        let elem = &self.elements[fe];
        let n = elem.count;
        let vc = self.vertex_count;
        let mut idx: Vec<u64> = Vec::new();
        if self.format == PlyFormat::Ascii {
            let mut l = self.lines_at(fe)?;
            for i in 0..n {
                if !l.next_nonblank()? {
                    return Err(format!(
                        "face {i} of {n}: file ends at byte {} (line {})",
                        l.pos, l.line
                    ));
                }
                idx.clear();
                parse_face_line(&l.buf, elem, fp, vc, &mut idx)
                    .map_err(|e| format!("line {} (face {i}): {e}", l.line))?;
                f(&idx)?;
            }
            return Ok(());
        }
        let mut b = self.bin_at(fe)?;
        let mut scratch = Vec::new();
        for i in 0..n {
            idx.clear();
            let ctx = |e: String| format!("face {i} of {n}: {e}");
            for (pi, p) in elem.props.iter().enumerate() {
                match p.kind {
                    Kind::Scalar(t) => b.skip(t.size() as u64).map_err(ctx)?,
                    Kind::List(ct, it) => {
                        let c = b.read_count(ct).map_err(ctx)?;
                        let bytes = c * it.size() as u64;
                        if pi != fp {
                            b.skip(bytes).map_err(ctx)?;
                            continue;
                        }
                        if bytes > b.len.saturating_sub(b.pos) {
                            return Err(ctx(format!("file ends at byte {}", b.len)));
                        }
                        // Bounded by the file size just above.
                        scratch.resize(bytes as usize, 0);
                        b.read(&mut scratch).map_err(ctx)?;
                        for v in scratch.chunks_exact(it.size()) {
                            let v = int_at(v, it, b.big);
                            if v < 0 || v as u64 >= vc {
                                return Err(format!(
                                    "face {i}: vertex index {v} out of range ({vc} vertices)"
                                ));
                            }
                            idx.push(v as u64);
                        }
                    }
                }
            }
            f(&idx)?;
        }
        Ok(())
    }

    /// Opens the body and positions a reader at the start of element `target`.
    fn open_body(&self) -> Result<(BufReader<File>, u64), String> {
        let mut file = File::open(&self.path).map_err(|e| format!("cannot reopen: {e}"))?;
        let len = file
            .metadata()
            .map_err(|e| format!("cannot read metadata: {e}"))?
            .len();
        file.seek(SeekFrom::Start(self.header_len))
            .map_err(|e| format!("cannot seek to byte {}: {e}", self.header_len))?;
        Ok((BufReader::with_capacity(256 << 10, file), len))
    }

    fn bin_at(&self, target: usize) -> Result<Bin, String> {
        let (r, len) = self.open_body()?;
        let mut b = Bin {
            r,
            pos: self.header_len,
            len,
            big: self.format == PlyFormat::BinaryBigEndian,
        };
        for e in &self.elements[..target] {
            b.skip_element(e)?;
        }
        Ok(b)
    }

    fn lines_at(&self, target: usize) -> Result<Lines, String> {
        let (r, _) = self.open_body()?;
        let mut l = Lines::new(r, self.header_lines, self.header_len);
        for e in &self.elements[..target] {
            if e.props.is_empty() {
                continue;
            }
            for i in 0..e.count {
                if !l.next_nonblank()? {
                    return Err(format!(
                        "{} {i} of {}: file ends at byte {} (line {})",
                        clip(&e.name),
                        e.count,
                        l.pos,
                        l.line
                    ));
                }
            }
        }
        Ok(l)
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

/// An ascii integer: plain, or a float spelling of an integral value.
fn parse_int(tok: &str) -> Result<i64, String> {
    if let Ok(v) = tok.parse::<i64>() {
        return Ok(v);
    }
    match tok.parse::<f64>() {
        Ok(v) if v.is_finite() && v.fract() == 0.0 && v.abs() < 9.2e18 => Ok(v as i64),
        Ok(_) => Err(format!("'{}' is not an integer", clip(tok))),
        Err(_) => Err(format!("'{}' is not a number", clip(tok))),
    }
}

/// Parses one ascii value of type `ty` into `dst` (little-endian, `ty.size()` bytes).
fn put_ascii(tok: &str, ty: ScalarType, dst: &mut [u8]) -> Result<(), String> {
    let bad = || format!("'{}' is not a number", clip(tok));
    match ty {
        ScalarType::F32 => {
            dst.copy_from_slice(&tok.parse::<f32>().map_err(|_| bad())?.to_le_bytes())
        }
        ScalarType::F64 => {
            dst.copy_from_slice(&tok.parse::<f64>().map_err(|_| bad())?.to_le_bytes())
        }
        _ => {
            let v = parse_int(tok)?;
            let (lo, hi) = ty.int_range();
            if v < lo || v > hi {
                return Err(format!("{v} is out of range for {}", ty.ply_name()));
            }
            dst.copy_from_slice(&v.to_le_bytes()[..ty.size()]);
        }
    }
    Ok(())
}

fn as_text(line: &[u8]) -> Result<&str, String> {
    std::str::from_utf8(line)
        .map_err(|e| format!("not text (bad byte at column {})", e.valid_up_to() + 1))
}

/// Parses an ascii vertex line into a normalised record.
fn parse_vertex_line(line: &[u8], props: &[Property], rec: &mut [u8]) -> Result<(), String> {
    let s = as_text(line)?;
    let mut toks = s.split_ascii_whitespace();
    let count_err = || {
        format!(
            "expected {} values, found {}",
            props.len(),
            s.split_ascii_whitespace().count()
        )
    };
    for p in props {
        let tok = toks.next().ok_or_else(count_err)?;
        put_ascii(tok, p.ty, &mut rec[p.offset..p.offset + p.ty.size()])
            .map_err(|e| format!("property '{}': {e}", p.name))?;
    }
    if toks.next().is_some() {
        return Err(count_err());
    }
    Ok(())
}

/// Parses an ascii face line, collecting the list `fp` into `idx`.
fn parse_face_line(
    line: &[u8],
    elem: &Element,
    fp: usize,
    vc: u64,
    idx: &mut Vec<u64>,
) -> Result<(), String> {
    let s = as_text(line)?;
    let mut toks = s.split_ascii_whitespace();
    for (pi, p) in elem.props.iter().enumerate() {
        let missing = || format!("too few values (property '{}' missing)", p.name);
        let tok = toks.next().ok_or_else(missing)?;
        let Kind::List(ct, _) = p.kind else {
            continue;
        };
        let c = parse_int(tok).map_err(|e| format!("list '{}' count: {e}", p.name))?;
        let (_, hi) = ct.int_range();
        if c < 0 || c > hi {
            return Err(format!(
                "list '{}' count {c} is out of range for {}",
                p.name,
                ct.ply_name()
            ));
        }
        for _ in 0..c {
            let tok = toks
                .next()
                .ok_or_else(|| format!("list '{}' has fewer than {c} values", p.name))?;
            if pi == fp {
                let v = parse_int(tok).map_err(|e| format!("list '{}': {e}", p.name))?;
                if v < 0 || v as u64 >= vc {
                    return Err(format!("vertex index {v} out of range ({vc} vertices)"));
                }
                idx.push(v as u64);
            }
        }
    }
    if toks.next().is_some() {
        return Err("extra values after the last property".into());
    }
    Ok(())
}

/// Bounded line reader tracking the line number and byte position.
struct Lines {
    r: BufReader<File>,
    buf: Vec<u8>,
    /// Number of the line in `buf` (1-based; lines read so far).
    line: u64,
    /// Byte offset just after the line in `buf`.
    pos: u64,
}

impl Lines {
    fn new(r: BufReader<File>, line: u64, pos: u64) -> Lines {
        Lines {
            r,
            buf: Vec::new(),
            line,
            pos,
        }
    }

    /// Reads the next line (without its `\n`) into `buf`; false at end of file.
    fn next_raw(&mut self, limit: usize) -> Result<bool, String> {
        self.buf.clear();
        loop {
            let avail = match self.r.fill_buf() {
                Ok(a) => a,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) => return Err(format!("read error at byte {}: {e}", self.pos)),
            };
            if avail.is_empty() {
                if self.buf.is_empty() {
                    return Ok(false);
                }
                self.line += 1;
                return Ok(true);
            }
            let (take, done) = match avail.iter().position(|&b| b == b'\n') {
                Some(i) => (i, true),
                None => (avail.len(), false),
            };
            if self.buf.len() + take > limit {
                return Err(format!("line {}: longer than {limit} bytes", self.line + 1));
            }
            self.buf.extend_from_slice(&avail[..take]);
            let used = take + usize::from(done);
            self.r.consume(used);
            self.pos += used as u64;
            if done {
                self.line += 1;
                return Ok(true);
            }
        }
    }

    /// Reads the next line that is not blank; false at end of file.
    fn next_nonblank(&mut self) -> Result<bool, String> {
        loop {
            if !self.next_raw(MAX_LINE)? {
                return Ok(false);
            }
            if self.buf.iter().any(|b| !b.is_ascii_whitespace()) {
                return Ok(true);
            }
        }
    }
}

/// Binary body reader tracking the byte position.
struct Bin {
    r: BufReader<File>,
    pos: u64,
    len: u64,
    big: bool,
}

impl Bin {
    /// Reads as much of `buf` as the file holds; returns the bytes read.
    fn fill(&mut self, buf: &mut [u8]) -> Result<usize, String> {
        let mut got = 0;
        while got < buf.len() {
            match self.r.read(&mut buf[got..]) {
                Ok(0) => break,
                Ok(k) => got += k,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(format!("read error at byte {}: {e}", self.pos + got as u64));
                }
            }
        }
        self.pos += got as u64;
        Ok(got)
    }

    fn read(&mut self, buf: &mut [u8]) -> Result<(), String> {
        if self.fill(buf)? < buf.len() {
            return Err(format!("file ends at byte {}", self.pos));
        }
        Ok(())
    }

    fn skip(&mut self, n: u64) -> Result<(), String> {
        if n > self.len.saturating_sub(self.pos) {
            return Err(format!("file ends at byte {}", self.len));
        }
        // n <= len < 2^63.
        self.r
            .seek_relative(n as i64)
            .map_err(|e| format!("cannot seek at byte {}: {e}", self.pos))?;
        self.pos += n;
        Ok(())
    }

    /// Reads a list count (must be non-negative).
    fn read_count(&mut self, ct: ScalarType) -> Result<u64, String> {
        let mut b = [0u8; 8];
        let n = ct.size();
        self.read(&mut b[..n])?;
        let v = int_at(&b[..n], ct, self.big);
        if v < 0 {
            return Err(format!(
                "negative list count {v} at byte {}",
                self.pos - n as u64
            ));
        }
        Ok(v as u64)
    }

    fn skip_element(&mut self, e: &Element) -> Result<(), String> {
        if let Some(size) = e.fixed_size() {
            let total = u128::from(e.count) * size as u128;
            let rem = self.len.saturating_sub(self.pos);
            if total > u128::from(rem) {
                // total > rem >= 0, so size > 0.
                return Err(format!(
                    "{} {} of {}: file ends at byte {}",
                    clip(&e.name),
                    rem / size as u64,
                    e.count,
                    self.len
                ));
            }
            return self.skip(total as u64);
        }
        for i in 0..e.count {
            for p in &e.props {
                let r = match p.kind {
                    Kind::Scalar(t) => self.skip(t.size() as u64),
                    Kind::List(ct, it) => self
                        .read_count(ct)
                        .and_then(|c| self.skip(c * it.size() as u64)),
                };
                r.map_err(|m| format!("{} {i} of {}: {m}", clip(&e.name), e.count))?;
            }
        }
        Ok(())
    }
}

/// One element of an output header, in the order the body holds them.
#[derive(Debug, Clone, PartialEq)]
pub struct OutElement {
    /// The element's name.
    pub name: String,
    /// Its instance count.
    pub count: u64,
    /// Its `property` lines (each ending in a line break); `None` for the vertex element,
    /// whose lines come from the writer's properties.
    pub decl: Option<String>,
}

/// Writes a PLY: header from the properties and elements, vertices as normalised
/// records (converted to the chosen format), other elements' records as given (already
/// in the output's format: copied from an input of the same format, or faces
/// `list uchar int vertex_indices` through [`PlyWriter::write_face`]).
pub struct PlyWriter {
    out: BufWriter<File>,
    format: PlyFormat,
    props: Vec<Property>,
    record_len: usize,
    vertex_count: u64,
    elements: Vec<OutElement>,
    /// The element being written and the records written of it.
    cur: usize,
    done: u64,
    vertices: u64,
    faces: u64,
    scratch: Vec<u8>,
    text: String,
}

impl PlyWriter {
    /// Creates `path` (the caller passes a temporary path and renames it later) and
    /// writes the header. `properties` must be packed in order (as [`layout`] or
    /// [`PlyInput::properties`] give them); `vertex_count` and `face_count` must be
    /// known up front (no face element is written when `face_count` is 0); the
    /// comments are copied as `comment` lines.
    pub fn create(
        path: &Path,
        format: PlyFormat,
        properties: &[Property],
        vertex_count: u64,
        face_count: u64,
        comments: &[String],
    ) -> Result<PlyWriter, String> {
        let file = File::create(path).map_err(|e| format!("cannot create: {e}"))?;
        PlyWriter::create_with_info(
            file,
            format,
            properties,
            vertex_count,
            face_count,
            comments,
            &[],
        )
    }

    /// Like [`PlyWriter::create`] on an open file, also writing `obj_info` lines (as
    /// [`PlyInput::obj_info`] gives them).
    pub fn create_with_info(
        file: File,
        format: PlyFormat,
        properties: &[Property],
        vertex_count: u64,
        face_count: u64,
        comments: &[String],
        obj_info: &[String],
    ) -> Result<PlyWriter, String> {
        let mut elements = vec![OutElement {
            name: "vertex".into(),
            count: vertex_count,
            decl: None,
        }];
        if face_count > 0 {
            elements.push(OutElement {
                name: "face".into(),
                count: face_count,
                decl: Some("property list uchar int vertex_indices\n".into()),
            });
        }
        PlyWriter::create_elements(file, format, properties, &elements, comments, obj_info)
    }

    /// Writes a header of the given elements in order (exactly one of them the vertex
    /// element, with `decl: None`, whose properties are `properties`). Records are then
    /// written element by element in that order.
    pub fn create_elements(
        file: File,
        format: PlyFormat,
        properties: &[Property],
        elements: &[OutElement],
        comments: &[String],
        obj_info: &[String],
    ) -> Result<PlyWriter, String> {
        let mut offset = 0;
        for (k, p) in properties.iter().enumerate() {
            if p.name.is_empty() || p.name.chars().any(|c| c.is_whitespace() || c.is_control()) {
                return Err(format!("property {k}: invalid name '{}'", p.name));
            }
            if properties[..k].iter().any(|q| q.name == p.name) {
                return Err(format!("duplicate property '{}'", p.name));
            }
            if p.offset != offset {
                return Err(format!(
                    "property '{}' has offset {}, expected {offset} (properties must be packed \
                     in order)",
                    p.name, p.offset
                ));
            }
            offset += p.ty.size();
        }
        let vertex: Vec<&OutElement> = elements.iter().filter(|e| e.decl.is_none()).collect();
        let [v] = vertex[..] else {
            return Err(format!(
                "{} vertex elements (exactly one expected)",
                vertex.len()
            ));
        };
        let vertex_count = v.count;
        let mut h = format!("ply\nformat {} 1.0\n", format.ply_name());
        for (key, lines) in [("comment", comments), ("obj_info", obj_info)] {
            for c in lines {
                if c.contains(['\n', '\r']) {
                    return Err(format!("{key} contains a line break: '{}'", clip(c)));
                }
                if c.is_empty() {
                    let _ = writeln!(h, "{key}");
                } else {
                    let _ = writeln!(h, "{key} {c}");
                }
            }
        }
        for e in elements {
            let _ = writeln!(h, "element {} {}", e.name, e.count);
            match &e.decl {
                None => {
                    for p in properties {
                        let _ = writeln!(h, "property {} {}", p.ty.ply_name(), p.name);
                    }
                }
                Some(d) => h.push_str(d),
            }
        }
        h.push_str("end_header\n");
        let mut out = BufWriter::with_capacity(1 << 20, file);
        out.write_all(h.as_bytes())
            .map_err(|e| format!("write error: {e}"))?;
        Ok(PlyWriter {
            out,
            format,
            props: properties.to_vec(),
            record_len: offset,
            vertex_count,
            elements: elements.to_vec(),
            cur: 0,
            done: 0,
            vertices: 0,
            faces: 0,
            scratch: Vec::with_capacity(offset),
            text: String::new(),
        })
    }

    /// Moves past elements whose records are all written.
    fn advance(&mut self) {
        while self.cur < self.elements.len() && self.done >= self.elements[self.cur].count {
            self.cur += 1;
            self.done = 0;
        }
    }

    /// The element the next record belongs to, if any is left.
    fn current(&mut self) -> Option<&OutElement> {
        self.advance();
        self.elements.get(self.cur)
    }

    /// Writes one record of the current (non-vertex) element, given in the output's
    /// format: binary bytes in its byte order, or an ascii line without its line break.
    pub fn write_raw(&mut self, rec: &[u8]) -> Result<(), String> {
        match self.current() {
            None => return Err("more element records than declared".into()),
            Some(e) if e.decl.is_none() => {
                return Err(format!(
                    "element record written before the {} vertices",
                    self.vertex_count
                ));
            }
            Some(_) => {}
        }
        let w = if self.format == PlyFormat::Ascii {
            if rec.is_empty() {
                Ok(())
            } else {
                self.out
                    .write_all(rec)
                    .and_then(|_| self.out.write_all(b"\n"))
            }
        } else {
            self.out.write_all(rec)
        };
        w.map_err(|e| format!("write error: {e}"))?;
        self.done += 1;
        Ok(())
    }

    /// Writes one vertex, given as a normalised record of the writer's properties.
    pub fn write_vertex(&mut self, rec: &[u8]) -> Result<(), String> {
        if rec.len() != self.record_len {
            return Err(format!(
                "vertex record has {} bytes, expected {}",
                rec.len(),
                self.record_len
            ));
        }
        if self.vertices >= self.vertex_count {
            return Err(format!(
                "more vertices than the {} declared",
                self.vertex_count
            ));
        }
        self.advance();
        if let Some(e) = self.elements.get(self.cur)
            && e.decl.is_some()
        {
            return Err(format!(
                "vertex written while element '{}' is due ({} of {} written)",
                e.name, self.done, e.count
            ));
        }
        let bytes: &[u8] = match self.format {
            PlyFormat::BinaryLittleEndian => rec,
            PlyFormat::BinaryBigEndian => {
                self.scratch.clear();
                self.scratch.extend_from_slice(rec);
                for p in &self.props {
                    self.scratch[p.offset..p.offset + p.ty.size()].reverse();
                }
                &self.scratch
            }
            PlyFormat::Ascii => {
                self.text.clear();
                for (k, p) in self.props.iter().enumerate() {
                    if k > 0 {
                        self.text.push(' ');
                    }
                    let mut a = [0u8; 8];
                    a[..p.ty.size()].copy_from_slice(&rec[p.offset..p.offset + p.ty.size()]);
                    push_value(&mut self.text, a, p.ty);
                }
                self.text.push('\n');
                self.text.as_bytes()
            }
        };
        self.out
            .write_all(bytes)
            .map_err(|e| format!("write error: {e}"))?;
        self.vertices += 1;
        self.done += 1;
        Ok(())
    }

    /// Writes one face (after all vertices, as `list uchar int`): at most 255 indices,
    /// each below the vertex count and within `int`.
    pub fn write_face(&mut self, indices: &[u64]) -> Result<(), String> {
        if self.vertices != self.vertex_count {
            return Err(format!(
                "face written after {} of {} vertices (faces must follow all vertices)",
                self.vertices, self.vertex_count
            ));
        }
        if self.current().is_none() {
            return Err(format!("more faces than the {} declared", self.faces));
        }
        if indices.len() > 255 {
            return Err(format!(
                "face {} has {} vertices (at most 255 in a uchar list)",
                self.faces,
                indices.len()
            ));
        }
        if let Some(&v) = indices
            .iter()
            .find(|&&v| v >= self.vertex_count || v > i32::MAX as u64)
        {
            return Err(format!(
                "face {}: vertex index {v} out of range ({} vertices)",
                self.faces, self.vertex_count
            ));
        }
        let mut rec = std::mem::take(&mut self.scratch);
        rec.clear();
        match self.format {
            PlyFormat::Ascii => {
                self.text.clear();
                let _ = write!(self.text, "{}", indices.len());
                for &v in indices {
                    let _ = write!(self.text, " {v}");
                }
                rec.extend_from_slice(self.text.as_bytes());
            }
            f => {
                rec.push(indices.len() as u8);
                for &v in indices {
                    let v = v as i32;
                    let b = if f == PlyFormat::BinaryBigEndian {
                        v.to_be_bytes()
                    } else {
                        v.to_le_bytes()
                    };
                    rec.extend_from_slice(&b);
                }
            }
        }
        let r = self.write_raw(&rec);
        self.scratch = rec;
        r?;
        self.faces += 1;
        Ok(())
    }

    /// Flushes and syncs the file; fails if the numbers of vertices or other records
    /// written differ from those declared.
    pub fn finish(mut self) -> Result<(), String> {
        if self.vertices != self.vertex_count {
            return Err(format!(
                "wrote {} vertices, {} declared",
                self.vertices, self.vertex_count
            ));
        }
        self.advance();
        if let Some(e) = self.elements.get(self.cur) {
            return Err(format!(
                "wrote {} {} records, {} declared",
                self.done, e.name, e.count
            ));
        }
        let file = self
            .out
            .into_inner()
            .map_err(|e| format!("write error: {}", e.error()))?;
        file.sync_all().map_err(|e| format!("sync error: {e}"))
    }
}

/// Appends a value as ascii text that reads back to the same bits (shortest
/// round-trip float spelling, exponent form for very large or small magnitudes).
fn push_value(out: &mut String, a: [u8; 8], ty: ScalarType) {
    let [b0, b1, b2, b3, ..] = a;
    let _ = match ty {
        ScalarType::I8 => write!(out, "{}", b0 as i8),
        ScalarType::U8 => write!(out, "{b0}"),
        ScalarType::I16 => write!(out, "{}", i16::from_le_bytes([b0, b1])),
        ScalarType::U16 => write!(out, "{}", u16::from_le_bytes([b0, b1])),
        ScalarType::I32 => write!(out, "{}", i32::from_le_bytes([b0, b1, b2, b3])),
        ScalarType::U32 => write!(out, "{}", u32::from_le_bytes([b0, b1, b2, b3])),
        ScalarType::F32 => {
            let v = f32::from_le_bytes([b0, b1, b2, b3]);
            let m = v.abs();
            if m == 0.0 || !v.is_finite() || (1e-5..1e16).contains(&m) {
                write!(out, "{v}")
            } else {
                write!(out, "{v:e}")
            }
        }
        ScalarType::F64 => {
            let v = f64::from_le_bytes(a);
            let m = v.abs();
            if m == 0.0 || !v.is_finite() || (1e-5..1e16).contains(&m) {
                write!(out, "{v}")
            } else {
                write!(out, "{v:e}")
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// A temporary file removed on drop.
    struct Tmp(PathBuf);
    impl Drop for Tmp {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }
    fn tmp(tag: &str) -> Tmp {
        static N: AtomicUsize = AtomicUsize::new(0);
        Tmp(std::env::temp_dir().join(format!(
            "plytest-{}-{}-{tag}.ply",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        )))
    }
    fn file_with(bytes: &[u8]) -> Tmp {
        let t = tmp("f");
        std::fs::write(&t.0, bytes).unwrap();
        t
    }

    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
    }

    fn all_props() -> Vec<Property> {
        use ScalarType::*;
        layout(&[
            ("x", F64),
            ("y", F64),
            ("z", F32),
            ("red", U8),
            ("green", U8),
            ("blue", U8),
            ("nx", F32),
            ("ny", F32),
            ("nz", F32),
            ("intensity", U16),
            ("label", I32),
            ("flag", I8),
            ("delta", I16),
            ("id", U32),
            ("weight", F64),
        ])
    }

    /// Random records: any bits for integers, any finite bits for floats.
    fn records(props: &[Property], n: usize, seed: u64) -> Vec<u8> {
        let len: usize = props.iter().map(|p| p.ty.size()).sum();
        let mut rng = Rng(seed | 1);
        let mut out = vec![0u8; n * len];
        for r in out.chunks_exact_mut(len) {
            for p in props {
                let d = &mut r[p.offset..p.offset + p.ty.size()];
                loop {
                    let v = rng.next();
                    let v = match rng.next() % 4 {
                        0 => v % 1000,
                        1 => (v % 2_000_000) as f64 as u64,
                        _ => v,
                    };
                    let bits = match p.ty {
                        ScalarType::F32 => {
                            let f = if v < 1000 {
                                v as f32 * 0.25 - 100.0
                            } else {
                                f32::from_bits(v as u32)
                            };
                            if !f.is_finite() {
                                continue;
                            }
                            u64::from(f.to_bits())
                        }
                        ScalarType::F64 => {
                            let f = if v < 1000 {
                                v as f64 * 0.001 - 0.3
                            } else {
                                f64::from_bits(v)
                            };
                            if !f.is_finite() {
                                continue;
                            }
                            f.to_bits()
                        }
                        _ => v,
                    };
                    d.copy_from_slice(&bits.to_le_bytes()[..d.len()]);
                    break;
                }
            }
        }
        out
    }

    fn write_file(
        path: &Path,
        format: PlyFormat,
        props: &[Property],
        recs: &[u8],
        faces: &[Vec<u64>],
        comments: &[String],
        info: &[String],
    ) {
        let len: usize = props.iter().map(|p| p.ty.size()).sum();
        let n = (recs.len() / len) as u64;
        let mut w = PlyWriter::create_with_info(
            File::create(path).unwrap(),
            format,
            props,
            n,
            faces.len() as u64,
            comments,
            info,
        )
        .unwrap();
        for r in recs.chunks_exact(len) {
            w.write_vertex(r).unwrap();
        }
        for f in faces {
            w.write_face(f).unwrap();
        }
        w.finish().unwrap();
    }

    /// Every vertex record and face of a file, checking block invariants.
    type All = (PlyInput, Vec<u8>, Vec<Vec<u64>>);
    fn read_all(path: &Path) -> Result<All, String> {
        let p = PlyInput::open(path)?;
        let mut recs = Vec::new();
        let mut next = 0u64;
        p.for_each_block(|first, b| {
            assert_eq!(first, next);
            assert_eq!(b.len() % p.record_len, 0);
            assert!(!b.is_empty() && b.len() / p.record_len <= 50_000);
            next += (b.len() / p.record_len) as u64;
            recs.extend_from_slice(b);
            Ok(())
        })?;
        assert_eq!(next, p.vertex_count);
        let mut faces = Vec::new();
        p.for_each_face(|f| {
            faces.push(f.to_vec());
            Ok(())
        })?;
        assert_eq!(faces.len() as u64, p.face_count());
        Ok((p, recs, faces))
    }

    fn err_of(bytes: &[u8]) -> String {
        let t = file_with(bytes);
        match read_all(&t.0) {
            Ok(_) => panic!("expected an error for {:?}", String::from_utf8_lossy(bytes)),
            Err(e) => e,
        }
    }

    const FORMATS: [PlyFormat; 3] = [
        PlyFormat::Ascii,
        PlyFormat::BinaryLittleEndian,
        PlyFormat::BinaryBigEndian,
    ];

    #[test]
    fn round_trip_all_formats() {
        let props = all_props();
        let recs = records(&props, 120_001, 7);
        let comments = vec!["made by test".to_string(), String::new(), "  spaced".into()];
        let info = vec!["tile 5".to_string()];
        let faces: Vec<Vec<u64>> = (0..300u64)
            .map(|i| (0..(i % 256)).map(|k| (i * 7 + k) % 120_001).collect())
            .collect();
        for format in FORMATS {
            let t = tmp("rt");
            write_file(&t.0, format, &props, &recs, &faces, &comments, &info);
            let (p, back, f) = read_all(&t.0).unwrap();
            assert_eq!(p.format, format);
            assert_eq!(p.properties, props);
            assert_eq!(p.record_len, 56);
            assert_eq!(p.vertex_count, 120_001);
            assert_eq!(p.comments, comments);
            assert_eq!(p.obj_info, info);
            assert!(back == recs, "records differ for {format:?}");
            assert_eq!(f, faces);
            let first = p.xyz(&back[..p.record_len]);
            let x = f64::from_le_bytes(recs[0..8].try_into().unwrap());
            assert_eq!(first[0].to_bits(), x.to_bits());
        }
    }

    #[test]
    fn conversion_chain_is_lossless() {
        let props = all_props();
        let recs = records(&props, 5_000, 99);
        let comments = vec!["chain".to_string()];
        let faces = vec![vec![0, 1, 2], vec![4999, 3, 2, 1]];
        let a = tmp("a");
        write_file(
            &a.0,
            PlyFormat::Ascii,
            &props,
            &recs,
            &faces,
            &comments,
            &[],
        );
        let mut src = a.0.clone();
        let mut keep = Vec::new();
        for format in [
            PlyFormat::BinaryLittleEndian,
            PlyFormat::BinaryBigEndian,
            PlyFormat::Ascii,
        ] {
            let (p, back, f) = read_all(&src).unwrap();
            assert!(back == recs);
            assert_eq!(f, faces);
            let t = tmp("c");
            write_file(&t.0, format, &p.properties, &back, &f, &p.comments, &[]);
            src = t.0.clone();
            keep.push(t);
        }
        let (_, back, f) = read_all(&src).unwrap();
        assert!(back == recs);
        assert_eq!(f, faces);
        assert_eq!(std::fs::read(&a.0).unwrap(), std::fs::read(&src).unwrap());
    }

    /// Test description of one element: (name, properties, rows).
    enum TP {
        S(ScalarType),
        L(ScalarType, ScalarType),
    }
    enum TV {
        S(f64),
        L(Vec<f64>),
    }
    struct TE {
        name: &'static str,
        props: Vec<(&'static str, TP)>,
        rows: Vec<Vec<TV>>,
    }

    fn enc(out: &mut Vec<u8>, ty: ScalarType, v: f64, format: PlyFormat) {
        if format == PlyFormat::Ascii {
            out.extend_from_slice(format!("{v} ").as_bytes());
            return;
        }
        let mut b: Vec<u8> = match ty {
            ScalarType::I8 => (v as i8).to_le_bytes().to_vec(),
            ScalarType::U8 => (v as u8).to_le_bytes().to_vec(),
            ScalarType::I16 => (v as i16).to_le_bytes().to_vec(),
            ScalarType::U16 => (v as u16).to_le_bytes().to_vec(),
            ScalarType::I32 => (v as i32).to_le_bytes().to_vec(),
            ScalarType::U32 => (v as u32).to_le_bytes().to_vec(),
            ScalarType::F32 => (v as f32).to_le_bytes().to_vec(),
            ScalarType::F64 => v.to_le_bytes().to_vec(),
        };
        if format == PlyFormat::BinaryBigEndian {
            b.reverse();
        }
        out.extend_from_slice(&b);
    }

    fn build(format: PlyFormat, elems: &[TE]) -> Vec<u8> {
        let mut h = format!("ply\nformat {} 1.0\ncomment hand made\n", format.ply_name());
        for e in elems {
            h += &format!("element {} {}\n", e.name, e.rows.len());
            for (n, p) in &e.props {
                match p {
                    TP::S(t) => h += &format!("property {} {n}\n", t.ply_name()),
                    TP::L(c, t) => {
                        h += &format!("property list {} {} {n}\n", c.ply_name(), t.ply_name())
                    }
                }
            }
        }
        h += "end_header\n";
        let mut out = h.into_bytes();
        for e in elems {
            for row in &e.rows {
                for ((_, p), v) in e.props.iter().zip(row) {
                    match (p, v) {
                        (TP::S(t), TV::S(v)) => enc(&mut out, *t, *v, format),
                        (TP::L(c, t), TV::L(vs)) => {
                            enc(&mut out, *c, vs.len() as f64, format);
                            for v in vs {
                                enc(&mut out, *t, *v, format);
                            }
                        }
                        _ => panic!("bad test element"),
                    }
                }
                if format == PlyFormat::Ascii {
                    out.push(b'\n');
                }
            }
        }
        out
    }

    /// Records of `elem` after `remap_record` with `map`: Some(integers of the record)
    /// if kept, None if dropped.
    fn remapped(p: &PlyInput, elem: usize, map: &[u64]) -> Result<Vec<Option<Vec<i64>>>, String> {
        let mut got = Vec::new();
        let mut out = Vec::new();
        p.for_each_raw(elem, |_, rec| {
            if !p.remap_record(elem, rec, map, &mut out)? {
                got.push(None);
                return Ok(());
            }
            let ints: Vec<i64> = if p.format == PlyFormat::Ascii {
                let s = std::str::from_utf8(&out).unwrap();
                s.split_whitespace().map(|t| t.parse().unwrap()).collect()
            } else {
                // Every test property is a uchar count or an int.
                let big = p.format == PlyFormat::BinaryBigEndian;
                let e = &p.elements[elem];
                let mut at = 0;
                let mut v = Vec::new();
                for q in &e.props {
                    let n = match q.kind {
                        Kind::Scalar(_) => 1,
                        Kind::List(..) => {
                            v.push(i64::from(out[at]));
                            at += 1;
                            out[at - 1] as usize
                        }
                    };
                    for _ in 0..n {
                        v.push(int_at(&out[at..at + 4], ScalarType::I32, big));
                        at += 4;
                    }
                }
                assert_eq!(at, out.len());
                v
            };
            got.push(Some(ints));
            Ok(())
        })?;
        Ok(got)
    }

    #[test]
    fn remap_record_renumbers_edges_strips_and_grids() {
        use ScalarType::*;
        let s = |v: f64| TV::S(v);
        let l = |v: &[f64]| TV::L(v.to_vec());
        // 5 vertices; vertex 1 is removed: 0→0, 2→1, 3→2, 4→3.
        let map = [0, u64::MAX, 1, 2, 3];
        for format in [
            PlyFormat::Ascii,
            PlyFormat::BinaryLittleEndian,
            PlyFormat::BinaryBigEndian,
        ] {
            let elems = [
                TE {
                    name: "vertex",
                    props: vec![("x", TP::S(F32)), ("y", TP::S(F32)), ("z", TP::S(F32))],
                    rows: (0..5).map(|i| vec![s(i as f64), s(0.0), s(0.0)]).collect(),
                },
                TE {
                    name: "edge",
                    props: vec![("vertex1", TP::S(I32)), ("vertex2", TP::S(I32))],
                    rows: vec![
                        vec![s(0.0), s(2.0)],
                        vec![s(1.0), s(4.0)],
                        vec![s(4.0), s(3.0)],
                    ],
                },
                TE {
                    name: "tristrips",
                    props: vec![("vertex_indices", TP::L(U8, I32))],
                    rows: vec![
                        vec![l(&[0.0, 1.0, 2.0, 3.0, -1.0, 4.0, 3.0, 2.0])],
                        vec![l(&[1.0, 2.0, 3.0])],
                    ],
                },
                TE {
                    name: "range_grid",
                    props: vec![("vertex_indices", TP::L(U8, I32))],
                    rows: vec![vec![l(&[1.0])], vec![l(&[])], vec![l(&[3.0])]],
                },
            ];
            let f = file_with(&build(format, &elems));
            let p = PlyInput::open(&f.0).unwrap();
            assert_eq!(p.ref_elements().collect::<Vec<_>>(), [1, 2, 3]);
            let some = |v: &[i64]| Some(v.to_vec());
            // Edges: renumbered, the one that lost vertex 1 dropped.
            assert_eq!(
                remapped(&p, 1, &map).unwrap(),
                [some(&[0, 1]), None, some(&[3, 2])]
            );
            // Strips: split at the removed vertex, marks kept, none leading or doubled.
            assert_eq!(
                remapped(&p, 2, &map).unwrap(),
                [some(&[8, 0, -1, 1, 2, -1, 3, 2, 1]), some(&[2, 1, 2])]
            );
            // Grid cells: the removed vertex's cell becomes empty; none dropped.
            assert_eq!(
                remapped(&p, 3, &map).unwrap(),
                [some(&[0]), some(&[0]), some(&[1, 2])]
            );
            // Every reference is checked, also after one that lost its vertex.
            let bad = [TE {
                name: "edge",
                props: vec![("vertex1", TP::S(I32)), ("vertex2", TP::S(I32))],
                rows: vec![vec![s(1.0), s(9.0)]],
            }];
            let mut elems = elems;
            elems[1] = bad.into_iter().next().unwrap();
            let f = file_with(&build(format, &elems));
            let p = PlyInput::open(&f.0).unwrap();
            let err = remapped(&p, 1, &map).unwrap_err();
            assert_eq!(err, "'vertex2' vertex index 9 out of range (5 vertices)");
        }
    }

    fn mesh(face_first: bool) -> Vec<TE> {
        use ScalarType::*;
        let material = TE {
            name: "material",
            props: vec![("id", TP::S(U8)), ("chars", TP::L(U8, U8))],
            rows: vec![
                vec![TV::S(1.0), TV::L(vec![104.0, 105.0])],
                vec![TV::S(2.0), TV::L(vec![])],
            ],
        };
        let vertex = TE {
            name: "vertex",
            props: vec![
                ("x", TP::S(F32)),
                ("y", TP::S(F32)),
                ("z", TP::S(F32)),
                ("red", TP::S(U8)),
                ("green", TP::S(U8)),
                ("blue", TP::S(U8)),
            ],
            rows: (0..4)
                .map(|i| {
                    let i = f64::from(i);
                    vec![
                        TV::S(i),
                        TV::S(i * 0.5),
                        TV::S(-i),
                        TV::S(10.0 + i),
                        TV::S(20.0),
                        TV::S(255.0),
                    ]
                })
                .collect(),
        };
        let face = TE {
            name: "face",
            props: vec![
                ("flags", TP::S(U8)),
                ("vertex_indices", TP::L(U32, I32)),
                ("texcoord", TP::L(U8, F32)),
            ],
            rows: vec![
                vec![TV::S(3.0), TV::L(vec![0.0, 1.0, 2.0]), TV::L(vec![0.5; 6])],
                vec![TV::S(0.0), TV::L(vec![1.0, 2.0, 3.0, 0.0]), TV::L(vec![])],
            ],
        };
        let edge = TE {
            name: "edge",
            props: vec![("vertex1", TP::S(I32)), ("vertex2", TP::S(I32))],
            rows: vec![vec![TV::S(0.0), TV::S(1.0)]],
        };
        if face_first {
            vec![face, material, vertex, edge]
        } else {
            vec![material, vertex, face, edge]
        }
    }

    fn mesh_records() -> Vec<u8> {
        let mut out = Vec::new();
        for i in 0..4u8 {
            let i = f32::from(i);
            for v in [i, i * 0.5, -i] {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(&[10 + i as u8, 20, 255]);
        }
        out
    }

    #[test]
    fn faces_and_extra_elements() {
        for face_first in [false, true] {
            for format in FORMATS {
                let t = file_with(&build(format, &mesh(face_first)));
                let (p, recs, faces) = read_all(&t.0).unwrap();
                assert_eq!(p.comments, vec!["hand made".to_string()]);
                assert_eq!(p.record_len, 15);
                assert_eq!(recs, mesh_records(), "{format:?} face_first={face_first}");
                assert_eq!(faces, vec![vec![0, 1, 2], vec![1, 2, 3, 0]]);
                assert_eq!(p.xyz(&recs[15..30]), [1.0, 0.5, -1.0]);
            }
        }
    }

    #[test]
    fn big_endian_doubles() {
        let mut b = b"ply\nformat binary_big_endian 1.0\nelement vertex 2\n\
            property double x\nproperty double y\nproperty double z\nproperty uchar red\n\
            end_header\n"
            .to_vec();
        let vals: [f64; 6] = [1234567.891, -0.000123, 1e300, 3.5, 2.25, -7.0];
        for (k, v) in vals.iter().enumerate() {
            b.extend_from_slice(&v.to_be_bytes());
            if k % 3 == 2 {
                b.push(200);
            }
        }
        let t = file_with(&b);
        let (p, recs, _) = read_all(&t.0).unwrap();
        assert_eq!(p.format, PlyFormat::BinaryBigEndian);
        assert_eq!(p.xyz(&recs[..25]), [1234567.891, -0.000123, 1e300]);
        assert_eq!(p.xyz(&recs[25..]), [3.5, 2.25, -7.0]);
        assert_eq!(recs[24], 200);
        assert_eq!(&recs[0..8], &1234567.891f64.to_le_bytes());
    }

    #[test]
    fn ascii_layouts() {
        let s = b"ply\r\nformat ascii 1.0\r\nelement vertex 3\r\nproperty float x\r\n\
            property float y\r\nproperty float z\r\nproperty uchar red\r\nproperty int i\r\n\
            end_header\r\n  1\t2.5   3e1 7 -4\r\n\r\n\n0 0 -0.0 7.0 +5\r\n1 1 1 255 1e3";
        let t = file_with(s);
        let (p, recs, _) = read_all(&t.0).unwrap();
        assert_eq!(p.vertex_count, 3);
        assert_eq!(p.xyz(&recs[..17]), [1.0, 2.5, 30.0]);
        assert_eq!(recs[12], 7);
        assert_eq!(&recs[13..17], &(-4i32).to_le_bytes());
        assert_eq!(&recs[17 + 13..17 + 17], &5i32.to_le_bytes());
        assert_eq!(&recs[34 + 13..34 + 17], &1000i32.to_le_bytes());
        assert_eq!(recs[34 + 12], 255);
    }

    const HEAD: &str = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n\
        property float y\nproperty float z\nend_header\n";

    fn has(e: &str, want: &str) {
        assert!(e.contains(want), "error {e:?} does not contain {want:?}");
    }

    #[test]
    fn header_errors() {
        has(&err_of(b""), "not a PLY file: it is empty");
        has(
            &err_of(b"ply\nformat ascii 1.0\n"),
            "end_header missing: the file ends after header line 2",
        );
        has(
            &err_of(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n\x01\x02"),
            "line 4: end_header missing",
        );
        let body = "1 2 3\n4 5 6\n";
        for (head, want) in [
            ("plyx\n", "line 1: not a PLY file"),
            (
                "ply\nformat ascii 1.0\nelement vertex 2\nproperty float y\nproperty float z\nend_header\n",
                "PLY has no x property",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float z\nend_header\n",
                "PLY has no y property",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nend_header\n",
                "PLY has no z property",
            ),
            (
                "ply\nformat binary_middle_endian 1.0\n",
                "line 2: unknown format 'binary_middle_endian'",
            ),
            ("ply\nformat ascii 2.0\n", "line 2: unsupported PLY version"),
            ("ply\nformat ascii\n", "line 2: malformed format line"),
            (
                "ply\nformat ascii 1.0\nformat ascii 1.0\n",
                "line 3: second format line",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 2\nproperty float128 x\n",
                "line 4: unknown property type 'float128'",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 2\nproperty list uchar int x\n",
                "line 4: vertex property 'x' is a list: unsupported",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 2\nproperty list float int x\n",
                "line 4: list count type must be an integer type",
            ),
            (
                "ply\nformat ascii 1.0\nelement face 1\nproperty list uchar float vertex_indices\n",
                "line 4: face list 'vertex_indices' must have integer items",
            ),
            (
                "ply\nformat ascii 1.0\nproperty float x\n",
                "line 3: property before any element",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float x\n",
                "line 5: duplicate property 'x'",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex -2\n",
                "line 3: element count '-2'",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 99999999999999999999999\n",
                "line 3: element count",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex\n",
                "line 3: malformed element line",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 1\nelement vertex 1\n",
                "line 4: duplicate element 'vertex'",
            ),
            (
                "ply\nformat ascii 1.0\nbanana\n",
                "line 3: unknown header keyword 'banana'",
            ),
            (
                "ply\nformat ascii 1.0\nbanana\tsplit\n",
                "line 3: unknown header keyword 'banana'",
            ),
            (
                "ply\nformat ascii 1.0\ncomment \u{e9}t\u{e9}\n\u{80}\n",
                "line 4: end_header missing",
            ),
            (
                "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n",
                "line 5: end_header missing",
            ),
            (
                "ply\nformat ascii 1.0\nelement face 0\nend_header\n",
                "PLY has no vertex element",
            ),
            (
                "ply\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
                "no format line",
            ),
        ] {
            let e = err_of(format!("{head}{body}").as_bytes());
            has(&e, want);
        }
    }

    #[test]
    fn body_errors() {
        // Ascii: non-numeric value, wrong value count, short body, bad face index.
        has(
            &err_of(format!("{HEAD}1 2 3\n4 five 6\n").as_bytes()),
            "line 9 (vertex 1): property 'y': 'five' is not a number",
        );
        has(
            &err_of(format!("{HEAD}1 2 3 4\n4 5 6\n").as_bytes()),
            "line 8 (vertex 0): expected 3 values, found 4",
        );
        has(
            &err_of(format!("{HEAD}1 2\n4 5 6 7\n").as_bytes()),
            "line 8 (vertex 0): expected 3 values, found 2",
        );
        has(
            &err_of(format!("{HEAD}100000 2 3\n").as_bytes()),
            "vertex 1 of 2: file ends at byte 111 (line 8)",
        );
        has(
            &err_of(format!("{HEAD}1 2 3\n4 nan 6\n").as_bytes()),
            "vertex 1: coordinate is not finite",
        );
        has(
            &err_of(format!("{HEAD}1 2 3\n4 5 -inf\n").as_bytes()),
            "vertex 1: coordinate is not finite",
        );
        let red = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
            property float z\nproperty uchar red\nend_header\n";
        has(
            &err_of(format!("{red}1 2 3 256\n").as_bytes()),
            "256 is out of range for uchar",
        );
        has(
            &err_of(format!("{red}1 2 3 2.5\n").as_bytes()),
            "'2.5' is not an integer",
        );
        has(
            &err_of(format!("{red}1 2 3 \u{e9}\n").as_bytes()),
            "not a number",
        );
        has(&err_of(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 \xff\n"), "not text");
        let faces = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
            property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
            1 2 3\n4 5 6\n";
        has(
            &err_of(format!("{faces}3 0 1 2\n").as_bytes()),
            "line 12 (face 0): vertex index 2 out of range (2 vertices)",
        );
        has(
            &err_of(format!("{faces}3 0 1\n").as_bytes()),
            "fewer than 3 values",
        );
        has(
            &err_of(format!("{faces}2 0 1 1\n").as_bytes()),
            "extra values",
        );
        has(
            &err_of(format!("{faces}-1\n").as_bytes()),
            "count -1 is out of range",
        );
        has(&err_of(faces.as_bytes()), "body too short: element 'face'");
        has(
            &err_of(faces.replace("1 2 3", "100 200 300").as_bytes()),
            "face 0 of 1: file ends at byte",
        );

        // Binary: short body (exact vertex index), NaN coordinate, list element before.
        let bin = "ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\n\
            property float y\nproperty float z\nend_header\n";
        let mut b = bin.as_bytes().to_vec();
        b.extend(std::iter::repeat_n(0u8, 12 * 123 + 5));
        let len = b.len();
        has(
            &err_of(&b),
            &format!("vertex 123 of 1000: file ends at byte {len}"),
        );
        let mut b = bin.replace("1000", "3").into_bytes();
        for v in [1.0f32, 2.0, 3.0, 4.0, f32::NAN, 6.0, 7.0, 8.0, 9.0] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        has(&err_of(&b), "vertex 1: coordinate is not finite");
        let mut b = bin
            .replace("1000", "3")
            .replace("little", "big")
            .into_bytes();
        for v in [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, f32::INFINITY] {
            b.extend_from_slice(&v.to_be_bytes());
        }
        has(&err_of(&b), "vertex 2: coordinate is not finite");

        // A list element before the vertices, with a list running past the end.
        let mut b = b"ply\nformat binary_little_endian 1.0\nelement junk 2\n\
            property list uchar int stuff\nelement vertex 1\nproperty float x\n\
            property float y\nproperty float z\nend_header\n"
            .to_vec();
        b.push(1);
        b.extend_from_slice(&7i32.to_le_bytes());
        b.push(200);
        b.extend_from_slice(&[0u8; 12]);
        has(&err_of(&b), "junk 1 of 2: file ends at byte");
        // A negative list count in a binary face.
        let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n\
            property float y\nproperty float z\nelement face 1\n\
            property list char int vertex_indices\nend_header\n"
            .to_vec();
        b.extend_from_slice(&[0u8; 12]);
        b.push(0xff);
        b.extend_from_slice(&[0u8; 8]);
        has(&err_of(&b), "face 0 of 1: negative list count -1");
        // Binary face index out of range.
        let n = b.len();
        b[n - 9] = 1;
        b[n - 8] = 5;
        has(
            &err_of(&b),
            "face 0: vertex index 5 out of range (1 vertices)",
        );
    }

    #[test]
    fn absurd_counts_fail_fast() {
        let start = std::time::Instant::now();
        for format in ["binary_little_endian", "binary_big_endian", "ascii"] {
            let mut b = format!(
                "ply\nformat {format} 1.0\nelement vertex 10000000000000\nproperty float x\n\
                 property float y\nproperty float z\nend_header\n"
            )
            .into_bytes();
            b.extend(std::iter::repeat_n(b'1', 1000));
            let e = err_of(&b);
            if format == "ascii" {
                has(
                    &e,
                    "body too short: element 'vertex' declares 10000000000000",
                );
            } else {
                has(&e, "vertex 83 of 10000000000000: file ends at byte");
            }
            // Absurd counts in lists and other elements too.
            let b = format!(
                "ply\nformat {format} 1.0\nelement vertex 0\nproperty float x\n\
                 property float y\nproperty float z\nelement face 18446744073709551615\n\
                 property list uint int vertex_indices\nend_header\n"
            );
            has(&err_of(b.as_bytes()), "face");
        }
        let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n\
            property float y\nproperty float z\nelement face 1\n\
            property list uint int vertex_indices\nend_header\n"
            .to_vec();
        b.extend_from_slice(&[0u8; 12]);
        b.extend_from_slice(&u32::MAX.to_le_bytes());
        has(&err_of(&b), "face 0 of 1: file ends at byte");
        let b = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n\
            property float y\nproperty float z\nelement face 1\n\
            property list uint int vertex_indices\nend_header\n0 0 0\n4000000000 0\n";
        has(&err_of(b), "fewer than 4000000000 values");
        assert!(start.elapsed().as_secs_f64() < 1.0);
    }

    #[test]
    fn writer_errors() {
        let props = layout(&[
            ("x", ScalarType::F32),
            ("y", ScalarType::F32),
            ("z", ScalarType::F32),
        ]);
        let t = tmp("w");
        let mut w =
            PlyWriter::create(&t.0, PlyFormat::BinaryLittleEndian, &props, 2, 1, &[]).unwrap();
        assert!(w.write_vertex(&[0u8; 11]).is_err());
        w.write_vertex(&[0u8; 12]).unwrap();
        assert!(w.write_face(&[0]).is_err());
        w.write_vertex(&[0u8; 12]).unwrap();
        assert!(w.write_vertex(&[0u8; 12]).is_err());
        assert!(w.write_face(&[0, 2]).is_err());
        assert!(w.write_face(&vec![0; 256]).is_err());
        w.write_face(&[0, 1, 1]).unwrap();
        assert!(w.write_face(&[0]).is_err());
        w.finish().unwrap();
        let w = PlyWriter::create(&t.0, PlyFormat::Ascii, &props, 2, 0, &[]).unwrap();
        has(&w.finish().unwrap_err(), "wrote 0 vertices, 2 declared");
        let mut bad = props.clone();
        bad[1].offset = 8;
        assert!(PlyWriter::create(&t.0, PlyFormat::Ascii, &bad, 0, 0, &[]).is_err());
        bad[1] = Property {
            name: "x".into(),
            ty: ScalarType::F32,
            offset: 4,
        };
        assert!(PlyWriter::create(&t.0, PlyFormat::Ascii, &bad, 0, 0, &[]).is_err());
        assert!(PlyWriter::create(&t.0, PlyFormat::Ascii, &props, 0, 0, &["a\nb".into()]).is_err());
    }

    /// Truncations and byte flips of valid files never panic.
    #[test]
    fn damaged_files_never_panic() {
        for format in FORMATS {
            let good = build(format, &mesh(true));
            let mut rng = Rng(12345);
            for cut in 0..good.len() {
                let t = file_with(&good[..cut]);
                let _ = read_all(&t.0);
            }
            for _ in 0..3000 {
                let mut b = good.clone();
                for _ in 0..1 + rng.next() % 3 {
                    let i = (rng.next() % b.len() as u64) as usize;
                    b[i] = match rng.next() % 3 {
                        0 => rng.next() as u8,
                        1 => b"0123456789 \n-."[(rng.next() % 14) as usize],
                        _ => b[i] ^ (1 << (rng.next() % 8)),
                    };
                }
                let t = file_with(&b);
                let _ = read_all(&t.0);
            }
        }
    }

    /// Reading speed (run with `--ignored --nocapture`).
    #[test]
    #[ignore]
    fn throughput() {
        use ScalarType::*;
        let props = layout(&[
            ("x", F64),
            ("y", F64),
            ("z", F64),
            ("red", U8),
            ("green", U8),
            ("blue", U8),
        ]);
        let n = 4_000_000;
        let recs = records(&props, n, 3);
        for format in FORMATS {
            let t = tmp("speed");
            write_file(&t.0, format, &props, &recs, &[], &[], &[]);
            let size = std::fs::metadata(&t.0).unwrap().len() as f64;
            let p = PlyInput::open(&t.0).unwrap();
            let start = std::time::Instant::now();
            let mut sum = 0.0;
            p.for_each_block(|_, b| {
                for r in b.chunks_exact(p.record_len) {
                    sum += p.xyz(r)[0];
                }
                Ok(())
            })
            .unwrap();
            let s = start.elapsed().as_secs_f64();
            println!("{format:?}: {:.0} MB/s ({:.2} s, {sum})", size / s / 1e6, s);
        }
    }
}
