//! Reading the body: vertices as normalised records in blocks, other elements raw,
//! faces decoded; the ascii and binary readers.

use super::*;
use std::fmt::Write as _;
use std::fs::File;
use std::io::{BufRead, BufReader, ErrorKind, Read, Seek, SeekFrom};

impl PlyInput {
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
    ) -> Result<(), PlyError> {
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
                    return Err(PlyError::Truncated(format!(
                        "vertex {i} of {n}: file ends at byte {} (line {})",
                        l.pos, l.line
                    )));
                }
                let r = &mut buf[filled * rec..(filled + 1) * rec];
                parse_vertex_line(&l.buf, &self.properties, r)
                    .map_err(|e| e.map(|e| format!("line {} (vertex {i}): {e}", l.line)))?;
                if !self.xyz(r).iter().all(|v| v.is_finite()) {
                    return Err(PlyError::Body(format!(
                        "vertex {i}: coordinate is not finite (line {})",
                        l.line
                    )));
                }
                filled += 1;
                if filled == per {
                    f(first, &buf).map_err(PlyError::Caller)?;
                    first += filled as u64;
                    filled = 0;
                }
            }
            if filled > 0 {
                f(first, &buf[..filled * rec]).map_err(PlyError::Caller)?;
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
                .map_err(|e| e.map(|e| format!("vertex {first} of {n}: {e}")))?;
            if got < block.len() {
                return Err(PlyError::Truncated(format!(
                    "vertex {} of {n}: file ends at byte {}",
                    first + (got / rec) as u64,
                    b.pos
                )));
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
                        return Err(PlyError::Body(format!(
                            "vertex {}: coordinate is not finite",
                            first + k as u64
                        )));
                    }
                }
            }
            f(first, block).map_err(PlyError::Caller)?;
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
    ) -> Result<(), PlyError> {
        let e = &self.elements[elem];
        let n = e.count;
        if self.format == PlyFormat::Ascii {
            if e.props.is_empty() {
                for i in 0..n {
                    f(i, &[]).map_err(PlyError::Caller)?;
                }
                return Ok(());
            }
            let mut l = self.lines_at(elem)?;
            for i in 0..n {
                if !l.next_nonblank()? {
                    return Err(PlyError::Truncated(format!(
                        "{} {i} of {n}: file ends at byte {} (line {})",
                        clip(&e.name),
                        l.pos,
                        l.line
                    )));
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
                f(i, &l.buf[start..end]).map_err(PlyError::Caller)?;
            }
            return Ok(());
        }
        let mut b = self.bin_at(elem)?;
        let mut rec: Vec<u8> = Vec::new();
        for i in 0..n {
            rec.clear();
            let ctx = |m: PlyError| m.map(|m| format!("{} {i} of {n}: {m}", clip(&e.name)));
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
                            return Err(ctx(PlyError::Body(format!("negative list count {c}"))));
                        }
                        c as u64
                    }
                };
                let bytes = items * it.size() as u64;
                if bytes > b.len.saturating_sub(b.pos) {
                    return Err(ctx(PlyError::Truncated(format!(
                        "file ends at byte {}",
                        b.len
                    ))));
                }
                // Bounded by the file size just above.
                let at = rec.len();
                rec.resize(at + bytes as usize, 0);
                b.read(&mut rec[at..]).map_err(ctx)?;
            }
            f(i, &rec).map_err(PlyError::Caller)?;
        }
        Ok(())
    }

    /// Streams faces in order: `f(vertex_indices)` for each face. Only the
    /// `vertex_indices` (or `vertex_index`) list is read; other face properties are
    /// dropped. Every index is checked to be below `vertex_count`.
    pub fn for_each_face(
        &self,
        mut f: impl FnMut(&[u64]) -> Result<(), String>,
    ) -> Result<(), PlyError> {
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
                    return Err(PlyError::Truncated(format!(
                        "face {i} of {n}: file ends at byte {} (line {})",
                        l.pos, l.line
                    )));
                }
                idx.clear();
                parse_face_line(&l.buf, elem, fp, vc, &mut idx)
                    .map_err(|e| e.map(|e| format!("line {} (face {i}): {e}", l.line)))?;
                f(&idx).map_err(PlyError::Caller)?;
            }
            return Ok(());
        }
        let mut b = self.bin_at(fe)?;
        let mut scratch = Vec::new();
        for i in 0..n {
            idx.clear();
            let ctx = |e: PlyError| e.map(|e| format!("face {i} of {n}: {e}"));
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
                            return Err(ctx(PlyError::Truncated(format!(
                                "file ends at byte {}",
                                b.len
                            ))));
                        }
                        // Bounded by the file size just above.
                        scratch.resize(bytes as usize, 0);
                        b.read(&mut scratch).map_err(ctx)?;
                        for v in scratch.chunks_exact(it.size()) {
                            let v = int_at(v, it, b.big);
                            if v < 0 || v as u64 >= vc {
                                return Err(PlyError::Body(format!(
                                    "face {i}: vertex index {v} out of range ({vc} vertices)"
                                )));
                            }
                            idx.push(v as u64);
                        }
                    }
                }
            }
            f(&idx).map_err(PlyError::Caller)?;
        }
        Ok(())
    }

    /// Opens the body and positions a reader at the start of element `target`.
    fn open_body(&self) -> Result<(BufReader<File>, u64), PlyError> {
        let mut file =
            File::open(&self.path).map_err(|e| PlyError::Io(format!("cannot reopen: {e}")))?;
        let len = file
            .metadata()
            .map_err(|e| PlyError::Io(format!("cannot read metadata: {e}")))?
            .len();
        file.seek(SeekFrom::Start(self.header_len))
            .map_err(|e| PlyError::Io(format!("cannot seek to byte {}: {e}", self.header_len)))?;
        Ok((BufReader::with_capacity(256 << 10, file), len))
    }

    fn bin_at(&self, target: usize) -> Result<Bin, PlyError> {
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

    fn lines_at(&self, target: usize) -> Result<Lines, PlyError> {
        let (r, _) = self.open_body()?;
        let mut l = Lines::new(r, self.header_lines, self.header_len);
        for e in &self.elements[..target] {
            if e.props.is_empty() {
                continue;
            }
            for i in 0..e.count {
                if !l.next_nonblank()? {
                    return Err(PlyError::Truncated(format!(
                        "{} {i} of {}: file ends at byte {} (line {})",
                        clip(&e.name),
                        e.count,
                        l.pos,
                        l.line
                    )));
                }
            }
        }
        Ok(l)
    }
}

/// An ascii integer: plain, or a float spelling of an integral value.
pub(super) fn parse_int(tok: &str) -> Result<i64, PlyError> {
    if let Ok(v) = tok.parse::<i64>() {
        return Ok(v);
    }
    match tok.parse::<f64>() {
        Ok(v) if v.is_finite() && v.fract() == 0.0 && v.abs() < 9.2e18 => Ok(v as i64),
        Ok(_) => Err(PlyError::Body(format!("'{}' is not an integer", clip(tok)))),
        Err(_) => Err(PlyError::Body(format!("'{}' is not a number", clip(tok)))),
    }
}

/// Parses one ascii value of type `ty` into `dst` (little-endian, `ty.size()` bytes).
pub(super) fn put_ascii(tok: &str, ty: ScalarType, dst: &mut [u8]) -> Result<(), PlyError> {
    let bad = || PlyError::Body(format!("'{}' is not a number", clip(tok)));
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
                return Err(PlyError::Body(format!(
                    "{v} is out of range for {}",
                    ty.ply_name()
                )));
            }
            dst.copy_from_slice(&v.to_le_bytes()[..ty.size()]);
        }
    }
    Ok(())
}

pub(super) fn as_text(line: &[u8]) -> Result<&str, PlyError> {
    std::str::from_utf8(line).map_err(|e| {
        PlyError::Body(format!(
            "not text (bad byte at column {})",
            e.valid_up_to() + 1
        ))
    })
}

/// Parses an ascii vertex line into a normalised record.
pub(super) fn parse_vertex_line(
    line: &[u8],
    props: &[Property],
    rec: &mut [u8],
) -> Result<(), PlyError> {
    let s = as_text(line)?;
    let mut toks = s.split_ascii_whitespace();
    let count_err = || {
        PlyError::Body(format!(
            "expected {} values, found {}",
            props.len(),
            s.split_ascii_whitespace().count()
        ))
    };
    for p in props {
        let tok = toks.next().ok_or_else(count_err)?;
        put_ascii(tok, p.ty, &mut rec[p.offset..p.offset + p.ty.size()])
            .map_err(|e| e.map(|e| format!("property '{}': {e}", p.name)))?;
    }
    if toks.next().is_some() {
        return Err(count_err());
    }
    Ok(())
}

/// Parses an ascii face line, collecting the list `fp` into `idx`.
pub(super) fn parse_face_line(
    line: &[u8],
    elem: &Element,
    fp: usize,
    vc: u64,
    idx: &mut Vec<u64>,
) -> Result<(), PlyError> {
    let s = as_text(line)?;
    let mut toks = s.split_ascii_whitespace();
    for (pi, p) in elem.props.iter().enumerate() {
        let missing = || PlyError::Body(format!("too few values (property '{}' missing)", p.name));
        let tok = toks.next().ok_or_else(missing)?;
        let Kind::List(ct, _) = p.kind else {
            continue;
        };
        let c = parse_int(tok).map_err(|e| e.map(|e| format!("list '{}' count: {e}", p.name)))?;
        let (_, hi) = ct.int_range();
        if c < 0 || c > hi {
            return Err(PlyError::Body(format!(
                "list '{}' count {c} is out of range for {}",
                p.name,
                ct.ply_name()
            )));
        }
        for _ in 0..c {
            let tok = toks.next().ok_or_else(|| {
                PlyError::Body(format!("list '{}' has fewer than {c} values", p.name))
            })?;
            if pi == fp {
                let v = parse_int(tok).map_err(|e| e.map(|e| format!("list '{}': {e}", p.name)))?;
                if v < 0 || v as u64 >= vc {
                    return Err(PlyError::Body(format!(
                        "vertex index {v} out of range ({vc} vertices)"
                    )));
                }
                idx.push(v as u64);
            }
        }
    }
    if toks.next().is_some() {
        return Err(PlyError::Body(
            "extra values after the last property".into(),
        ));
    }
    Ok(())
}

/// Bounded line reader tracking the line number and byte position.
pub(super) struct Lines {
    pub(super) r: BufReader<File>,
    pub(super) buf: Vec<u8>,
    /// Number of the line in `buf` (1-based; lines read so far).
    pub(super) line: u64,
    /// Byte offset just after the line in `buf`.
    pub(super) pos: u64,
}

impl Lines {
    pub(super) fn new(r: BufReader<File>, line: u64, pos: u64) -> Lines {
        Lines {
            r,
            buf: Vec::new(),
            line,
            pos,
        }
    }

    /// Reads the next line (without its `\n`) into `buf`; false at end of file.
    pub(super) fn next_raw(&mut self, limit: usize) -> Result<bool, PlyError> {
        self.buf.clear();
        loop {
            let avail = match self.r.fill_buf() {
                Ok(a) => a,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) => {
                    return Err(PlyError::Io(format!(
                        "read error at byte {}: {e}",
                        self.pos
                    )));
                }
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
                return Err(PlyError::Body(format!(
                    "line {}: longer than {limit} bytes",
                    self.line + 1
                )));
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
    pub(super) fn next_nonblank(&mut self) -> Result<bool, PlyError> {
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
pub(super) struct Bin {
    pub(super) r: BufReader<File>,
    pub(super) pos: u64,
    pub(super) len: u64,
    pub(super) big: bool,
}

impl Bin {
    /// Reads as much of `buf` as the file holds; returns the bytes read.
    pub(super) fn fill(&mut self, buf: &mut [u8]) -> Result<usize, PlyError> {
        let mut got = 0;
        while got < buf.len() {
            match self.r.read(&mut buf[got..]) {
                Ok(0) => break,
                Ok(k) => got += k,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(PlyError::Io(format!(
                        "read error at byte {}: {e}",
                        self.pos + got as u64
                    )));
                }
            }
        }
        self.pos += got as u64;
        Ok(got)
    }

    pub(super) fn read(&mut self, buf: &mut [u8]) -> Result<(), PlyError> {
        if self.fill(buf)? < buf.len() {
            return Err(PlyError::Truncated(format!(
                "file ends at byte {}",
                self.pos
            )));
        }
        Ok(())
    }

    pub(super) fn skip(&mut self, n: u64) -> Result<(), PlyError> {
        if n > self.len.saturating_sub(self.pos) {
            return Err(PlyError::Truncated(format!(
                "file ends at byte {}",
                self.len
            )));
        }
        // n <= len < 2^63.
        self.r
            .seek_relative(n as i64)
            .map_err(|e| PlyError::Io(format!("cannot seek at byte {}: {e}", self.pos)))?;
        self.pos += n;
        Ok(())
    }

    /// Reads a list count (must be non-negative).
    pub(super) fn read_count(&mut self, ct: ScalarType) -> Result<u64, PlyError> {
        let mut b = [0u8; 8];
        let n = ct.size();
        self.read(&mut b[..n])?;
        let v = int_at(&b[..n], ct, self.big);
        if v < 0 {
            return Err(PlyError::Body(format!(
                "negative list count {v} at byte {}",
                self.pos - n as u64
            )));
        }
        Ok(v as u64)
    }

    pub(super) fn skip_element(&mut self, e: &Element) -> Result<(), PlyError> {
        if let Some(size) = e.fixed_size() {
            let total = u128::from(e.count) * size as u128;
            let rem = self.len.saturating_sub(self.pos);
            if total > u128::from(rem) {
                // total > rem >= 0, so size > 0.
                return Err(PlyError::Truncated(format!(
                    "{} {} of {}: file ends at byte {}",
                    clip(&e.name),
                    rem / size as u64,
                    e.count,
                    self.len
                )));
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
                r.map_err(|m| m.map(|m| format!("{} {i} of {}: {m}", clip(&e.name), e.count)))?;
            }
        }
        Ok(())
    }
}
