//! Writing LAS and LAZ: a template's header and VLRs copied, records appended as given,
//! the header fields that must change patched at the end.

use super::raw::{self, at};
use super::{FORMAT_SIZES, Format, Header, LASZIP_RECORD, LasInput, Vlr, check_output, make_vlr};
use crate::staged::{Staged, Temps};
use pointsieve_core::{Error, Result};
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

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
        let put16 = |r: &mut [u8], o: usize, v: u16| raw::put(r, o, &v.to_le_bytes());
        let put32 = |r: &mut [u8], o: usize, v: u32| raw::put(r, o, &v.to_le_bytes());
        let put64 = |r: &mut [u8], o: usize, v: u64| raw::put(r, o, &v.to_le_bytes());
        put32(&mut r, at::OFFSET_TO_POINTS, self.offset_to_points);
        put32(&mut r, at::NUM_VLRS, self.num_vlrs);
        r[at::FORMAT] = h.format.0 | if compressed { 0x80 } else { 0 };
        put16(&mut r, at::RECORD_LEN, h.record_len);
        let st = &self.stats;
        let legacy_ok = st.count <= u32::MAX as u64 && (h.version.1 < 4 || !h.format.extended());
        let legacy = |v: u64| if legacy_ok { v as u32 } else { 0 };
        put32(&mut r, at::LEGACY_COUNT, legacy(st.count));
        for i in 0..5 {
            put32(
                &mut r,
                at::LEGACY_BY_RETURN + 4 * i,
                legacy(st.by_return[i]),
            );
        }
        let (min, max) = st.bounds(h.scale, h.offset);
        raw::put_bounds(&mut r, min, max);
        if h.version.1 >= 3 && r.len() >= at::EVLR_START {
            // Where the waveform packets are now (0: none in the file).
            put64(&mut r, at::WAVEFORM_START, waveform_at);
        }
        if h.version.1 >= 4 {
            let evlr_start = if self.evlrs.is_empty() { 0 } else { points_end };
            put64(&mut r, at::EVLR_START, evlr_start);
            put32(&mut r, at::NUM_EVLRS, self.evlrs.len() as u32);
            put64(&mut r, at::COUNT, st.count);
            for i in 0..15 {
                put64(&mut r, at::BY_RETURN + 8 * i, st.by_return[i]);
            }
        }
        r
    }
}

/// A fresh LAS 1.2 header (no VLRs) for generated clouds: point format `format`
/// (0–5), the given scale and offset; counts and bounds are patched by the writer.
pub fn new_header(format: u8, scale: [f64; 3], offset: [f64; 3]) -> Header {
    let mut r = vec![0u8; raw::MIN_HEADER];
    raw::put(&mut r, at::SIGNATURE, b"LASF");
    r[at::VERSION_MAJOR] = 1;
    r[at::VERSION_MINOR] = 2;
    raw::put_text(&mut r, at::SYSTEM_ID, 32, "pointsieve synth");
    let sw = format!("pointsieve {}", env!("CARGO_PKG_VERSION"));
    raw::put_text(&mut r, at::SOFTWARE, 31, &sw);
    raw::put(
        &mut r,
        at::HEADER_SIZE,
        &(raw::MIN_HEADER as u16).to_le_bytes(),
    );
    raw::put(
        &mut r,
        at::OFFSET_TO_POINTS,
        &(raw::MIN_HEADER as u32).to_le_bytes(),
    );
    r[at::FORMAT] = format;
    let rl = FORMAT_SIZES[format as usize];
    raw::put(&mut r, at::RECORD_LEN, &rl.to_le_bytes());
    raw::put_xyz(&mut r, at::SCALE, scale);
    raw::put_xyz(&mut r, at::OFFSET, offset);
    Header {
        raw: r,
        version: (1, 2),
        offset_to_points: raw::MIN_HEADER as u32,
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
