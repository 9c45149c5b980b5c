//! Writing a PLY: the header, vertices from normalised records, other elements' records.

use super::*;
use std::fmt::Write as _;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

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
    ) -> Result<PlyWriter, PlyError> {
        let file = File::create(path).map_err(|e| PlyError::Io(format!("cannot create: {e}")))?;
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
    ) -> Result<PlyWriter, PlyError> {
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
    ) -> Result<PlyWriter, PlyError> {
        let mut offset = 0;
        for (k, p) in properties.iter().enumerate() {
            if p.name.is_empty() || p.name.chars().any(|c| c.is_whitespace() || c.is_control()) {
                return Err(PlyError::Usage(format!(
                    "property {k}: invalid name '{}'",
                    p.name
                )));
            }
            if properties[..k].iter().any(|q| q.name == p.name) {
                return Err(PlyError::Usage(format!("duplicate property '{}'", p.name)));
            }
            if p.offset != offset {
                return Err(PlyError::Usage(format!(
                    "property '{}' has offset {}, expected {offset} (properties must be packed \
                     in order)",
                    p.name, p.offset
                )));
            }
            offset += p.ty.size();
        }
        let vertex: Vec<&OutElement> = elements.iter().filter(|e| e.decl.is_none()).collect();
        let [v] = vertex[..] else {
            return Err(PlyError::Usage(format!(
                "{} vertex elements (exactly one expected)",
                vertex.len()
            )));
        };
        let vertex_count = v.count;
        let mut h = format!("ply\nformat {} 1.0\n", format.ply_name());
        for (key, lines) in [("comment", comments), ("obj_info", obj_info)] {
            for c in lines {
                if c.contains(['\n', '\r']) {
                    return Err(PlyError::Usage(format!(
                        "{key} contains a line break: '{}'",
                        clip(c)
                    )));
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
            .map_err(|e| PlyError::Io(format!("write error: {e}")))?;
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
    pub fn write_raw(&mut self, rec: &[u8]) -> Result<(), PlyError> {
        match self.current() {
            None => return Err(PlyError::Usage("more element records than declared".into())),
            Some(e) if e.decl.is_none() => {
                return Err(PlyError::Usage(format!(
                    "element record written before the {} vertices",
                    self.vertex_count
                )));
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
        w.map_err(|e| PlyError::Io(format!("write error: {e}")))?;
        self.done += 1;
        Ok(())
    }

    /// Writes one vertex, given as a normalised record of the writer's properties.
    pub fn write_vertex(&mut self, rec: &[u8]) -> Result<(), PlyError> {
        if rec.len() != self.record_len {
            return Err(PlyError::Usage(format!(
                "vertex record has {} bytes, expected {}",
                rec.len(),
                self.record_len
            )));
        }
        if self.vertices >= self.vertex_count {
            return Err(PlyError::Usage(format!(
                "more vertices than the {} declared",
                self.vertex_count
            )));
        }
        self.advance();
        if let Some(e) = self.elements.get(self.cur)
            && e.decl.is_some()
        {
            return Err(PlyError::Usage(format!(
                "vertex written while element '{}' is due ({} of {} written)",
                e.name, self.done, e.count
            )));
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
            .map_err(|e| PlyError::Io(format!("write error: {e}")))?;
        self.vertices += 1;
        self.done += 1;
        Ok(())
    }

    /// Writes one face (after all vertices, as `list uchar int`): at most 255 indices,
    /// each below the vertex count and within `int`.
    pub fn write_face(&mut self, indices: &[u64]) -> Result<(), PlyError> {
        if self.vertices != self.vertex_count {
            return Err(PlyError::Usage(format!(
                "face written after {} of {} vertices (faces must follow all vertices)",
                self.vertices, self.vertex_count
            )));
        }
        if self.current().is_none() {
            return Err(PlyError::Usage(format!(
                "more faces than the {} declared",
                self.faces
            )));
        }
        if indices.len() > 255 {
            return Err(PlyError::Usage(format!(
                "face {} has {} vertices (at most 255 in a uchar list)",
                self.faces,
                indices.len()
            )));
        }
        if let Some(&v) = indices
            .iter()
            .find(|&&v| v >= self.vertex_count || v > i32::MAX as u64)
        {
            return Err(PlyError::Usage(format!(
                "face {}: vertex index {v} out of range ({} vertices)",
                self.faces, self.vertex_count
            )));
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
    pub fn finish(mut self) -> Result<(), PlyError> {
        if self.vertices != self.vertex_count {
            return Err(PlyError::Usage(format!(
                "wrote {} vertices, {} declared",
                self.vertices, self.vertex_count
            )));
        }
        self.advance();
        if let Some(e) = self.elements.get(self.cur) {
            return Err(PlyError::Usage(format!(
                "wrote {} {} records, {} declared",
                self.done, e.name, e.count
            )));
        }
        let file = self
            .out
            .into_inner()
            .map_err(|e| PlyError::Io(format!("write error: {}", e.error())))?;
        file.sync_all()
            .map_err(|e| PlyError::Io(format!("sync error: {e}")))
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
