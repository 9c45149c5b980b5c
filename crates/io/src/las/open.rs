//! Opening a LAS/LAZ file: every size and offset of the header, the VLRs, the EVLRs,
//! the waveform record and the point data checked against the file's length, in that
//! order, before anything is sized from them. Each step is a function of the mapped
//! bytes; `LasInput::open` runs them and keeps what they found.

use super::raw::{self, at, u16_at, u32_at, u64_at};
use super::{FORMAT_SIZES, Format, Header, LasInput, Vlr, check_regular, guard};
use crate::mmap::map_file;
use pointsieve_core::{Error, Fault, Result};
use std::fs::File;
use std::path::Path;

/// The fixed fields of the public header block, read and checked.
struct Fields {
    version: (u8, u8),
    header_size: usize,
    offset_to_points: u32,
    num_vlrs: u32,
    format: u8,
    compressed: bool,
    record_len: u16,
    /// The point count (the 64-bit one in LAS 1.4).
    count: u64,
    /// LAS 1.4's legacy and 64-bit counts when both are set and differ: decided by
    /// what the point data holds.
    disagree: Option<(u64, u64)>,
    evlr_start: u64,
    num_evlrs: u32,
    by_return: Vec<u64>,
    global_encoding: u16,
    /// Start of the waveform data packet record (LAS 1.3+; 0 when there is none).
    waveform_at: u64,
    scale: [f64; 3],
    offset: [f64; 3],
    bounds: ([f64; 3], [f64; 3]),
}

/// Where the file's waveform packets are: which EVLR, and where the point data must end.
struct Waveform {
    evlr: Option<usize>,
    end: u64,
}

impl LasInput {
    /// Opens and validates a LAS/LAZ file: every size and offset is checked against the
    /// file length before anything is allocated from it.
    pub fn open(path: &Path) -> Result<LasInput> {
        check_regular(path)?;
        let file = File::open(path)
            .map_err(|e| Error::bad_as(path, Fault::Unreadable, format!("cannot open: {e}")))?;
        let map = map_file(path, &file)?;
        let bytes: &[u8] = map.as_deref().unwrap_or(&[]);
        let file_len = bytes.len() as u64;
        let f = read_fields(path, bytes)?;
        let vlrs = read_vlrs(path, bytes, &f)?;
        let vlrs_end = f.header_size + vlrs.iter().map(|v| v.raw.len()).sum::<usize>();
        let (mut evlrs, evlr_at) = read_evlrs(path, bytes, &f)?;
        let mut warnings = Vec::new();
        let waveform = find_waveform(path, bytes, &f, &mut evlrs, &evlr_at, &mut warnings)?;
        let count = if f.compressed {
            check_laz_points(path, bytes, &f, &vlrs, &mut warnings)?
        } else {
            let data_end = if f.evlr_start > 0 {
                f.evlr_start.min(file_len)
            } else {
                file_len
            }
            .min(waveform.end);
            check_las_points(path, &f, data_end, &mut warnings)?
        };
        let mut notes = Vec::new();
        if vlrs.iter().chain(&evlrs).any(Vlr::is_copc) {
            notes.push(format!(
                "{} is COPC: its LAS/LAZ outputs drop the COPC info VLR and hierarchy EVLR (the records move, so the index would point at the wrong bytes) and are plain LAS/LAZ 1.4; -o OUT.copc.laz writes a new COPC file",
                path.display()
            ));
        }
        Ok(LasInput {
            path: path.to_path_buf(),
            header: Header {
                raw: bytes[..f.header_size].to_vec(),
                version: f.version,
                offset_to_points: f.offset_to_points,
                format: Format(f.format),
                compressed: f.compressed,
                record_len: f.record_len,
                count,
                scale: f.scale,
                offset: f.offset,
                bounds: f.bounds,
                evlr_start: f.evlr_start,
                num_evlrs: f.num_evlrs,
                by_return: f.by_return,
                pre_points: bytes[vlrs_end..f.offset_to_points as usize].to_vec(),
                waveform_evlr: waveform.evlr,
            },
            vlrs,
            evlrs,
            file_len,
            warnings,
            notes,
            map,
        })
    }
}

/// The signature, the version and the header block's size, checked against the file.
fn read_version(path: &Path, bytes: &[u8]) -> Result<((u8, u8), usize)> {
    let bad = |fault: Fault, m: String| Error::bad_as(path, fault, m);
    if bytes.len() < 4 || &bytes[at::SIGNATURE..4] != b"LASF" {
        return Err(bad(
            Fault::NotFormat,
            if bytes.is_empty() {
                "empty file, not a LAS file".into()
            } else {
                "not a LAS/LAZ file (signature is not LASF)".into()
            },
        ));
    }
    if bytes.len() < raw::MIN_HEADER {
        return Err(bad(
            Fault::Truncated,
            format!(
                "truncated header: file has {} bytes, a LAS header needs at least {}",
                bytes.len(),
                raw::MIN_HEADER
            ),
        ));
    }
    let version = (bytes[at::VERSION_MAJOR], bytes[at::VERSION_MINOR]);
    if version.0 != 1 || version.1 > 4 {
        return Err(bad(
            Fault::Unsupported,
            format!("unsupported LAS version {}.{}", version.0, version.1),
        ));
    }
    let header_size = u16_at(bytes, at::HEADER_SIZE) as usize;
    if header_size < raw::header_size_for(version.1) || header_size > bytes.len() {
        // Too small is a bad header; larger than the file, a cut-off one.
        let fault = if header_size > bytes.len() && header_size >= raw::header_size_for(version.1) {
            Fault::Truncated
        } else {
            Fault::Malformed
        };
        return Err(bad(
            fault,
            format!(
                "header size {header_size} is invalid for LAS {}.{} (file has {} bytes)",
                version.0,
                version.1,
                bytes.len()
            ),
        ));
    }
    Ok((version, header_size))
}

/// The public header block's fields, each checked where a later step would size
/// something from it.
fn read_fields(path: &Path, bytes: &[u8]) -> Result<Fields> {
    let bad = |m: String| Error::bad(path, m);
    let (version, header_size) = read_version(path, bytes)?;
    let fmt_byte = bytes[at::FORMAT];
    let format = fmt_byte & 0x3F;
    if format > 10 {
        return Err(Error::bad_as(
            path,
            Fault::Unsupported,
            format!("unsupported point format {format}"),
        ));
    }
    let record_len = u16_at(bytes, at::RECORD_LEN);
    if record_len < FORMAT_SIZES[format as usize] {
        return Err(bad(format!(
            "record length {record_len} is shorter than point format {format} needs ({})",
            FORMAT_SIZES[format as usize]
        )));
    }
    let legacy = u32_at(bytes, at::LEGACY_COUNT) as u64;
    let mut count = legacy;
    let mut disagree = None;
    let (mut evlr_start, mut num_evlrs) = (0u64, 0u32);
    let mut by_return: Vec<u64> = (0..5)
        .map(|i| u32_at(bytes, at::LEGACY_BY_RETURN + 4 * i) as u64)
        .collect();
    if version.1 >= 4 {
        evlr_start = u64_at(bytes, at::EVLR_START);
        num_evlrs = u32_at(bytes, at::NUM_EVLRS);
        let c64 = u64_at(bytes, at::COUNT);
        count = c64;
        if legacy != 0 && legacy != c64 {
            disagree = Some((legacy, c64));
        }
        by_return = (0..15)
            .map(|i| u64_at(bytes, at::BY_RETURN + 8 * i))
            .collect();
    }
    let waveform_at = if version.1 >= 3 {
        u64_at(bytes, at::WAVEFORM_START)
    } else {
        0
    };
    let scale = raw::xyz_at(bytes, at::SCALE);
    let offset = raw::xyz_at(bytes, at::OFFSET);
    check_scale(path, scale, offset)?;
    let offset_to_points = u32_at(bytes, at::OFFSET_TO_POINTS);
    if (offset_to_points as usize) < header_size {
        return Err(bad(format!(
            "offset to point data {offset_to_points} lies inside the header ({header_size} bytes)"
        )));
    }
    if offset_to_points as u64 > bytes.len() as u64 {
        return Err(Error::bad_as(
            path,
            Fault::Truncated,
            format!(
                "offset to point data {offset_to_points} lies beyond the end of the file ({} bytes)",
                bytes.len()
            ),
        ));
    }
    Ok(Fields {
        version,
        header_size,
        offset_to_points,
        num_vlrs: u32_at(bytes, at::NUM_VLRS),
        format,
        compressed: fmt_byte & 0xC0 != 0,
        record_len,
        count,
        disagree,
        evlr_start,
        num_evlrs,
        by_return,
        global_encoding: u16_at(bytes, at::GLOBAL_ENCODING),
        waveform_at,
        scale,
        offset,
        bounds: raw::bounds(bytes),
    })
}

/// Scale and offset must be finite, the scale non-zero, and X·scale + offset must stay
/// where squared distances are finite.
fn check_scale(path: &Path, scale: [f64; 3], offset: [f64; 3]) -> Result<()> {
    if (0..3).any(|a| scale[a].abs() * 2147483648.0 + offset[a].abs() > 1e150) {
        return Err(Error::bad(
            path,
            format!("scale {scale:?} and offset {offset:?} give coordinates beyond 1e150"),
        ));
    }
    if scale.iter().any(|s| !s.is_finite() || *s == 0.0) || offset.iter().any(|o| !o.is_finite()) {
        return Err(Error::bad(
            path,
            format!("invalid scale {scale:?} or offset {offset:?}"),
        ));
    }
    Ok(())
}

/// The VLRs between the header and the point data.
fn read_vlrs(path: &Path, bytes: &[u8], f: &Fields) -> Result<Vec<Vlr>> {
    let (num_vlrs, points) = (f.num_vlrs, f.offset_to_points as usize);
    let mut vlrs = Vec::new();
    let mut at = f.header_size;
    for v in 0..num_vlrs {
        if at + raw::VLR_HEADER > points {
            return Err(Error::bad(
                path,
                format!(
                    "VLR {v} of {num_vlrs} at byte {at} runs past the start of point data ({points})"
                ),
            ));
        }
        let len = u16_at(bytes, at + raw::VLR_LENGTH) as usize;
        let end = at + raw::VLR_HEADER + len;
        if end > points {
            return Err(Error::bad(
                path,
                format!(
                    "VLR {v} at byte {at} ({len} bytes) runs past the start of point data ({points})"
                ),
            ));
        }
        vlrs.push(Vlr::parse(bytes[at..end].to_vec(), false));
        at = end;
    }
    Ok(vlrs)
}

/// The EVLRs (LAS 1.4), with the byte each starts at.
fn read_evlrs(path: &Path, bytes: &[u8], f: &Fields) -> Result<(Vec<Vlr>, Vec<u64>)> {
    let (mut evlrs, mut starts) = (Vec::new(), Vec::new());
    if f.num_evlrs == 0 || f.evlr_start == 0 {
        return Ok((evlrs, starts));
    }
    let (num_evlrs, file_len) = (f.num_evlrs, bytes.len() as u64);
    let mut at = f.evlr_start;
    for v in 0..num_evlrs {
        if at
            .checked_add(raw::EVLR_HEADER as u64)
            .is_none_or(|e| e > file_len)
        {
            return Err(Error::bad_as(
                path,
                Fault::Truncated,
                format!(
                    "EVLR {v} of {num_evlrs} at byte {at} lies beyond the end of the file ({file_len})"
                ),
            ));
        }
        let len = u64_at(bytes, at as usize + raw::VLR_LENGTH);
        match at
            .checked_add(raw::EVLR_HEADER as u64)
            .and_then(|a| a.checked_add(len))
        {
            Some(e) if e <= file_len => {
                evlrs.push(Vlr::parse(bytes[at as usize..e as usize].to_vec(), true));
                starts.push(at);
                at = e;
            }
            _ => {
                return Err(Error::bad_as(
                    path,
                    Fault::Truncated,
                    format!(
                        "EVLR {v} at byte {at} ({len} bytes) runs past the end of the file ({file_len})"
                    ),
                ));
            }
        }
    }
    Ok((evlrs, starts))
}

/// Where the waveform packets inside the file (global encoding bit 1) are: LAS 1.4 has
/// them as an EVLR; LAS 1.3 as one record (with an EVLR header) after the points, added
/// to `evlrs` here so that every output copies it after its points.
fn find_waveform(
    path: &Path,
    bytes: &[u8],
    f: &Fields,
    evlrs: &mut Vec<Vlr>,
    evlr_at: &[u64],
    warnings: &mut Vec<String>,
) -> Result<Waveform> {
    let (start, file_len) = (f.waveform_at, bytes.len() as u64);
    let none = Waveform {
        evlr: None,
        end: file_len,
    };
    if start == 0 {
        return Ok(none);
    }
    if let Some(i) = evlr_at.iter().position(|&a| a == start) {
        return Ok(Waveform {
            evlr: Some(i),
            end: file_len,
        });
    }
    let points_len = if f.compressed {
        0
    } else {
        f.count.saturating_mul(f.record_len as u64)
    };
    let record_end = start
        .checked_add(raw::EVLR_HEADER as u64)
        .filter(|&e| e <= file_len)
        .and_then(|_| {
            u64_at(bytes, start as usize + raw::VLR_LENGTH)
                .checked_add(raw::EVLR_HEADER as u64)?
                .checked_add(start)
        })
        .filter(|&e| e <= file_len);
    if let Some(end) = record_end.filter(|_| {
        f.version.1 == 3 && start >= (f.offset_to_points as u64).saturating_add(points_len)
    }) {
        evlrs.push(Vlr::parse(
            bytes[start as usize..end as usize].to_vec(),
            true,
        ));
        return Ok(Waveform {
            evlr: Some(evlrs.len() - 1),
            end: start,
        });
    }
    if f.global_encoding & 2 != 0 {
        return Err(Error::bad(
            path,
            format!(
                "internal waveform data at byte {start} cannot be kept: it is not a complete {} in the file ({file_len} bytes)",
                if f.version.1 == 3 {
                    "waveform data packet record after the points"
                } else {
                    "EVLR"
                }
            ),
        ));
    }
    warnings.push(format!(
        "{}: the header's start of waveform data ({start}) points at no waveform record and the internal-waveform bit is not set: ignored (0 in the outputs)",
        path.display()
    ));
    Ok(none)
}

/// Uncompressed point data must hold the header's count; returns the count used.
fn check_las_points(
    path: &Path,
    f: &Fields,
    data_end: u64,
    warnings: &mut Vec<String>,
) -> Result<u64> {
    let record_len = f.record_len;
    let have = data_end.saturating_sub(f.offset_to_points as u64);
    let records = have / record_len as u64;
    let mut count = f.count;
    if let Some((legacy, c64)) = f.disagree {
        count = choose_count(
            path,
            legacy,
            c64,
            |n| n <= records,
            |n| n == records,
            &format!("the point data holds {records} records of {record_len} bytes"),
            warnings,
        )?;
    }
    let need = count.saturating_mul(record_len as u64);
    if need > have {
        return Err(Error::bad_as(
            path,
            Fault::Truncated,
            format!(
                "header says {count} points of {record_len} bytes ({need} bytes) but the file holds {have} bytes of point data ({records} complete records): truncated or wrong header"
            ),
        ));
    }
    if records > count {
        warnings.push(format!(
            "{}: the point data holds {records} complete records but the header counts {count}: the last {} are not read",
            path.display(),
            records - count
        ));
    }
    Ok(count)
}

/// LAZ point data: the laszip VLR and the chunk table must hold the header's count;
/// returns the count used.
fn check_laz_points(
    path: &Path,
    bytes: &[u8],
    f: &Fields,
    vlrs: &[Vlr],
    warnings: &mut Vec<String>,
) -> Result<u64> {
    let Some(v) = vlrs.iter().find(|v| v.is_laszip()) else {
        return Err(Error::bad(
            path,
            "compressed point format but no laszip VLR: not a valid LAZ file",
        ));
    };
    let check = |n: u64| {
        validate_laz(
            path,
            bytes,
            n,
            f.record_len as usize,
            f.offset_to_points as u64,
            v,
        )
    };
    let mut count = f.count;
    if let Some((legacy, c64)) = f.disagree {
        // The compressor version is checked before any count is.
        check(0)?;
        let (l, c) = (check(legacy), check(c64));
        let fits = |n: u64| if n == legacy { l.is_ok() } else { c.is_ok() };
        let exact = |n: u64| {
            if n == legacy {
                matches!(l, Ok(true))
            } else {
                matches!(c, Ok(true))
            }
        };
        count = choose_count(
            path,
            legacy,
            c64,
            fits,
            exact,
            "the LAZ chunk table",
            warnings,
        )?;
    }
    check(count)?;
    Ok(count)
}

/// Chooses between the legacy and the 64-bit point count of a LAS 1.4 header that
/// disagree: the one that is exactly what the point data holds (`exact`), else the only
/// one that fits in it, else, when both fit, the larger (fewer records left unread).
/// Neither fitting is an error. The choice is a warning that names both counts.
fn choose_count(
    path: &Path,
    legacy: u64,
    c64: u64,
    fits: impl Fn(u64) -> bool,
    exact: impl Fn(u64) -> bool,
    what: &str,
    warnings: &mut Vec<String>,
) -> Result<u64> {
    let (use_, why) = match (exact(legacy), exact(c64), fits(legacy), fits(c64)) {
        (true, false, _, _) => (legacy, "matches"),
        (false, true, _, _) => (c64, "matches"),
        (_, _, true, false) => (legacy, "is the one that fits"),
        (_, _, false, true) => (c64, "is the one that fits"),
        (_, _, true, true) => (legacy.max(c64), "is the larger; both fit"),
        (_, _, false, false) => {
            return Err(Error::bad(
                path,
                format!(
                    "LAS 1.4 header: legacy point count {legacy} and 64-bit point count {c64} disagree and neither fits {what}: truncated or wrong header"
                ),
            ));
        }
    };
    warnings.push(format!(
        "{}: LAS 1.4 header: legacy point count {legacy} and 64-bit point count {c64} disagree; using {use_}, which {why} {what}",
        path.display()
    ));
    Ok(use_)
}

/// Checks a LAZ file's laszip VLR and chunk table against the file before anything is
/// sized from them: the decoder would otherwise allocate from corrupt counts. Returns
/// whether `h_count` is exactly what the chunks hold (with fixed-size chunks: falls in
/// the last chunk), false for a count of 0.
fn validate_laz(
    path: &Path,
    bytes: &[u8],
    h_count: u64,
    rl: usize,
    offset_to_points: u64,
    vlr: &Vlr,
) -> Result<bool> {
    let bad = |m: String| Error::bad(path, m);
    let cut = |m: String| Error::bad_as(path, Fault::Truncated, m);
    // The compressor first: point-wise LASzip (before 2.0) has no chunk table, so
    // nothing after this could be read as one.
    let compressor = vlr.payload().get(0..2).map(|b| u16_at(b, 0));
    if compressor == Some(1) {
        return Err(Error::bad_as(
            path,
            Fault::Unsupported,
            "point-wise LASzip (compressor 1) is not supported; re-compress with laszip or pdal translate",
        ));
    }
    let lv = laz::LazVlr::read_from(vlr.payload())
        .map_err(|e| bad(format!("invalid laszip VLR: {e}")))?;
    // Item sizes are u16 and their sum can overflow inside laz: add them here.
    let items: u64 = lv.items().iter().map(|i| i.size() as u64).sum();
    if items != rl as u64 {
        return Err(bad(format!(
            "laszip items are {items} bytes per point but the header says {rl}"
        )));
    }
    let variable = lv.uses_variable_size_chunks();
    if !variable && (lv.chunk_size() == 0 || lv.chunk_size() as u64 * rl as u64 > 1 << 30) {
        return Err(bad(format!(
            "laszip chunk size {} is invalid",
            lv.chunk_size()
        )));
    }
    if h_count == 0 {
        return Ok(false);
    }
    let file_len = bytes.len() as u64;
    let at = offset_to_points as usize;
    if at + 8 > bytes.len() {
        return Err(cut(format!(
            "LAZ data missing: file ends at byte {file_len}"
        )));
    }
    let mut table_at = i64::from_le_bytes(bytes[at..at + 8].try_into().unwrap());
    if table_at <= offset_to_points as i64 && bytes.len() >= 8 {
        table_at = i64::from_le_bytes(bytes[bytes.len() - 8..].try_into().unwrap());
    }
    if table_at <= offset_to_points as i64 || table_at as u64 + 8 > file_len {
        return Err(bad(format!(
            "LAZ chunk table offset {table_at} lies outside the file ({file_len} bytes): truncated or corrupt"
        )));
    }
    let t = table_at as usize;
    let chunks = u32::from_le_bytes(bytes[t + 4..t + 8].try_into().unwrap()) as u64;
    let max_chunks = if variable {
        h_count
    } else {
        h_count.div_ceil(lv.chunk_size() as u64)
    };
    if chunks == 0 || chunks > max_chunks.max(1) || chunks > file_len {
        return Err(bad(format!(
            "LAZ chunk table lists {chunks} chunks for {h_count} points: corrupt chunk table or wrong point count"
        )));
    }
    let mut cur = std::io::Cursor::new(bytes);
    cur.set_position(offset_to_points);
    let table = guard(|| laz::laszip::ChunkTable::read_from(&mut cur, &lv))
        .and_then(|r| r.map_err(|e| e.to_string()))
        .map_err(|e| bad(format!("corrupt LAZ chunk table: {e}")))?;
    let entries = table.as_ref();
    let mut bytes_total = 0u64;
    let mut points_total = 0u64;
    for (i, e) in entries.iter().enumerate() {
        bytes_total = bytes_total.saturating_add(e.byte_count);
        points_total = points_total.saturating_add(e.point_count);
        if e.byte_count > file_len || (variable && e.point_count > h_count) {
            return Err(bad(format!(
                "LAZ chunk {i} claims {} bytes / {} points: corrupt chunk table",
                e.byte_count, e.point_count
            )));
        }
    }
    if bytes_total > file_len {
        return Err(cut(format!(
            "LAZ chunks claim {bytes_total} bytes but the file has {file_len}: truncated or corrupt"
        )));
    }
    if points_total < h_count {
        return Err(cut(format!(
            "header says {h_count} points but the LAZ chunks hold at most {points_total}: truncated or wrong header"
        )));
    }
    check_layer_sizes(path, bytes, &lv, rl, offset_to_points + 8, entries)?;
    Ok(if variable {
        points_total == h_count
    } else {
        h_count > points_total.saturating_sub(lv.chunk_size() as u64)
    })
}

/// Layered (LAS 1.4) LAZ chunks start with the raw first point, a u32 point count and
/// one u32 byte size per layer; the decoder allocates each layer at the size given, so
/// they must fit in the chunk's bytes (a corrupt size would be a multi-GB allocation).
fn check_layer_sizes(
    path: &Path,
    bytes: &[u8],
    lv: &laz::LazVlr,
    rl: usize,
    first_chunk: u64,
    entries: &[laz::laszip::ChunkTableEntry],
) -> Result<()> {
    use laz::LazItemType as T;
    let mut layers = 0usize;
    for item in lv.items() {
        if item.version() < 3 {
            return Ok(()); // not layered: sequential arithmetic coding, no sizes
        }
        layers += match item.item_type() {
            T::Point14 => 9,
            T::RGB14 | T::WavePacket14 => 1,
            T::RGBNIR14 => 2,
            T::Byte14(n) => n as usize,
            _ => 0,
        };
    }
    let header = (rl + 4 + 4 * layers) as u64;
    let mut at = first_chunk;
    for (i, e) in entries.iter().enumerate() {
        if e.point_count == 0 {
            at = at.saturating_add(e.byte_count);
            continue;
        }
        let start = at as usize;
        if e.byte_count < header || at.saturating_add(header) > bytes.len() as u64 {
            return Err(Error::bad(
                path,
                format!(
                    "LAZ chunk {i} at byte {at} is too short for its layer table: truncated or corrupt"
                ),
            ));
        }
        let sizes = &bytes[start + rl + 4..start + header as usize];
        let total: u64 = sizes
            .chunks_exact(4)
            .map(|b| u32::from_le_bytes(b.try_into().unwrap()) as u64)
            .sum();
        if total > e.byte_count - header {
            return Err(Error::bad(
                path,
                format!(
                    "LAZ chunk {i} at byte {at}: its layers claim {total} bytes but the chunk holds {}: corrupt",
                    e.byte_count - header
                ),
            ));
        }
        at = at.saturating_add(e.byte_count);
    }
    Ok(())
}
