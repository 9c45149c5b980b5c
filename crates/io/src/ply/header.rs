//! The PLY header: parsed and checked against the file's size before any body byte is
//! read; [`PlyInput::open`].

use super::*;
use std::fs::File;
use std::io::BufReader;
use std::path::Path;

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

/// Parses the header from the first line, bounded by [`MAX_HEADER`] bytes.
fn parse_header(lines: &mut Lines) -> Result<Header, PlyError> {
    if !lines.next_raw(MAX_HEADER)? {
        return Err(PlyError::Header("not a PLY file: it is empty".into()));
    }
    if String::from_utf8_lossy(&lines.buf).trim_end() != "ply" {
        return Err(PlyError::Header(
            "line 1: not a PLY file (the first line must be 'ply')".into(),
        ));
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut comments = Vec::new();
    let mut obj_info = Vec::new();
    loop {
        if lines.pos > MAX_HEADER as u64 {
            return Err(PlyError::Header(format!(
                "end_header missing: no end_header in the first {} bytes",
                MAX_HEADER
            )));
        }
        if !lines.next_raw(MAX_HEADER)? {
            return Err(PlyError::Truncated(format!(
                "end_header missing: the file ends after header line {}",
                lines.line
            )));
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
                    return Err(PlyError::Header(format!("line {n}: second format line")));
                }
                format = Some(format_line(n, &toks)?);
            }
            "element" => {
                let e = element_line(n, &toks, &elements)?;
                elements.push(e);
            }
            "property" => {
                let Some(elem) = elements.last_mut() else {
                    return Err(PlyError::Header(format!(
                        "line {n}: property before any element line"
                    )));
                };
                property_line(n, &toks, elem)?;
            }
            "end_header" => break,
            other
                if other.parse::<f64>().is_ok()
                    || line
                        .contains(|c: char| (c.is_control() && c != '\t') || c == '\u{fffd}') =>
            {
                return Err(PlyError::Header(format!(
                    "line {n}: end_header missing (found body data where a header line \
                     was expected)"
                )));
            }
            other => {
                return Err(PlyError::Header(format!(
                    "line {n}: unknown header keyword '{}'",
                    clip(other)
                )));
            }
        }
    }
    let format = format.ok_or_else(|| PlyError::Header("PLY has no format line".into()))?;
    Ok(Header {
        format,
        elements,
        comments,
        obj_info,
        len: lines.pos,
        lines: lines.line,
    })
}

/// The format of a `format <type> <version>` line (line `n`, split into `toks`).
fn format_line(n: u64, toks: &[&str]) -> Result<PlyFormat, PlyError> {
    let (Some(name), Some(version), None) = (toks.get(1), toks.get(2), toks.get(3)) else {
        return Err(PlyError::Header(format!(
            "line {n}: malformed format line (expected 'format <type> 1.0')"
        )));
    };
    let f = PlyFormat::from_name(name).ok_or_else(|| {
        PlyError::Header(format!(
            "line {n}: unknown format '{}' (expected ascii, \
             binary_little_endian or binary_big_endian)",
            clip(name)
        ))
    })?;
    if version.parse::<f64>().ok() != Some(1.0) {
        return Err(PlyError::Unsupported(format!(
            "line {n}: unsupported PLY version '{}' (expected 1.0)",
            clip(version)
        )));
    }
    Ok(f)
}

/// The element a `element <name> <count>` line declares (no properties yet); a name
/// already in `elements` is refused.
fn element_line(n: u64, toks: &[&str], elements: &[Element]) -> Result<Element, PlyError> {
    let (Some(name), Some(count), None) = (toks.get(1), toks.get(2), toks.get(3)) else {
        return Err(PlyError::Header(format!(
            "line {n}: malformed element line (expected 'element <name> <count>')"
        )));
    };
    let count: u64 = count.parse().map_err(|_| {
        PlyError::Header(format!(
            "line {n}: element count '{}' is not a non-negative integer",
            clip(count)
        ))
    })?;
    if elements.iter().any(|e| e.name == *name) {
        return Err(PlyError::Header(format!(
            "line {n}: duplicate element '{}'",
            clip(name)
        )));
    }
    Ok(Element {
        name: name.to_string(),
        count,
        props: Vec::new(),
    })
}

/// Adds the property of a `property ...` line to `elem`, the element it follows.
fn property_line(n: u64, toks: &[&str], elem: &mut Element) -> Result<(), PlyError> {
    let ty = |s: &str| {
        ScalarType::from_name(s).ok_or_else(|| {
            PlyError::Header(format!("line {n}: unknown property type '{}'", clip(s)))
        })
    };
    let (kind, name) = match toks[1..] {
        ["list", ct, it, name] => {
            let (ct, it) = (ty(ct)?, ty(it)?);
            if ct.is_float() {
                return Err(PlyError::Header(format!(
                    "line {n}: list count type must be an integer type, not {}",
                    ct.ply_name()
                )));
            }
            (Kind::List(ct, it), name)
        }
        [t, name] if t != "list" => (Kind::Scalar(ty(t)?), name),
        _ => {
            return Err(PlyError::Header(format!(
                "line {n}: malformed property line (expected 'property <type> \
                 <name>' or 'property list <count type> <item type> <name>')"
            )));
        }
    };
    if elem.props.iter().any(|p| p.name == name) {
        return Err(PlyError::Header(format!(
            "line {n}: duplicate property '{}' in element '{}'",
            clip(name),
            clip(&elem.name)
        )));
    }
    if elem.name == "vertex" && matches!(kind, Kind::List(..)) {
        return Err(PlyError::Unsupported(format!(
            "line {n}: vertex property '{}' is a list: unsupported",
            clip(name)
        )));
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
        return Err(PlyError::Header(format!(
            "line {n}: {} {what}, not {}",
            clip(&elem.name),
            it.ply_name()
        )));
    }
    elem.props.push(ElemProp {
        name: name.to_string(),
        kind,
    });
    Ok(())
}

/// Checks that the body can hold what the header declares (binary: the fixed parts
/// exactly, lists as empty; ascii: two bytes per value), so that no count from the
/// header exceeds what the file can hold.
fn check_body(h: &Header, file_len: u64) -> Result<(), PlyError> {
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
                return Err(PlyError::Truncated(format!(
                    "{} {fit} of {}: file ends at byte {file_len}",
                    clip(&e.name),
                    e.count
                )));
            }
            return Err(PlyError::Truncated(format!(
                "body too short: element '{}' declares {} instances, which need at least \
                 {total} bytes after the header (with the elements before it), but the body \
                 has {body} bytes",
                clip(&e.name),
                e.count
            )));
        }
        need = total;
        exact &= fixed;
    }
    Ok(())
}

impl PlyInput {
    /// Opens `path`, parses and validates the header, and for binary formats checks
    /// that the body is long enough for what the header declares.
    pub fn open(path: &Path) -> Result<PlyInput, PlyError> {
        let file = File::open(path).map_err(|e| PlyError::Io(format!("cannot open: {e}")))?;
        let file_len = file
            .metadata()
            .map_err(|e| PlyError::Io(format!("cannot read metadata: {e}")))?
            .len();
        let mut lines = Lines::new(BufReader::with_capacity(64 << 10, file), 0, 0);
        let h = parse_header(&mut lines)?;
        let vertex_elem = h
            .elements
            .iter()
            .position(|e| e.name == "vertex")
            .ok_or_else(|| PlyError::Header("PLY has no vertex element".into()))?;
        let ve = &h.elements[vertex_elem];
        let mut properties = Vec::with_capacity(ve.props.len());
        let mut offset = 0;
        for p in &ve.props {
            let Kind::Scalar(ty) = p.kind else {
                return Err(PlyError::Unsupported(format!(
                    "vertex property '{}' is a list: unsupported",
                    p.name
                )));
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
                .ok_or_else(|| PlyError::Header(format!("PLY has no {axis} property")))?;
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
}
