//! COPC output (Cloud Optimized Point Cloud, copc.io 1.0): a LAS 1.4 LAZ file in point
//! format 6, 7 or 8 whose points are grouped by octree node, one variable-size LAZ chunk
//! per node, with the COPC info VLR first and the node hierarchy in an EVLR.
//!
//! Written here rather than with the copc-rs crate (0.5.0): its writer flushes the open
//! nodes from a `HashMap` in the process's random order and places points with
//! `fastrand`, so two runs gave different bytes even with a seeded generator; it also
//! panics in `Drop` when a file gets no points.
//!
//! The octree is deterministic: points are sorted by their Morton code (21 levels, ties
//! by their place in the output), and a node with more than [`LEAF_POINTS`] points keeps
//! about [`NODE_SAMPLE`] of them, those whose hash of their place falls below a threshold
//! (a uniform sample for the level of detail), and hands the rest to its children.
//!
//! Memory: the octree needs every point before the first node can be written, so the
//! records go to a temporary file beside the output (mapped when the tree is built) and
//! the heap holds 16 bytes a point (Morton code and place) from
//! [`CopcWriter::finish`] until the file is written.

use crate::las::raw::{self, at};
use crate::las::{FORMAT_SIZES, Format, Header, RecordStats, Vlr, check_output, make_vlr};
use crate::mmap::map_file;
use crate::staged::{Staged, Temps};
use pointsieve_core::run::Cancel;
use pointsieve_core::{Error, Result};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Points an octree node keeps, on average, when it has to split (the level-of-detail
/// sample).
pub const NODE_SAMPLE: usize = 16_384;
/// Largest node that is not split.
pub const LEAF_POINTS: usize = 65_536;
/// Octree levels below the root (Morton codes of 3 × 21 bits).
const MAX_DEPTH: u32 = 21;

/// The COPC point format for LAS point format `f` (0–10): 0, 1, 4 → 6; 2, 3, 5 → 7;
/// 6–8 kept; 9 → 6 and 10 → 8 (waveform packets dropped).
pub fn copc_format(f: u8) -> u8 {
    match f {
        0 | 1 | 4 | 6 | 9 => 6,
        2 | 3 | 5 | 7 => 7,
        _ => 8,
    }
}

/// Converts records of one LAS point format (with its extra bytes) to the COPC format.
#[derive(Debug, Clone, Copy)]
pub struct Convert {
    from: Format,
    to: Format,
    extra: usize,
}

impl Convert {
    /// Conversion of records of format `from`, `record_len` bytes each.
    pub fn new(from: Format, record_len: u16) -> Convert {
        let extra = record_len as usize - FORMAT_SIZES[from.0 as usize] as usize;
        Convert {
            from,
            to: Format(copc_format(from.0)),
            extra,
        }
    }
    /// The output point format.
    pub fn to(&self) -> Format {
        self.to
    }
    /// Bytes of an output record (its format's fields plus the input's extra bytes).
    pub fn out_len(&self) -> usize {
        FORMAT_SIZES[self.to.0 as usize] as usize + self.extra
    }
    /// Where an input record's extra byte at offset `at` lands in the output record.
    pub fn extra_at(&self, at: usize) -> usize {
        at - FORMAT_SIZES[self.from.0 as usize] as usize + FORMAT_SIZES[self.to.0 as usize] as usize
    }
    /// Writes the converted `rec` into `out` (`out_len` bytes). Formats 0–5: return
    /// numbers, flags and class move to the LAS 1.4 layout, the scan angle rank (whole
    /// degrees) becomes a scan angle in 0.006° steps, GPS time is 0 where the input has
    /// none; waveform packets (4, 5, 9, 10) are dropped; extra bytes follow the fields.
    pub fn apply(&self, rec: &[u8], out: &mut [u8]) {
        let (fi, fo) = (self.from.0, self.to.0);
        let base_in = FORMAT_SIZES[fi as usize] as usize;
        let base_out = FORMAT_SIZES[fo as usize] as usize;
        if self.from.extended() {
            // 6–8 share their first 30 bytes; 7 and 8 keep colour (and NIR) after them.
            let keep = match (fi, fo) {
                (6, 6) | (9, 6) => 30,
                (7, 7) => 36,
                _ => 38,
            };
            out[..keep].copy_from_slice(&rec[..keep]);
        } else {
            out[..base_out].fill(0);
            out[0..14].copy_from_slice(&rec[0..14]);
            let (b14, b15) = (rec[14], rec[15]);
            // Return number (3 → 4 bits) and number of returns (3 → 4 bits).
            out[14] = (b14 & 0x07) | ((b14 >> 3) & 0x07) << 4;
            // Synthetic, key-point, withheld → flag bits 0–2; scan direction, edge of
            // flight line keep bits 6 and 7; overlap and scanner channel 0.
            out[15] = ((b15 >> 5) & 0x07) | (b14 & 0xC0);
            out[16] = b15 & 0x1F;
            out[17] = rec[17];
            let rank = rec[16] as i8 as i32;
            // Whole degrees to 0.006° steps, rounded half away from zero.
            let angle = (rank * 1000 + rank.signum() * 3) / 6;
            out[18..20].copy_from_slice(&(angle as i16).to_le_bytes());
            out[20..22].copy_from_slice(&rec[18..20]);
            if matches!(fi, 1 | 3 | 4 | 5) {
                out[22..30].copy_from_slice(&rec[20..28]);
            }
            let rgb = match fi {
                2 => Some(20),
                3 | 5 => Some(28),
                _ => None,
            };
            if let Some(at) = rgb {
                out[30..36].copy_from_slice(&rec[at..at + 6]);
            }
        }
        out[base_out..base_out + self.extra].copy_from_slice(&rec[base_in..base_in + self.extra]);
    }
}

/// How an input states its coordinate reference system, as COPC sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Crs {
    /// An OGC WKT record (LASF_Projection 2112): kept.
    Wkt,
    /// Only GeoTIFF keys (LASF_Projection 34735): LAS 1.4 point formats 6–10 allow only
    /// WKT, and converting needs a CRS database, so such an input is refused.
    GeoTiffOnly,
    /// None at all: the COPC file has none either.
    None,
}

fn is_projection(v: &Vlr, id: u16) -> bool {
    v.user_id == "LASF_Projection" && v.record_id == id
}

/// The CRS records among an input's VLRs and EVLRs.
pub fn crs_of(vlrs: &[Vlr], evlrs: &[Vlr]) -> Crs {
    let all = || vlrs.iter().chain(evlrs);
    if all().any(|v| is_projection(v, 2112)) {
        Crs::Wkt
    } else if all().any(|v| is_projection(v, 34735)) {
        Crs::GeoTiffOnly
    } else {
        Crs::None
    }
}

/// Records a COPC file does not keep: its own LAZ and COPC records (rebuilt), GeoTIFF
/// keys (LAS 1.4 point formats 6–10 use WKT), waveform packet descriptors and data.
fn dropped(v: &Vlr) -> bool {
    v.user_id == "laszip encoded"
        || v.is_copc()
        || (v.user_id == "LASF_Projection" && (34735..=34737).contains(&v.record_id))
        || (v.user_id == "LASF_Spec" && (100..=354).contains(&v.record_id))
        || (v.user_id == "LASF_Spec" && v.record_id == 65535)
}

/// An EVLR from its parts (60-byte header).
fn make_evlr(user: &str, record_id: u16, description: &str, payload: &[u8]) -> Vlr {
    let mut b = vec![0u8; raw::EVLR_HEADER];
    raw::put_text(&mut b, raw::VLR_USER_ID, 16, user);
    raw::put(&mut b, raw::VLR_RECORD_ID, &record_id.to_le_bytes());
    raw::put(
        &mut b,
        raw::VLR_LENGTH,
        &(payload.len() as u64).to_le_bytes(),
    );
    raw::put_text(&mut b, raw::EVLR_DESCRIPTION, 32, description);
    b.extend_from_slice(payload);
    Vlr::parse(b, true)
}

/// A bijective 64-bit mix (splitmix64's finaliser): distinct places get distinct,
/// uniformly spread sampling priorities, the same in every run.
#[inline]
fn priority(i: u32) -> u64 {
    let mut z = (i as u64).wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Interleaves the bits of three 21-bit cell coordinates (x lowest).
#[inline]
fn morton(c: [u32; 3]) -> u64 {
    let spread = |v: u32| {
        let mut x = v as u64 & 0x1F_FFFF;
        x = (x | x << 32) & 0x1F_0000_0000_FFFF;
        x = (x | x << 16) & 0x1F_0000_FF00_00FF;
        x = (x | x << 8) & 0x100F_00F0_0F00_F00F;
        x = (x | x << 4) & 0x10C3_0C30_C30C_30C3;
        (x | x << 2) & 0x1249_2492_4924_9249
    };
    spread(c[0]) | spread(c[1]) << 1 | spread(c[2]) << 2
}

/// One hierarchy entry: node key (level, x, y, z), chunk offset, bytes, points.
struct Entry {
    key: [i32; 4],
    offset: u64,
    bytes: i32,
    points: i32,
}

/// Writes a COPC file under a temporary name ([`Staged`]). Records are given in the
/// output format (6–8, see [`Convert`]) and held until [`finish`](CopcWriter::finish)
/// builds the octree. Errors name the output the user asked for.
pub struct CopcWriter {
    path: PathBuf,
    staged: Option<Staged>,
    file: Option<File>,
    /// The records as given, in a temporary file (removed when the writer is dropped).
    spill: Option<(Staged, BufWriter<File>)>,
    template: Header,
    format: Format,
    record_len: usize,
    vlrs: Vec<Vlr>,
    evlrs: Vec<Vlr>,
    stats: RecordStats,
}

impl CopcWriter {
    /// Starts writing `path`: header fields (scale, offset, file source id, GUID,
    /// software, dates) from `template`, records of `format` (6–8) and `record_len`
    /// bytes, the kept `vlrs` and `evlrs` (see [`Crs`] for the CRS).
    pub fn create(
        path: &Path,
        template: &Header,
        format: Format,
        record_len: usize,
        vlrs: &[Vlr],
        evlrs: &[Vlr],
        temps: &Temps,
    ) -> Result<CopcWriter> {
        check_output(path)?;
        let (staged, file) = Staged::create(path, temps)?;
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        let (spill, sf) = Staged::create(&path.with_file_name(format!("{name}.points")), temps)?;
        Ok(CopcWriter {
            path: path.to_path_buf(),
            staged: Some(staged),
            file: Some(file),
            spill: Some((spill, BufWriter::with_capacity(1 << 20, sf))),
            template: template.clone(),
            format,
            record_len,
            vlrs: vlrs.iter().filter(|v| !dropped(v)).cloned().collect(),
            evlrs: evlrs.iter().filter(|v| !dropped(v)).cloned().collect(),
            stats: RecordStats::new(),
        })
    }

    /// Appends one record (already in the output format).
    #[inline]
    pub fn write(&mut self, rec: &[u8]) -> Result<()> {
        debug_assert_eq!(rec.len(), self.record_len);
        if self.stats.count >= u32::MAX as u64 {
            return Err(Error::Config(format!(
                "{}: COPC output holds at most {} points",
                self.path.display(),
                u32::MAX
            )));
        }
        self.stats.add(self.format, rec);
        let (_, w) = self.spill.as_mut().expect("writer used after finish");
        w.write_all(rec).map_err(|e| Error::io(&self.path, e))
    }

    /// Points written so far.
    pub fn count(&self) -> u64 {
        self.stats.count
    }

    /// Builds the octree, writes the file and syncs it; returns the staged file for the
    /// run's commit step. Stops at the next node once `cancel` is requested. On failure
    /// the temporary files are removed.
    pub fn finish(mut self, cancel: &Cancel) -> Result<Staged> {
        let file = self.file.take().expect("finish once");
        let path = self.path.clone();
        let w = |e| Error::io(&path, e);
        let (spill, sw) = self.spill.take().expect("finish once");
        let sf = sw.into_inner().map_err(|e| w(e.into_error()))?;
        let map = map_file(spill.tmp(), &sf)?;
        let r = self.write_file(file, map.as_deref().unwrap_or(&[]), cancel);
        cancel.check()?;
        r.map_err(w)?;
        drop(map);
        drop(spill);
        Ok(self.staged.take().expect("finish once"))
    }

    fn write_file(&self, file: File, recs: &[u8], cancel: &Cancel) -> std::io::Result<()> {
        let n = self.stats.count as usize;
        let cube = self.cube();
        let mut keys = self.sorted_keys(recs, &cube);
        let (lv, vlrs) = self.laz_vlrs()?;
        let vlr_bytes: usize = vlrs.iter().map(|v| v.raw.len()).sum();
        let header_size = raw::header_size_for(4);
        let offset_to_points = (header_size + vlr_bytes) as u64;
        if offset_to_points > u32::MAX as u64 {
            return Err(std::io::Error::other("VLRs beyond 4 GiB"));
        }
        let mut out = BufWriter::with_capacity(1 << 20, file);
        out.write_all(&vec![0u8; header_size])?;
        for v in &vlrs {
            out.write_all(&v.raw)?;
        }
        let mut comp =
            laz::LasZipCompressor::new(out, lv.clone()).map_err(std::io::Error::other)?;
        comp.reserve_offset_to_chunk_table()?;
        let (mut entries, table) = self.write_nodes(&mut comp, &mut keys, recs, cancel)?;
        drop(keys);
        // The chunk table (every entry ends a chunk: the compressor's own `done` would
        // add an empty one) and its offset at the start of the point data.
        let mut out = comp.into_inner();
        let table_at = out.stream_position()?;
        table.write_to(&mut out, &lv)?;
        let points_end = out.stream_position()?;
        out.seek(SeekFrom::Start(offset_to_points))?;
        out.write_all(&(table_at as i64).to_le_bytes())?;
        out.seek(SeekFrom::Start(points_end))?;

        // EVLRs: the hierarchy (one page) first, then the input's kept EVLRs.
        if n == 0 {
            entries.push(Entry::empty([0; 4]));
        }
        let page = hierarchy_page(&entries);
        out.write_all(&make_evlr("copc", 1000, "EPT hierarchy", &page).raw)?;
        for e in &self.evlrs {
            out.write_all(&e.raw)?;
        }
        let hierarchy_at = points_end + raw::EVLR_HEADER as u64;
        let info = cube.info(
            hierarchy_at,
            page.len() as u64,
            gps_range(recs, self.record_len),
        );
        let (lo, hi) = self.stats.bounds(self.template.scale, self.template.offset);
        let header = self.header(offset_to_points, vlrs.len() as u32, points_end, lo, hi);
        out.seek(SeekFrom::Start(0))?;
        out.write_all(&header)?;
        // The info VLR's payload follows its header, right after the file's header.
        out.write_all(&vlrs[0].raw[..raw::VLR_HEADER])?;
        out.write_all(&info)?;
        let file = out.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        Ok(())
    }

    /// The octree's cube: from the header's minimum corner, as wide as the largest
    /// extent. The spec places it by the info VLR's centre and half size; some readers
    /// (copc-lib) take the header's minimum and largest extent instead: both agree.
    fn cube(&self) -> Cube {
        let h = &self.template;
        let (lo, hi) = self.stats.bounds(h.scale, h.offset);
        let side = (0..3).fold(0.0f64, |m, a| m.max(hi[a] - lo[a]));
        let side = if side > 0.0 {
            side
        } else {
            h.scale.iter().fold(0.0f64, |m, s| m.max(s.abs()))
        };
        Cube { lo, side }
    }

    /// (Morton code of the point's cell at the deepest level, record number), sorted.
    fn sorted_keys(&self, recs: &[u8], cube: &Cube) -> Vec<(u64, u32)> {
        let (n, rl, h) = (self.stats.count as usize, self.record_len, &self.template);
        let cells = (1u64 << MAX_DEPTH) as f64;
        let mut keys: Vec<(u64, u32)> = (0..n)
            .map(|i| {
                let xyz = self.format.xyz(&recs[i * rl..]);
                let c = [0, 1, 2].map(|a| {
                    let v = xyz[a] as f64 * h.scale[a] + h.offset[a];
                    ((v - cube.lo[a]) / cube.side * cells)
                        .floor()
                        .clamp(0.0, cells - 1.0) as u32
                });
                (morton(c), i as u32)
            })
            .collect();
        keys.sort_unstable();
        keys
    }

    /// The laszip VLR for variable-size chunks, and the file's VLRs: the COPC info VLR
    /// first (its payload patched at the end), the laszip VLR, the input's kept VLRs.
    fn laz_vlrs(&self) -> std::io::Result<(laz::LazVlr, Vec<Vlr>)> {
        let rl = self.record_len;
        let items = laz::LazItemRecordBuilder::default_for_point_format_id(
            self.format.0,
            (rl - FORMAT_SIZES[self.format.0 as usize] as usize) as u16,
        )
        .map_err(std::io::Error::other)?;
        let lv = laz::LazVlrBuilder::new(items)
            .with_variable_chunk_size()
            .build();
        let mut laz_payload = Vec::new();
        lv.write_to(&mut laz_payload)?;
        let mut vlrs = vec![
            make_vlr("copc", 1, "COPC info VLR", &[0u8; 160]),
            make_vlr("laszip encoded", 22204, "http://laszip.org", &laz_payload),
        ];
        vlrs.extend(self.vlrs.iter().cloned());
        Ok((lv, vlrs))
    }

    /// The points, one LAZ chunk per node, in depth-first order, children in Morton
    /// order; returns the hierarchy's entries and the chunk table.
    fn write_nodes<W: Write + Seek + Send + Sync>(
        &self,
        comp: &mut laz::LasZipCompressor<'_, W>,
        keys: &mut [(u64, u32)],
        recs: &[u8],
        cancel: &Cancel,
    ) -> std::io::Result<(Vec<Entry>, laz::laszip::ChunkTable)> {
        let rl = self.record_len;
        let mut entries: Vec<Entry> = Vec::new();
        let mut table = laz::laszip::ChunkTable::default();
        let mut chunk: Vec<u8> = Vec::with_capacity(LEAF_POINTS * rl);
        let mut sample: Vec<(u64, u32)> = Vec::new();
        let mut stack: Vec<(u32, [i32; 3], usize, usize)> = Vec::new();
        if !keys.is_empty() {
            stack.push((0, [0; 3], 0, keys.len()));
        }
        while let Some((d, k, a, b)) = stack.pop() {
            if cancel.is_requested() {
                return Err(std::io::Error::other("interrupted"));
            }
            let rest = take_sample(keys, a, b, d, &mut sample);
            let key = [d as i32, k[0], k[1], k[2]];
            if sample.is_empty() {
                // No point was sampled (vanishingly unlikely): an empty node, listed so
                // that readers walk on to its children.
                entries.push(Entry::empty(key));
            } else {
                chunk.clear();
                for e in &sample {
                    let i = e.1 as usize * rl;
                    chunk.extend_from_slice(&recs[i..i + rl]);
                }
                let start = comp.get_mut().stream_position()?;
                comp.compress_many(&chunk)?;
                comp.finish_current_chunk()?;
                let end = comp.get_mut().stream_position()?;
                table.push(laz::laszip::ChunkTableEntry {
                    point_count: sample.len() as u64,
                    byte_count: end - start,
                });
                entries.push(Entry {
                    key,
                    offset: start,
                    bytes: (end - start) as i32,
                    points: sample.len() as i32,
                });
            }
            push_children(keys, rest, d, k, &mut stack);
        }
        Ok((entries, table))
    }

    /// The LAS 1.4 header (375 bytes).
    fn header(
        &self,
        offset_to_points: u64,
        num_vlrs: u32,
        evlr_start: u64,
        lo: [f64; 3],
        hi: [f64; 3],
    ) -> Vec<u8> {
        let t = &self.template.raw;
        let mut r = vec![0u8; raw::header_size_for(4)];
        raw::put(&mut r, at::SIGNATURE, b"LASF");
        // File source id, then the global encoding: GPS time type and synthetic return
        // numbers kept, waveform bits cleared, the WKT bit set (formats 6–10 need it).
        raw::put(
            &mut r,
            at::FILE_SOURCE_ID,
            &t[at::FILE_SOURCE_ID..at::GLOBAL_ENCODING],
        );
        let ge = raw::u16_at(t, at::GLOBAL_ENCODING) & 0b1001 | 0b1_0000;
        raw::put(&mut r, at::GLOBAL_ENCODING, &ge.to_le_bytes());
        // Project GUID; then system identifier, generating software, creation day and year.
        raw::put(&mut r, at::GUID, &t[at::GUID..at::VERSION_MAJOR]);
        r[at::VERSION_MAJOR] = 1;
        r[at::VERSION_MINOR] = 4;
        raw::put(&mut r, at::SYSTEM_ID, &t[at::SYSTEM_ID..at::HEADER_SIZE]);
        let size = r.len() as u16;
        raw::put(&mut r, at::HEADER_SIZE, &size.to_le_bytes());
        raw::put(
            &mut r,
            at::OFFSET_TO_POINTS,
            &(offset_to_points as u32).to_le_bytes(),
        );
        raw::put(&mut r, at::NUM_VLRS, &num_vlrs.to_le_bytes());
        r[at::FORMAT] = self.format.0 | 0x80;
        raw::put(
            &mut r,
            at::RECORD_LEN,
            &(self.record_len as u16).to_le_bytes(),
        );
        // Legacy point counts stay 0 (LAS 1.4 with formats 6–10).
        let h = &self.template;
        raw::put_xyz(&mut r, at::SCALE, h.scale);
        raw::put_xyz(&mut r, at::OFFSET, h.offset);
        raw::put_bounds(&mut r, lo, hi);
        raw::put(&mut r, at::EVLR_START, &evlr_start.to_le_bytes());
        raw::put(
            &mut r,
            at::NUM_EVLRS,
            &(1 + self.evlrs.len() as u32).to_le_bytes(),
        );
        raw::put(&mut r, at::COUNT, &self.stats.count.to_le_bytes());
        for (i, n) in self.stats.by_return.iter().enumerate() {
            raw::put(&mut r, at::BY_RETURN + 8 * i, &n.to_le_bytes());
        }
        r
    }
}

/// The octree's cube: its minimum corner and side.
struct Cube {
    lo: [f64; 3],
    side: f64,
}

impl Cube {
    /// The COPC info VLR's payload (160 bytes): centre, half size, root spacing, the
    /// hierarchy's place and size, the GPS time range.
    fn info(&self, hierarchy_at: u64, hierarchy_len: u64, gps: (f64, f64)) -> Vec<u8> {
        let half = 0.5 * self.side;
        let center = self.lo.map(|v| v + half);
        let mut info = Vec::with_capacity(160);
        // Spacing at the root: the cube's side over 128 cells (a node's sample of 16384
        // points covers a surface of about 128 × 128 of them).
        let spacing = self.side / 128.0;
        for v in [center[0], center[1], center[2], half, spacing] {
            info.extend_from_slice(&v.to_le_bytes());
        }
        info.extend_from_slice(&hierarchy_at.to_le_bytes());
        info.extend_from_slice(&hierarchy_len.to_le_bytes());
        info.extend_from_slice(&gps.0.to_le_bytes());
        info.extend_from_slice(&gps.1.to_le_bytes());
        info.resize(160, 0);
        info
    }
}

impl Entry {
    /// A node without points.
    fn empty(key: [i32; 4]) -> Entry {
        Entry {
            key,
            offset: 0,
            bytes: 0,
            points: 0,
        }
    }
}

/// A node's own points into `sample`; returns where its children's points are (in
/// Morton order, moved to the front of `a..b`). A leaf keeps every point. Otherwise
/// each point is sampled when its priority is below NODE_SAMPLE / len of the u64 range;
/// the others move forward, keeping their order.
fn take_sample(
    keys: &mut [(u64, u32)],
    a: usize,
    b: usize,
    depth: u32,
    sample: &mut Vec<(u64, u32)>,
) -> std::ops::Range<usize> {
    sample.clear();
    let len = b - a;
    if len <= LEAF_POINTS || depth == MAX_DEPTH {
        sample.extend_from_slice(&keys[a..b]);
        return a..a;
    }
    let t = ((NODE_SAMPLE as f64 / len as f64) * u64::MAX as f64) as u64;
    let mut w = a;
    for i in a..b {
        let e = keys[i];
        if priority(e.1) < t {
            sample.push(e);
        } else {
            keys[w] = e;
            w += 1;
        }
    }
    a..w
}

/// Pushes the children of node (`depth`, `k`) whose points are `rest` (in Morton
/// order: each child's points are one run), last child first so they pop in order.
fn push_children(
    keys: &[(u64, u32)],
    rest: std::ops::Range<usize>,
    depth: u32,
    k: [i32; 3],
    stack: &mut Vec<(u32, [i32; 3], usize, usize)>,
) {
    if rest.is_empty() {
        return;
    }
    let shift = 3 * (MAX_DEPTH - depth - 1);
    let child = |e: &(u64, u32)| ((e.0 >> shift) & 7) as usize;
    let mut runs = Vec::with_capacity(8);
    let (mut s, b) = (rest.start, rest.end);
    while s < b {
        let c = child(&keys[s]);
        let e = s + keys[s..b].partition_point(|x| child(x) <= c);
        runs.push((c, s, e));
        s = e;
    }
    for &(c, s, e) in runs.iter().rev() {
        let key = [
            2 * k[0] + (c & 1) as i32,
            2 * k[1] + ((c >> 1) & 1) as i32,
            2 * k[2] + (c >> 2) as i32,
        ];
        stack.push((depth + 1, key, s, e));
    }
}

/// The hierarchy EVLR's one page: 32 bytes an entry.
fn hierarchy_page(entries: &[Entry]) -> Vec<u8> {
    let mut page = Vec::with_capacity(32 * entries.len());
    for e in entries {
        for v in e.key {
            page.extend_from_slice(&v.to_le_bytes());
        }
        page.extend_from_slice(&e.offset.to_le_bytes());
        page.extend_from_slice(&e.bytes.to_le_bytes());
        page.extend_from_slice(&e.points.to_le_bytes());
    }
    page
}

/// The GPS time range of the records (every COPC format has it at byte 22); zeros
/// without a record.
fn gps_range(recs: &[u8], rl: usize) -> (f64, f64) {
    if recs.is_empty() {
        return (0.0, 0.0);
    }
    let (mut gmin, mut gmax) = (f64::INFINITY, f64::NEG_INFINITY);
    for r in recs.chunks_exact(rl) {
        let t = f64::from_le_bytes(r[22..30].try_into().unwrap());
        gmin = gmin.min(t);
        gmax = gmax.max(t);
    }
    (gmin, gmax)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_interleaves_x_lowest() {
        assert_eq!(morton([1, 0, 0]), 1);
        assert_eq!(morton([0, 1, 0]), 2);
        assert_eq!(morton([0, 0, 1]), 4);
        assert_eq!(morton([2, 0, 0]), 8);
        let top = 1u32 << 20;
        assert_eq!(morton([top, top, top]), 7u64 << 60);
    }

    #[test]
    fn format_3_converts_to_7() {
        let mut rec = vec![0u8; 34 + 2];
        rec[0..4].copy_from_slice(&(-5i32).to_le_bytes());
        rec[12..14].copy_from_slice(&700u16.to_le_bytes());
        rec[14] = 2 | (3 << 3) | 0x40; // return 2 of 3, scan direction
        rec[15] = 6 | 0x80; // class 6, withheld
        rec[16] = (-10i8) as u8;
        rec[17] = 9;
        rec[18..20].copy_from_slice(&77u16.to_le_bytes());
        rec[20..28].copy_from_slice(&1234.5f64.to_le_bytes());
        rec[28..34].copy_from_slice(&[1, 2, 3, 4, 5, 6]);
        rec[34..36].copy_from_slice(&[0xAB, 0xCD]);
        let c = Convert::new(Format(3), 36);
        assert_eq!(c.to(), Format(7));
        assert_eq!(c.out_len(), 38);
        let mut out = vec![0xFFu8; 38];
        c.apply(&rec, &mut out);
        let f = Format(7);
        assert_eq!(f.xyz(&out), [-5, 0, 0]);
        assert_eq!(&out[12..14], &700u16.to_le_bytes());
        assert_eq!(out[14], 2 | (3 << 4));
        assert_eq!(f.return_number(&out), 2);
        assert!(f.withheld(&out));
        assert_eq!(out[15] & 0x40, 0x40);
        assert_eq!(f.class(&out), 6);
        assert_eq!(out[17], 9);
        assert_eq!(i16::from_le_bytes([out[18], out[19]]), -1667);
        assert_eq!(&out[20..22], &77u16.to_le_bytes());
        assert_eq!(f64::from_le_bytes(out[22..30].try_into().unwrap()), 1234.5);
        assert_eq!(&out[30..36], &[1, 2, 3, 4, 5, 6]);
        assert_eq!(&out[36..38], &[0xAB, 0xCD]);
        assert_eq!(c.extra_at(34), 36);
    }

    #[test]
    fn format_0_gets_zero_gps_time() {
        let rec = vec![0x11u8; 20];
        let c = Convert::new(Format(0), 20);
        assert_eq!(c.to(), Format(6));
        let mut out = vec![0xFFu8; 30];
        c.apply(&rec, &mut out);
        assert_eq!(&out[22..30], &[0u8; 8]);
        assert_eq!(Format(6).class(&out), 0x11);
    }

    #[test]
    fn waveform_formats_drop_their_packets() {
        assert_eq!(copc_format(4), 6);
        assert_eq!(copc_format(5), 7);
        assert_eq!(copc_format(9), 6);
        assert_eq!(copc_format(10), 8);
        let mut rec = vec![0u8; 67 + 1];
        rec[30..38].copy_from_slice(&[1, 2, 3, 4, 5, 6, 7, 8]);
        rec[67] = 42;
        let c = Convert::new(Format(10), 68);
        let mut out = vec![0u8; c.out_len()];
        c.apply(&rec, &mut out);
        assert_eq!(out.len(), 39);
        assert_eq!(&out[30..38], &[1, 2, 3, 4, 5, 6, 7, 8]);
        assert_eq!(out[38], 42);
    }

    #[test]
    fn priorities_are_distinct() {
        let mut p: Vec<u64> = (0..100_000).map(priority).collect();
        p.sort_unstable();
        p.dedup();
        assert_eq!(p.len(), 100_000);
    }
}
