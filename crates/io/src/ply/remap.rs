//! Renumbering the vertex references of a record when vertices are removed.

use super::*;

impl PlyInput {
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
    ) -> Result<bool, PlyError> {
        let e = &self.elements[elem];
        let none: &[usize] = &[];
        let refs = (self.refs.iter().find(|(re, _)| *re == elem)).map_or(none, |(_, ps)| ps);
        let r = Remap {
            e,
            refs,
            map,
            is_face: self.face.is_some_and(|(fe, _)| fe == elem),
            strip: e.name.contains("strip"),
        };
        out.clear();
        match self.format {
            PlyFormat::Ascii => remap_ascii(&r, rec, out),
            f => remap_binary(&r, rec, f == PlyFormat::BinaryBigEndian, out),
        }
    }
}

/// One element's renumbering: which of its properties refer to vertices, the map, and
/// what a lost vertex does (a face is dropped, a strip is split, other lists shrink).
struct Remap<'a> {
    e: &'a Element,
    refs: &'a [usize],
    map: &'a [u64],
    is_face: bool,
    strip: bool,
}

impl Remap<'_> {
    /// Some(new index), None if the vertex is gone; -1 in a list stays -1.
    fn renumber(&self, v: i64, pi: usize, list: bool) -> Result<Option<i64>, PlyError> {
        if list && v == -1 {
            return Ok(Some(-1));
        }
        match usize::try_from(v).ok().and_then(|i| self.map.get(i)) {
            Some(&m) => Ok((m != u64::MAX).then_some(m as i64)),
            None => Err(PlyError::Body(format!(
                "'{}' vertex index {v} out of range ({} vertices)",
                clip(&self.e.props[pi].name),
                self.map.len()
            ))),
        }
    }

    /// Emits the new items of a reference list, from the old ones; gives (a face lost
    /// a vertex, items emitted). A strip's marks are held back until a vertex follows
    /// one, so none leads, trails or doubles. Nothing is allocated (records stream).
    fn relist(
        &self,
        old: &mut dyn Iterator<Item = Result<i64, PlyError>>,
        pi: usize,
        emit: &mut dyn FnMut(i64),
    ) -> Result<(bool, usize), PlyError> {
        let (mut lost, mut n, mut mark) = (false, 0usize, false);
        for v in old {
            let m = match self.renumber(v?, pi, true)? {
                Some(m) => m,
                None if self.is_face => {
                    lost = true;
                    continue;
                }
                None if self.strip => -1,
                None => continue,
            };
            if self.strip && m == -1 {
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
    }
}

/// [`PlyInput::remap_record`] of an ascii line.
fn remap_ascii(r: &Remap, rec: &[u8], out: &mut Vec<u8>) -> Result<bool, PlyError> {
    let refs = r.refs;
    let mut lost = false;
    let s = as_text(rec)?;
    let mut toks = s.split_ascii_whitespace();
    let mut words: Vec<String> = Vec::new();
    for (pi, p) in r.e.props.iter().enumerate() {
        let is_ref = refs.contains(&pi);
        let missing = || {
            PlyError::Body(format!(
                "too few values (property '{}' missing)",
                clip(&p.name)
            ))
        };
        match p.kind {
            Kind::Scalar(_) if is_ref => {
                let v = parse_int(toks.next().ok_or_else(missing)?)?;
                match r.renumber(v, pi, false)? {
                    Some(m) => words.push(m.to_string()),
                    None => lost = true,
                }
            }
            Kind::Scalar(_) => words.push(toks.next().ok_or_else(missing)?.to_string()),
            Kind::List(ct, _) => {
                let c = parse_int(toks.next().ok_or_else(missing)?)?;
                if c < 0 || c > ct.int_range().1 {
                    return Err(PlyError::Body(format!(
                        "list '{}' count {c} is out of range for {}",
                        clip(&p.name),
                        ct.ply_name()
                    )));
                }
                let slot = words.len();
                words.push(c.to_string());
                let mut seen = 0i64;
                let mut old = (&mut toks).take(c as usize).inspect(|_| seen += 1);
                if is_ref {
                    let mut ints = (&mut old).map(parse_int);
                    let (l, n) = r.relist(&mut ints, pi, &mut |v| words.push(v.to_string()))?;
                    lost |= l;
                    words[slot] = n.to_string();
                } else {
                    words.extend(old.map(str::to_string));
                }
                if seen < c {
                    return Err(PlyError::Body(format!(
                        "list '{}' has fewer than {c} values",
                        clip(&p.name)
                    )));
                }
            }
        }
    }
    if toks.next().is_some() {
        return Err(PlyError::Body(
            "extra values after the last property".into(),
        ));
    }
    out.extend_from_slice(words.join(" ").as_bytes());
    Ok(!lost)
}

/// [`PlyInput::remap_record`] of a binary record in the file's byte order.
fn remap_binary(r: &Remap, rec: &[u8], big: bool, out: &mut Vec<u8>) -> Result<bool, PlyError> {
    let refs = r.refs;
    let mut lost = false;
    let short = || {
        PlyError::Body(format!(
            "{} record shorter than its properties",
            clip(&r.e.name)
        ))
    };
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
    for (pi, p) in r.e.props.iter().enumerate() {
        let is_ref = refs.contains(&pi);
        match p.kind {
            Kind::Scalar(t) => {
                let b = rec.get(at..at + t.size()).ok_or_else(short)?;
                at += t.size();
                if !is_ref {
                    out.extend_from_slice(b);
                    continue;
                }
                match r.renumber(int_at(b, t, big), pi, false)? {
                    Some(m) => push(out, t, m),
                    None => lost = true,
                }
            }
            Kind::List(ct, it) => {
                let cb = rec.get(at..at + ct.size()).ok_or_else(short)?;
                let c = int_at(cb, ct, big);
                if c < 0 {
                    return Err(PlyError::Body(format!("negative list count {c}")));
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
                let (l, n) = r.relist(&mut ints, pi, &mut |v| push(out, it, v))?;
                lost |= l;
                put(&mut out[slot..slot + ct.size()], ct, n as i64);
            }
        }
    }
    Ok(!lost)
}
