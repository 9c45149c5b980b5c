//! LAS and LAZ: the header, VLRs and EVLRs as raw bytes under a small typed layer,
//! records streamed in blocks, and a writer that copies records byte for byte and
//! patches only the header fields that must change (counts, bounds, offsets).
//!
//! LAS is read through a memory map; LAZ through the laz crate's parallel chunk
//! decompressor into a bounded block buffer. Nothing here holds a whole cloud.

use crate::mmap::map_file;
use crate::staged::{Staged, Temps};
use memmap2::Mmap;
use pointsieve_core::{Error, Result};
use std::fs::File;
use std::io::{BufReader, BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Minimum record length of each point format 0–10.
pub const FORMAT_SIZES: [u16; 11] = [20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67];

/// Records per streamed block (bounded buffer for LAZ; slice length for LAS).
pub const BLOCK_RECORDS: usize = 50_000;

const LASZIP_USER: &[u8] = b"laszip encoded";
const LASZIP_RECORD: u16 = 22204;

fn u16_at(b: &[u8], o: usize) -> u16 {
    u16::from_le_bytes([b[o], b[o + 1]])
}
fn u32_at(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes(b[o..o + 4].try_into().unwrap())
}
fn u64_at(b: &[u8], o: usize) -> u64 {
    u64::from_le_bytes(b[o..o + 8].try_into().unwrap())
}
fn f64_at(b: &[u8], o: usize) -> f64 {
    f64::from_le_bytes(b[o..o + 8].try_into().unwrap())
}

/// Field access on raw point records of one point format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Format(pub u8);

impl Format {
    /// True for the LAS 1.4 formats 6–10.
    #[inline]
    pub fn extended(self) -> bool {
        self.0 >= 6
    }
    /// Raw integer X, Y, Z.
    #[inline]
    pub fn xyz(self, r: &[u8]) -> [i32; 3] {
        [
            i32::from_le_bytes(r[0..4].try_into().unwrap()),
            i32::from_le_bytes(r[4..8].try_into().unwrap()),
            i32::from_le_bytes(r[8..12].try_into().unwrap()),
        ]
    }
    /// Return number.
    #[inline]
    pub fn return_number(self, r: &[u8]) -> u8 {
        if self.extended() {
            r[14] & 0x0F
        } else {
            r[14] & 0x07
        }
    }
    /// Classification.
    #[inline]
    pub fn class(self, r: &[u8]) -> u8 {
        if self.extended() { r[16] } else { r[15] & 0x1F }
    }
    /// Withheld flag.
    #[inline]
    pub fn withheld(self, r: &[u8]) -> bool {
        if self.extended() {
            r[15] & 0x04 != 0
        } else {
            r[15] & 0x80 != 0
        }
    }
    /// Sets the classification (formats 0–5 keep their synthetic/keypoint/withheld bits).
    #[inline]
    pub fn set_class(self, r: &mut [u8], c: u8) {
        if self.extended() {
            r[16] = c;
        } else {
            r[15] = (r[15] & 0xE0) | (c & 0x1F);
        }
    }
    /// Sets the withheld flag.
    #[inline]
    pub fn set_withheld(self, r: &mut [u8]) {
        if self.extended() {
            r[15] |= 0x04;
        } else {
            r[15] |= 0x80;
        }
    }
    /// Writes raw integer X, Y, Z.
    #[inline]
    pub fn set_xyz(self, r: &mut [u8], v: [i32; 3]) {
        r[0..4].copy_from_slice(&v[0].to_le_bytes());
        r[4..8].copy_from_slice(&v[1].to_le_bytes());
        r[8..12].copy_from_slice(&v[2].to_le_bytes());
    }
}

/// A variable-length record, kept as its raw bytes (header + payload).
#[derive(Debug, Clone)]
pub struct Vlr {
    /// Header and payload exactly as in the file.
    pub raw: Vec<u8>,
    /// User id (trailing NULs removed).
    pub user_id: String,
    /// Record id.
    pub record_id: u16,
    /// Description (trailing NULs removed).
    pub description: String,
    /// Offset of the payload within `raw` (54 for VLRs, 60 for EVLRs).
    pub payload_at: usize,
}

impl Vlr {
    fn parse(raw: Vec<u8>, extended: bool) -> Vlr {
        let text = |b: &[u8]| {
            String::from_utf8_lossy(b)
                .trim_end_matches('\0')
                .trim()
                .to_string()
        };
        let (desc_at, payload_at) = if extended { (28, 60) } else { (22, 54) };
        Vlr {
            user_id: text(&raw[2..18]),
            record_id: u16_at(&raw, 18),
            description: text(&raw[desc_at..desc_at + 32]),
            payload_at,
            raw,
        }
    }
    /// The payload bytes.
    pub fn payload(&self) -> &[u8] {
        &self.raw[self.payload_at..]
    }
    fn is_laszip(&self) -> bool {
        self.raw[2..18].starts_with(LASZIP_USER) && self.record_id == LASZIP_RECORD
    }
    /// A COPC record: the info VLR ("copc", 1) and hierarchy EVLR ("copc", 1000) locate
    /// records by byte offset, so they are wrong in any file whose records were rewritten.
    /// Any other "copc" record (PDAL's extents, 10000) describes the old records too.
    pub fn is_copc(&self) -> bool {
        self.user_id == "copc"
    }
}

/// The parsed public header block (raw bytes kept for a faithful copy).
#[derive(Debug, Clone)]
pub struct Header {
    /// The header bytes exactly as read (header_size bytes).
    pub raw: Vec<u8>,
    /// (major, minor) version.
    pub version: (u8, u8),
    /// Offset to point data.
    pub offset_to_points: u32,
    /// Point format 0–10 (compression bits removed).
    pub format: Format,
    /// True for LAZ.
    pub compressed: bool,
    /// Bytes per record (incl. extra bytes).
    pub record_len: u16,
    /// Number of point records.
    pub count: u64,
    /// Scale factors.
    pub scale: [f64; 3],
    /// Offsets.
    pub offset: [f64; 3],
    /// Bounds from the header (min, max), not trusted for anything but `info`.
    pub bounds: ([f64; 3], [f64; 3]),
    /// Start of the first EVLR (LAS 1.4), 0 if none.
    pub evlr_start: u64,
    /// Number of EVLRs.
    pub num_evlrs: u32,
    /// Legacy counts by return (5) or LAS 1.4 counts by return (15).
    pub by_return: Vec<u64>,
    /// Bytes between the last VLR and the point data (LAS 1.0's 0xCCDD start
    /// signature, user data after the header); written again after the output's VLRs.
    pub pre_points: Vec<u8>,
    /// Which of the file's EVLRs is the waveform data packet record (LAS 1.3/1.4 with
    /// internal waveforms; for LAS 1.3 the record after the points is listed as an
    /// EVLR): the writer points header byte 227 at its new position.
    pub waveform_evlr: Option<usize>,
}

impl Header {
    /// Bytes of extra data per record beyond the point format's own fields.
    pub fn extra_bytes(&self) -> u16 {
        self.record_len - FORMAT_SIZES[self.format.0 as usize]
    }
}

/// An opened LAS or LAZ file.
pub struct LasInput {
    /// Path as given.
    pub path: PathBuf,
    /// Header.
    pub header: Header,
    /// VLRs in file order (the laszip VLR included, for LAZ).
    pub vlrs: Vec<Vlr>,
    /// EVLRs in file order.
    pub evlrs: Vec<Vlr>,
    /// File length.
    pub file_len: u64,
    /// Warnings about the file (a header count chosen over another, records the header
    /// does not count), for the run's warnings.
    pub warnings: Vec<String>,
    /// Notes about what its LAS/LAZ outputs change (COPC index dropped).
    pub notes: Vec<String>,
    map: Option<Mmap>,
}

impl LasInput {
    /// Opens and validates a LAS/LAZ file: every size and offset is checked against the
    /// file length before anything is allocated from it.
    pub fn open(path: &Path) -> Result<LasInput> {
        check_regular(path)?;
        let file = File::open(path).map_err(|e| Error::bad(path, format!("cannot open: {e}")))?;
        let map = map_file(path, &file)?;
        let bytes: &[u8] = map.as_deref().unwrap_or(&[]);
        let file_len = bytes.len() as u64;
        let bad = |m: String| Error::bad(path, m);
        if bytes.len() < 4 || &bytes[0..4] != b"LASF" {
            return Err(bad(if bytes.is_empty() {
                "empty file, not a LAS file".into()
            } else {
                "not a LAS/LAZ file (signature is not LASF)".into()
            }));
        }
        if bytes.len() < 227 {
            return Err(bad(format!(
                "truncated header: file has {} bytes, a LAS header needs at least 227",
                bytes.len()
            )));
        }
        let version = (bytes[24], bytes[25]);
        if version.0 != 1 || version.1 > 4 {
            return Err(bad(format!(
                "unsupported LAS version {}.{}",
                version.0, version.1
            )));
        }
        let header_size = u16_at(bytes, 94) as usize;
        let min_header = match version.1 {
            0..=2 => 227,
            3 => 235,
            _ => 375,
        };
        if header_size < min_header || header_size > bytes.len() {
            return Err(bad(format!(
                "header size {header_size} is invalid for LAS {}.{} (file has {} bytes)",
                version.0,
                version.1,
                bytes.len()
            )));
        }
        let raw = bytes[..header_size].to_vec();
        let offset_to_points = u32_at(bytes, 96);
        let num_vlrs = u32_at(bytes, 100);
        let fmt_byte = bytes[104];
        let compressed = fmt_byte & 0xC0 != 0;
        let format = fmt_byte & 0x3F;
        if format > 10 {
            return Err(bad(format!("unsupported point format {format}")));
        }
        let record_len = u16_at(bytes, 105);
        if record_len < FORMAT_SIZES[format as usize] {
            return Err(bad(format!(
                "record length {record_len} is shorter than point format {format} needs ({})",
                FORMAT_SIZES[format as usize]
            )));
        }
        let legacy = u32_at(bytes, 107) as u64;
        let mut count = legacy;
        // LAS 1.4 with a legacy count that disagrees with the 64-bit one: decided below
        // by what the point data holds.
        let mut disagree = None;
        let (mut evlr_start, mut num_evlrs) = (0u64, 0u32);
        let mut by_return: Vec<u64> = (0..5).map(|i| u32_at(bytes, 111 + 4 * i) as u64).collect();
        if version.1 >= 4 {
            evlr_start = u64_at(bytes, 235);
            num_evlrs = u32_at(bytes, 243);
            let c64 = u64_at(bytes, 247);
            count = c64;
            if legacy != 0 && legacy != c64 {
                disagree = Some((legacy, c64));
            }
            by_return = (0..15).map(|i| u64_at(bytes, 255 + 8 * i)).collect();
        }
        let global_encoding = u16_at(bytes, 6);
        // Start of the waveform data packet record (LAS 1.3+; 0 when there is none).
        let waveform_at = if version.1 >= 3 {
            u64_at(bytes, 227)
        } else {
            0
        };
        let f3 = |o: usize| {
            [
                f64_at(bytes, o),
                f64_at(bytes, o + 8),
                f64_at(bytes, o + 16),
            ]
        };
        let scale = f3(131);
        let offset = f3(155);
        let bounds = (
            [f64_at(bytes, 187), f64_at(bytes, 203), f64_at(bytes, 219)],
            [f64_at(bytes, 179), f64_at(bytes, 195), f64_at(bytes, 211)],
        );
        // Coordinates X·scale + offset must stay where squared distances are finite.
        if (0..3).any(|a| scale[a].abs() * 2147483648.0 + offset[a].abs() > 1e150) {
            return Err(bad(format!(
                "scale {scale:?} and offset {offset:?} give coordinates beyond 1e150"
            )));
        }
        if scale.iter().any(|s| !s.is_finite() || *s == 0.0)
            || offset.iter().any(|o| !o.is_finite())
        {
            return Err(bad(format!("invalid scale {scale:?} or offset {offset:?}")));
        }
        if (offset_to_points as usize) < header_size {
            return Err(bad(format!(
                "offset to point data {offset_to_points} lies inside the header ({header_size} bytes)"
            )));
        }
        if offset_to_points as u64 > file_len {
            return Err(bad(format!(
                "offset to point data {offset_to_points} lies beyond the end of the file ({file_len} bytes)"
            )));
        }
        // VLRs between the header and the point data.
        let mut vlrs = Vec::new();
        let mut at = header_size;
        for v in 0..num_vlrs {
            if at + 54 > offset_to_points as usize {
                return Err(bad(format!(
                    "VLR {v} of {num_vlrs} at byte {at} runs past the start of point data ({offset_to_points})"
                )));
            }
            let len = u16_at(bytes, at + 20) as usize;
            if at + 54 + len > offset_to_points as usize {
                return Err(bad(format!(
                    "VLR {v} at byte {at} ({len} bytes) runs past the start of point data ({offset_to_points})"
                )));
            }
            vlrs.push(Vlr::parse(bytes[at..at + 54 + len].to_vec(), false));
            at += 54 + len;
        }
        let vlrs_end = at;
        let mut warnings = Vec::new();
        let name = path.display();
        // The EVLRs (LAS 1.4), listed with their offsets.
        let mut evlrs = Vec::new();
        let mut evlr_at = Vec::new();
        if num_evlrs > 0 && evlr_start > 0 {
            let mut at = evlr_start;
            for v in 0..num_evlrs {
                if at.checked_add(60).is_none_or(|e| e > file_len) {
                    return Err(bad(format!(
                        "EVLR {v} of {num_evlrs} at byte {at} lies beyond the end of the file ({file_len})"
                    )));
                }
                let len = u64_at(bytes, at as usize + 20);
                let end = at.checked_add(60).and_then(|a| a.checked_add(len));
                match end {
                    Some(e) if e <= file_len => {
                        evlrs.push(Vlr::parse(bytes[at as usize..e as usize].to_vec(), true));
                        evlr_at.push(at);
                        at = e;
                    }
                    _ => {
                        return Err(bad(format!(
                            "EVLR {v} at byte {at} ({len} bytes) runs past the end of the file ({file_len})"
                        )));
                    }
                }
            }
        }
        // Waveform packets inside the file (global encoding bit 1): LAS 1.4 has them as
        // an EVLR; LAS 1.3 as one record (with an EVLR header) after the points, read
        // here as an EVLR so that every output copies it after its points.
        let internal_waveforms = global_encoding & 2 != 0;
        let mut waveform_evlr = None;
        let mut waveform_end = file_len;
        if waveform_at != 0 {
            if let Some(i) = evlr_at.iter().position(|&a| a == waveform_at) {
                waveform_evlr = Some(i);
            } else if version.1 == 3
                && waveform_at
                    >= offset_to_points as u64
                        + if compressed {
                            0
                        } else {
                            count.saturating_mul(record_len as u64)
                        }
                && waveform_at.checked_add(60).is_some_and(|e| e <= file_len)
                && (60 + u64_at(bytes, waveform_at as usize + 20))
                    .checked_add(waveform_at)
                    .is_some_and(|e| e <= file_len)
            {
                let end = waveform_at + 60 + u64_at(bytes, waveform_at as usize + 20);
                evlrs.push(Vlr::parse(
                    bytes[waveform_at as usize..end as usize].to_vec(),
                    true,
                ));
                waveform_evlr = Some(evlrs.len() - 1);
                waveform_end = waveform_at;
            } else if internal_waveforms {
                return Err(bad(format!(
                    "internal waveform data at byte {waveform_at} cannot be kept: it is not a complete {} in the file ({file_len} bytes)",
                    if version.1 == 3 {
                        "waveform data packet record after the points"
                    } else {
                        "EVLR"
                    }
                )));
            } else {
                warnings.push(format!(
                    "{name}: the header's start of waveform data ({waveform_at}) points at no waveform record and the internal-waveform bit is not set: ignored (0 in the outputs)"
                ));
            }
        }
        // Uncompressed point data must fit.
        let data_end = if evlr_start > 0 {
            evlr_start.min(file_len)
        } else {
            file_len
        }
        .min(waveform_end);
        if !compressed {
            let have = data_end.saturating_sub(offset_to_points as u64);
            let records = have / record_len as u64;
            if let Some((legacy, c64)) = disagree {
                count = choose_count(
                    path,
                    legacy,
                    c64,
                    |n| n <= records,
                    |n| n == records,
                    &format!("the point data holds {records} records of {record_len} bytes"),
                    &mut warnings,
                )?;
            }
            let need = count.saturating_mul(record_len as u64);
            if need > have {
                return Err(bad(format!(
                    "header says {count} points of {record_len} bytes ({need} bytes) but the file holds {have} bytes of point data ({records} complete records): truncated or wrong header"
                )));
            }
            if records > count {
                warnings.push(format!(
                    "{name}: the point data holds {records} complete records but the header counts {count}: the last {} are not read",
                    records - count
                ));
            }
        } else {
            let Some(v) = vlrs.iter().find(|v| v.is_laszip()) else {
                return Err(bad(
                    "compressed point format but no laszip VLR: not a valid LAZ file".into(),
                ));
            };
            let check = |n: u64| {
                validate_laz(
                    path,
                    bytes,
                    n,
                    record_len as usize,
                    offset_to_points as u64,
                    v,
                )
            };
            if let Some((legacy, c64)) = disagree {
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
                    &mut warnings,
                )?;
            }
            check(count)?;
        }
        let mut notes = Vec::new();
        if vlrs.iter().chain(&evlrs).any(Vlr::is_copc) {
            notes.push(format!(
                "{name} is COPC: its LAS/LAZ outputs drop the COPC info VLR and hierarchy EVLR (the records move, so the index would point at the wrong bytes) and are plain LAS/LAZ 1.4; -o OUT.copc.laz writes a new COPC file"
            ));
        }
        Ok(LasInput {
            path: path.to_path_buf(),
            header: Header {
                raw,
                version,
                offset_to_points,
                format: Format(format),
                compressed,
                record_len,
                count,
                scale,
                offset,
                bounds,
                evlr_start,
                num_evlrs,
                by_return,
                pre_points: bytes[vlrs_end..offset_to_points as usize].to_vec(),
                waveform_evlr,
            },
            vlrs,
            evlrs,
            file_len,
            warnings,
            notes,
            map,
        })
    }

    /// The point records as they lie in the memory-mapped file (uncompressed LAS), for
    /// readers that pass over them more than once; `None` for LAZ.
    pub fn mapped_records(&self) -> Option<&[u8]> {
        let h = &self.header;
        if h.compressed {
            return None;
        }
        let bytes = self.map.as_deref().unwrap_or(&[]);
        let start = h.offset_to_points as usize;
        Some(&bytes[start..start + h.count as usize * h.record_len as usize])
    }

    /// Streams the point records in order, in blocks of at most [`BLOCK_RECORDS`]:
    /// `f(first_record_number, records)` with `records.len()` a multiple of record_len.
    pub fn for_each_block(&self, mut f: impl FnMut(u64, &[u8]) -> Result<()>) -> Result<()> {
        let h = &self.header;
        let rl = h.record_len as usize;
        if h.count == 0 {
            return Ok(());
        }
        if let Some(data) = self.mapped_records() {
            for (b, block) in data.chunks(BLOCK_RECORDS * rl).enumerate() {
                f((b * BLOCK_RECORDS) as u64, block)?;
            }
            return Ok(());
        }
        let vlr = self
            .vlrs
            .iter()
            .find(|v| v.is_laszip())
            .expect("checked in open");
        // The VLR, its item sizes and the chunk table were validated in `open`.
        let laz_vlr = laz::LazVlr::read_from(vlr.payload())
            .map_err(|e| Error::bad(&self.path, format!("invalid laszip VLR: {e}")))?;
        let file = File::open(&self.path).map_err(|e| Error::io(&self.path, e))?;
        let mut src = BufReader::new(file);
        src.seek(SeekFrom::Start(h.offset_to_points as u64))
            .map_err(|e| Error::io(&self.path, e))?;
        let path = self.path.clone();
        let laz_err = move |first: u64, e: String| {
            Error::bad(&path, format!("corrupt LAZ data near record {first}: {e}"))
        };
        let mut dec = guard(|| laz::ParLasZipDecompressor::new(src, laz_vlr))
            .and_then(|r| r.map_err(|e| e.to_string()))
            .map_err(|e| laz_err(0, e))?;
        let mut buf = vec![0u8; BLOCK_RECORDS.min(h.count as usize) * rl];
        let mut first = 0u64;
        while first < h.count {
            let n = (h.count - first).min(BLOCK_RECORDS as u64) as usize;
            let out = &mut buf[..n * rl];
            guard(|| dec.decompress_many(out))
                .and_then(|r| r.map_err(|e| e.to_string()))
                .map_err(|e| laz_err(first, e))?;
            f(first, out)?;
            first += n as u64;
        }
        Ok(())
    }
}

/// Refuses an output path that exists but is not a regular file (a device such as
/// /dev/full, a folder): renaming over it would replace the device node.
pub fn check_output(path: &Path) -> Result<()> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if !m.is_file() => Err(Error::Config(format!(
            "{}: exists and is not a regular file; refusing to replace it",
            path.display()
        ))),
        _ => Ok(()),
    }
}

/// Refuses folders, FIFOs and devices before opening them (opening a FIFO blocks).
pub fn check_regular(path: &Path) -> Result<()> {
    let m = std::fs::metadata(path).map_err(|e| Error::bad(path, format!("cannot open: {e}")))?;
    if m.is_dir() {
        return Err(Error::bad(path, "is a folder, not a point cloud file"));
    }
    if !m.is_file() {
        return Err(Error::bad(path, "is not a regular file (pipe or device)"));
    }
    Ok(())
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
    // The compressor first: point-wise LASzip (before 2.0) has no chunk table, so
    // nothing after this could be read as one.
    let compressor = vlr.payload().get(0..2).map(|b| u16_at(b, 0));
    if compressor == Some(1) {
        return Err(bad(
            "point-wise LASzip (compressor 1) is not supported; re-compress with laszip or pdal translate".into(),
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
        return Err(bad(format!(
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
        return Err(bad(format!(
            "LAZ chunks claim {bytes_total} bytes but the file has {file_len}: truncated or corrupt"
        )));
    }
    if points_total < h_count {
        return Err(bad(format!(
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

/// Runs third-party decoding code, turning a panic on corrupt data into an error.
fn guard<T>(f: impl FnOnce() -> T) -> std::result::Result<T, String> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|p| {
        p.downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "decoder panicked".into())
    })
}

/// Where records go: straight to the file, or through the LAZ compressor.
enum Sink {
    Plain(BufWriter<File>),
    Laz {
        comp: Box<laz::ParLasZipCompressor<BufWriter<File>>>,
        pending: Vec<u8>,
    },
}

/// Records buffered before handing them to the LAZ compressor (whole laszip chunks
/// compress in parallel).
const LAZ_BUFFER_RECORDS: usize = 200_000;

/// Writes a LAS or LAZ file: header copied from a template and patched at the end, VLRs
/// copied (the input's laszip VLR dropped, a new one added for LAZ), records appended
/// as given, EVLRs copied after them. The file is written under a temporary name in
/// the target folder ([`Staged`]); [`finish`] returns it for the run's commit step, and
/// dropping an unfinished writer removes it. Errors name the output the user asked for.
///
/// [`finish`]: LasWriter::finish
pub struct LasWriter {
    path: PathBuf,
    staged: Option<Staged>,
    out: Option<Sink>,
    laz: bool,
    header: Header,
    evlrs: Vec<Vlr>,
    /// Index in `evlrs` of the waveform data packet record.
    waveform_evlr: Option<usize>,
    offset_to_points: u32,
    num_vlrs: u32,
    stats: RecordStats,
}

/// What a header says of the records written: their number, their numbers by return,
/// and their coordinate bounds. Kept by both writers (LAS/LAZ and COPC).
#[derive(Debug, Clone)]
pub(crate) struct RecordStats {
    /// Records written.
    pub count: u64,
    /// Records by return number 1–15.
    pub by_return: [u64; 15],
    min: [i32; 3],
    max: [i32; 3],
}

impl RecordStats {
    /// No record yet.
    pub fn new() -> RecordStats {
        RecordStats {
            count: 0,
            by_return: [0; 15],
            min: [i32::MAX; 3],
            max: [i32::MIN; 3],
        }
    }

    /// Counts one record of format `f`.
    #[inline]
    pub fn add(&mut self, f: Format, rec: &[u8]) {
        let xyz = f.xyz(rec);
        for a in 0..3 {
            self.min[a] = self.min[a].min(xyz[a]);
            self.max[a] = self.max[a].max(xyz[a]);
        }
        let rn = f.return_number(rec) as usize;
        if (1..=15).contains(&rn) {
            self.by_return[rn - 1] += 1;
        }
        self.count += 1;
    }

    /// The bounds (min, max) of the scaled coordinates; zeros without a record.
    pub fn bounds(&self, scale: [f64; 3], offset: [f64; 3]) -> ([f64; 3], [f64; 3]) {
        if self.count == 0 {
            return ([0.0; 3], [0.0; 3]);
        }
        // A negative scale turns the raw extremes round.
        let g = |a: usize, v: i32| v as f64 * scale[a] + offset[a];
        let (a, b) = (
            [0, 1, 2].map(|a| g(a, self.min[a])),
            [0, 1, 2].map(|a| g(a, self.max[a])),
        );
        (
            [0, 1, 2].map(|i| a[i].min(b[i])),
            [0, 1, 2].map(|i| a[i].max(b[i])),
        )
    }
}

/// Builds a VLR from its parts (user id, record id, description, payload).
pub fn make_vlr(user: &str, record_id: u16, description: &str, payload: &[u8]) -> Vlr {
    let mut raw = vec![0u8; 54];
    raw[2..2 + user.len().min(16)].copy_from_slice(&user.as_bytes()[..user.len().min(16)]);
    raw[18..20].copy_from_slice(&record_id.to_le_bytes());
    raw[20..22].copy_from_slice(&(payload.len() as u16).to_le_bytes());
    raw[22..22 + description.len().min(32)]
        .copy_from_slice(&description.as_bytes()[..description.len().min(32)]);
    raw.extend_from_slice(payload);
    Vlr::parse(raw, false)
}

/// One extra-bytes descriptor (LAS 1.4 R15 §2.7, 192 bytes).
pub fn extra_bytes_descriptor(
    data_type: u8,
    options: u8,
    name: &str,
    description: &str,
) -> [u8; 192] {
    let mut d = [0u8; 192];
    d[2] = data_type;
    d[3] = options;
    d[4..4 + name.len().min(32)].copy_from_slice(&name.as_bytes()[..name.len().min(32)]);
    d[160..160 + description.len().min(32)]
        .copy_from_slice(&description.as_bytes()[..description.len().min(32)]);
    d
}

/// The VLRs of `input` with `new` extra-bytes descriptors appended: to the existing
/// extra-bytes VLR if there is one, else in a new one (describing any undocumented
/// extra bytes first, so the new fields land at the right offsets).
pub fn vlrs_with_extra_bytes(input: &LasInput, new: &[[u8; 192]]) -> Vec<Vlr> {
    let mut vlrs: Vec<Vlr> = input
        .vlrs
        .iter()
        .filter(|v| !v.is_laszip())
        .cloned()
        .collect();
    let is_eb = |v: &Vlr| v.user_id == "LASF_Spec" && v.record_id == 4;
    // Some files split their descriptors over several extra-bytes VLRs: merge them, in
    // order, into one at the position of the first.
    let mut payload = Vec::new();
    let first = vlrs.iter().position(is_eb);
    for v in vlrs.iter().filter(|v| is_eb(v)) {
        payload.extend_from_slice(v.payload());
    }
    if first.is_none() && input.header.extra_bytes() > 0 {
        let mut left = input.header.extra_bytes();
        while left > 0 {
            let n = left.min(255) as u8;
            payload.extend_from_slice(&extra_bytes_descriptor(0, n, "undocumented", ""));
            left -= n as u16;
        }
    }
    for d in new {
        payload.extend_from_slice(d);
    }
    let merged = make_vlr("LASF_Spec", 4, "Extra Bytes Record", &payload);
    let at = first.unwrap_or(vlrs.len());
    vlrs.retain(|v| !is_eb(v));
    vlrs.insert(at.min(vlrs.len()), merged);
    vlrs
}

impl LasWriter {
    /// Starts writing `path` (LAS, or LAZ when `compress`) with the header and VLRs of `input`.
    pub fn create(
        path: &Path,
        input: &LasInput,
        compress: bool,
        temps: &Temps,
    ) -> Result<LasWriter> {
        LasWriter::with_header(
            path,
            &input.header,
            &input.vlrs,
            &input.evlrs,
            compress,
            temps,
        )
    }

    /// Starts writing `path` with a given header template, VLRs and EVLRs.
    pub fn with_header(
        path: &Path,
        h: &Header,
        vlrs: &[Vlr],
        evlrs: &[Vlr],
        compress: bool,
        temps: &Temps,
    ) -> Result<LasWriter> {
        check_output(path)?;
        // The records are rewritten (and moved), so a COPC index would be wrong.
        let mut vlrs: Vec<Vlr> = vlrs
            .iter()
            .filter(|v| !v.is_laszip() && !v.is_copc())
            .cloned()
            .collect();
        let mut waveform_evlr = None;
        let mut kept_evlrs = Vec::with_capacity(evlrs.len());
        for (i, e) in evlrs.iter().enumerate() {
            if e.is_copc() {
                continue;
            }
            if h.waveform_evlr == Some(i) {
                waveform_evlr = Some(kept_evlrs.len());
            }
            kept_evlrs.push(e.clone());
        }
        let laz_vlr = if compress {
            let items =
                laz::LazItemRecordBuilder::default_for_point_format_id(h.format.0, h.extra_bytes())
                    .map_err(|e| Error::Config(format!("{}: LAZ output: {e}", path.display())))?;
            let lv = laz::LazVlr::from_laz_items(items);
            let mut payload = Vec::new();
            lv.write_to(&mut payload).map_err(|e| Error::io(path, e))?;
            vlrs.push(make_vlr(
                "laszip encoded",
                LASZIP_RECORD,
                "http://laszip.org",
                &payload,
            ));
            Some(lv)
        } else {
            None
        };
        let (staged, file) = Staged::create(path, temps)?;
        let mut out = BufWriter::with_capacity(1 << 20, file);
        let vlr_bytes: usize = vlrs.iter().map(|v| v.raw.len()).sum();
        // Bytes between the last VLR and the points (user data, LAS 1.0's 0xCCDD start
        // signature) follow the output's last VLR, as las2las keeps them. None are
        // invented: a LAS 1.0 file without the signature stays without it.
        let pre: &[u8] = &h.pre_points;
        let offset_to_points = u32::try_from(h.raw.len() + vlr_bytes + pre.len())
            .map_err(|_| Error::Config(format!("{}: VLRs beyond 4 GiB", path.display())))?;
        let w = |e| Error::io(path, e);
        out.write_all(&h.raw).map_err(w)?;
        for v in &vlrs {
            out.write_all(&v.raw).map_err(w)?;
        }
        out.write_all(pre).map_err(w)?;
        let sink = match laz_vlr {
            None => Sink::Plain(out),
            Some(lv) => Sink::Laz {
                comp: Box::new(
                    laz::ParLasZipCompressor::new(out, lv)
                        .map_err(|e| Error::Internal(format!("LAZ: {e}")))?,
                ),
                pending: Vec::with_capacity(LAZ_BUFFER_RECORDS * h.record_len as usize),
            },
        };
        Ok(LasWriter {
            path: path.to_path_buf(),
            staged: Some(staged),
            laz: matches!(sink, Sink::Laz { .. }),
            out: Some(sink),
            header: h.clone(),
            evlrs: kept_evlrs,
            waveform_evlr,
            offset_to_points,
            num_vlrs: vlrs.len() as u32,
            stats: RecordStats::new(),
        })
    }

    /// Appends one raw record (already in the output point format).
    #[inline]
    pub fn write(&mut self, rec: &[u8]) -> Result<()> {
        self.stats.add(self.header.format, rec);
        let tmp = &self.path;
        match self.out.as_mut().expect("writer used after finish") {
            Sink::Plain(o) => o.write_all(rec).map_err(|e| Error::io(tmp, e)),
            Sink::Laz { comp, pending } => {
                pending.extend_from_slice(rec);
                if pending.len() >= LAZ_BUFFER_RECORDS * rec.len() {
                    comp.compress_many(pending).map_err(|e| Error::io(tmp, e))?;
                    pending.clear();
                }
                Ok(())
            }
        }
    }

    /// Points written so far.
    pub fn count(&self) -> u64 {
        self.stats.count
    }

    /// Writes the EVLRs, patches the header and syncs; returns the staged file for the
    /// run's commit step. On failure the temporary file is removed.
    pub fn finish(mut self) -> Result<Staged> {
        self.finish_inner()?;
        Ok(self.staged.take().expect("finish once"))
    }

    fn finish_inner(&mut self) -> Result<()> {
        let tmp = self.path.clone();
        let w = |e| Error::io(&tmp, e);
        let mut out = match self.out.take().expect("finish twice") {
            Sink::Plain(o) => o,
            Sink::Laz { mut comp, pending } => {
                if !pending.is_empty() {
                    comp.compress_many(&pending).map_err(w)?;
                }
                comp.done()
                    .map_err(|e| Error::io(&tmp, std::io::Error::other(e.to_string())))?;
                comp.into_inner()
            }
        };
        let points_end = out.stream_position().map_err(w)?;
        let mut waveform_at = 0u64;
        let mut at = points_end;
        for (i, e) in self.evlrs.iter().enumerate() {
            if self.waveform_evlr == Some(i) {
                waveform_at = at;
            }
            out.write_all(&e.raw).map_err(w)?;
            at += e.raw.len() as u64;
        }
        let mut file = out
            .into_inner()
            .map_err(|e| Error::io(&tmp, e.into_error()))?;
        let compressed = self.is_laz();
        let hdr = self.patched_header(points_end, waveform_at, compressed);
        file.seek(SeekFrom::Start(0)).map_err(w)?;
        file.write_all(&hdr).map_err(w)?;
        file.sync_all().map_err(w)?;
        Ok(())
    }

    fn is_laz(&self) -> bool {
        self.laz
    }

    fn patched_header(&self, points_end: u64, waveform_at: u64, compressed: bool) -> Vec<u8> {
        let h = &self.header;
        let mut r = h.raw.clone();
        let put16 =
            |r: &mut Vec<u8>, o: usize, v: u16| r[o..o + 2].copy_from_slice(&v.to_le_bytes());
        let put32 =
            |r: &mut Vec<u8>, o: usize, v: u32| r[o..o + 4].copy_from_slice(&v.to_le_bytes());
        let put64 =
            |r: &mut Vec<u8>, o: usize, v: u64| r[o..o + 8].copy_from_slice(&v.to_le_bytes());
        let putf =
            |r: &mut Vec<u8>, o: usize, v: f64| r[o..o + 8].copy_from_slice(&v.to_le_bytes());
        put32(&mut r, 96, self.offset_to_points);
        put32(&mut r, 100, self.num_vlrs);
        r[104] = h.format.0 | if compressed { 0x80 } else { 0 };
        put16(&mut r, 105, h.record_len);
        let st = &self.stats;
        let legacy_ok = st.count <= u32::MAX as u64 && (h.version.1 < 4 || !h.format.extended());
        let legacy = |v: u64| if legacy_ok { v as u32 } else { 0 };
        put32(&mut r, 107, legacy(st.count));
        for i in 0..5 {
            put32(&mut r, 111 + 4 * i, legacy(st.by_return[i]));
        }
        let (min, max) = st.bounds(h.scale, h.offset);
        for a in 0..3 {
            putf(&mut r, 179 + 16 * a, max[a]);
            putf(&mut r, 187 + 16 * a, min[a]);
        }
        if h.version.1 >= 3 && r.len() >= 235 {
            // Where the waveform packets are now (0: none in the file).
            put64(&mut r, 227, waveform_at);
        }
        if h.version.1 >= 4 {
            put64(
                &mut r,
                235,
                if self.evlrs.is_empty() { 0 } else { points_end },
            );
            put32(&mut r, 243, self.evlrs.len() as u32);
            put64(&mut r, 247, st.count);
            for i in 0..15 {
                put64(&mut r, 255 + 8 * i, st.by_return[i]);
            }
        }
        r
    }
}

/// A fresh LAS 1.2 header (no VLRs) for generated clouds: point format `format`
/// (0–5), the given scale and offset; counts and bounds are patched by the writer.
pub fn new_header(format: u8, scale: [f64; 3], offset: [f64; 3]) -> Header {
    let mut r = vec![0u8; 227];
    r[0..4].copy_from_slice(b"LASF");
    r[24] = 1;
    r[25] = 2;
    let sys = b"pointsieve synth";
    r[26..26 + sys.len()].copy_from_slice(sys);
    let sw = format!("pointsieve {}", env!("CARGO_PKG_VERSION"));
    r[58..58 + sw.len().min(31)].copy_from_slice(&sw.as_bytes()[..sw.len().min(31)]);
    r[94..96].copy_from_slice(&227u16.to_le_bytes());
    r[96..100].copy_from_slice(&227u32.to_le_bytes());
    r[104] = format;
    let rl = FORMAT_SIZES[format as usize];
    r[105..107].copy_from_slice(&rl.to_le_bytes());
    for a in 0..3 {
        r[131 + 8 * a..139 + 8 * a].copy_from_slice(&scale[a].to_le_bytes());
        r[155 + 8 * a..163 + 8 * a].copy_from_slice(&offset[a].to_le_bytes());
    }
    Header {
        raw: r,
        version: (1, 2),
        offset_to_points: 227,
        format: Format(format),
        compressed: false,
        record_len: rl,
        count: 0,
        scale,
        offset,
        bounds: ([0.0; 3], [0.0; 3]),
        evlr_start: 0,
        num_evlrs: 0,
        by_return: vec![0; 5],
        pre_points: Vec::new(),
        waveform_evlr: None,
    }
}
