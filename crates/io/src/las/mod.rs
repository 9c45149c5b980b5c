//! LAS and LAZ: the header, VLRs and EVLRs as raw bytes under a small typed layer,
//! records streamed in blocks, and a writer that copies records byte for byte and
//! patches only the header fields that must change (counts, bounds, offsets).
//!
//! LAS is read through a memory map; LAZ through the laz crate's parallel chunk
//! decompressor into a bounded block buffer. Nothing here holds a whole cloud.

mod open;
pub mod raw;
mod write;

pub(crate) use write::RecordStats;
pub use write::{LasWriter, new_header};

use memmap2::Mmap;
use pointsieve_core::{Error, Fault, Result};
use raw::u16_at;
use std::fs::File;
use std::io::{BufReader, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Minimum record length of each point format 0–10.
pub const FORMAT_SIZES: [u16; 11] = [20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67];

/// Records per streamed block (bounded buffer for LAZ; slice length for LAS).
pub const BLOCK_RECORDS: usize = 50_000;

const LASZIP_USER: &[u8] = b"laszip encoded";
const LASZIP_RECORD: u16 = 22204;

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
    /// Reads a VLR (or, when `extended`, an EVLR) from its whole bytes.
    pub(crate) fn parse(raw: Vec<u8>, extended: bool) -> Vlr {
        let text = |b: &[u8]| {
            String::from_utf8_lossy(b)
                .trim_end_matches('\0')
                .trim()
                .to_string()
        };
        let (desc_at, payload_at) = if extended {
            (raw::EVLR_DESCRIPTION, raw::EVLR_HEADER)
        } else {
            (raw::VLR_DESCRIPTION, raw::VLR_HEADER)
        };
        let user = raw::VLR_USER_ID..raw::VLR_USER_ID + 16;
        Vlr {
            user_id: text(&raw[user]),
            record_id: u16_at(&raw, raw::VLR_RECORD_ID),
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
        self.raw[raw::VLR_USER_ID..raw::VLR_USER_ID + 16].starts_with(LASZIP_USER)
            && self.record_id == LASZIP_RECORD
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
    let unreadable = |m: String| Error::bad_as(path, Fault::Unreadable, m);
    let m = std::fs::metadata(path).map_err(|e| unreadable(format!("cannot open: {e}")))?;
    if m.is_dir() {
        return Err(unreadable("is a folder, not a point cloud file".into()));
    }
    if !m.is_file() {
        return Err(unreadable("is not a regular file (pipe or device)".into()));
    }
    Ok(())
}

/// Builds a VLR from its parts (user id, record id, description, payload).
pub fn make_vlr(user: &str, record_id: u16, description: &str, payload: &[u8]) -> Vlr {
    let mut b = vec![0u8; raw::VLR_HEADER];
    raw::put_text(&mut b, raw::VLR_USER_ID, 16, user);
    raw::put(&mut b, raw::VLR_RECORD_ID, &record_id.to_le_bytes());
    raw::put(
        &mut b,
        raw::VLR_LENGTH,
        &(payload.len() as u16).to_le_bytes(),
    );
    raw::put_text(&mut b, raw::VLR_DESCRIPTION, 32, description);
    b.extend_from_slice(payload);
    Vlr::parse(b, false)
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

/// Runs third-party decoding code, turning a panic on corrupt data into an error.
fn guard<T>(f: impl FnOnce() -> T) -> std::result::Result<T, String> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|p| {
        p.downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "decoder panicked".into())
    })
}
