//! A std-only mutation fuzzer for pointsieve's LAS/LAZ reader and binary (runs on stable
//! Rust; libFuzzer/cargo-fuzz need nightly).
//!
//! It takes valid LAS/LAZ seed files, applies structure-aware random byte mutations
//! (bit flips, truncations, header count/offset/size fields, VLR lengths, the laszip
//! VLR, the LAZ chunk-table offset and table, the compressed chunks, EVLR fields,
//! insertions and deletions), and runs each mutant in a **child process** (so that an
//! abort, a segfault, an out-of-memory kill or a hang is observed, not suffered), under
//! an address-space limit (`ulimit -v`, so an allocation sized from an untrusted header
//! field fails loudly) and a deadline:
//!
//! - library mode: `mutate one FILE` = `LasInput::open(FILE)` + `for_each_block`;
//! - binary mode (every `--bin-every`-th mutant of a small seed): `pointsieve info FILE`
//!   and `pointsieve denoise FILE -o DIR/o.las` in an empty folder.
//!
//! A mutant is a finding when: the child is killed by a signal, exceeds the deadline,
//! prints `panicked` (even a panic caught inside the library), exits with an unexpected
//! code, reports an error that does not name the file, reads a different number of
//! records than the header says, or (binary) leaves files behind in the output folder.
//! Findings are deduplicated by a signature, minimised (mutation ops dropped one by one
//! while the signature stays) and saved with their exact mutation ops.
//!
//! ```text
//! mutate seeds DIR [--ply-corpus D]     # write the seed files (LAS/LAZ 1.1–1.4, PLY) into DIR
//! mutate run [options] SEED...          # fuzz; prints progress and a summary
//!     --seconds S     total run time (default 60)
//!     --jobs J        worker threads (default 2)
//!     --rng N         random seed (default: time)
//!     --bin PATH      pointsieve binary for binary mode (default: next to this program)
//!     --bin-every K   binary mode on every K-th mutant of a seed under 200 kB (default 8; 0: never)
//!     --out DIR       where findings are saved (default /tmp/pointsieve-fuzz-out)
//!     --mem-mb M      address-space limit of a child, MiB (default 4096)
//!     --timeout S     deadline of a child, seconds (default 20)
//!     --default-pct P binary mode: P % of denoise runs with the default method (default 15;
//!                     the others `--threshold paper`, `--method sor` or `radius`)
//!     --clean-pct P   binary mode: P % of inputs unmutated (default 15)
//!     (POINTSIEVE_PYTHON=python-with-laspy: every LAS/LAZ output is also read by laspy)
//! mutate one FILE                       # child: open + read FILE, print OK/ERR
//! mutate replay SEED OPS                # apply OPS (as printed in a finding) and write stdout
//! ```

mod e57fuzz;

use pointsieve::io::Source;
use pointsieve::io::las::LasInput;
use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

// ---------------------------------------------------------------- random numbers

/// SplitMix64.
#[derive(Clone)]
pub struct Rng(pub u64);

impl Rng {
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        z ^ (z >> 31)
    }
    /// Uniform in 0..n (n > 0).
    pub fn below(&mut self, n: u64) -> u64 {
        if n == 0 { 0 } else { self.next() % n }
    }
    pub fn range(&mut self, lo: usize, hi: usize) -> usize {
        if hi <= lo {
            lo
        } else {
            lo + self.below((hi - lo) as u64) as usize
        }
    }
    pub fn chance(&mut self, percent: u64) -> bool {
        self.below(100) < percent
    }
    pub fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

// ---------------------------------------------------------------- mutation ops

/// One byte-level edit; a mutant is a seed plus a list of these, applied in order.
#[derive(Clone, Debug, PartialEq)]
pub enum Op {
    /// Overwrite bytes at an offset (clipped to the file).
    Set(usize, Vec<u8>),
    /// XOR one byte with a mask.
    Xor(usize, u8),
    /// Cut the file to this length.
    Truncate(usize),
    /// Insert bytes at an offset.
    Insert(usize, Vec<u8>),
    /// Delete a range.
    Delete(usize, usize),
    /// Replace `len` bytes at an offset by other bytes.
    Splice(usize, usize, Vec<u8>),
    /// E57: recompute every page's checksum (so the edits before reach the parsers).
    Crc,
}

impl std::fmt::Display for Op {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let hex = |b: &[u8]| b.iter().map(|x| format!("{x:02x}")).collect::<String>();
        match self {
            Op::Set(a, b) => write!(f, "set@{a}={}", hex(b)),
            Op::Xor(a, m) => write!(f, "xor@{a}={m:02x}"),
            Op::Truncate(n) => write!(f, "truncate={n}"),
            Op::Insert(a, b) => write!(f, "insert@{a}={}", hex(b)),
            Op::Delete(a, n) => write!(f, "delete@{a}={n}"),
            Op::Splice(a, n, b) => write!(f, "splice@{a}+{n}={}", hex(b)),
            Op::Crc => write!(f, "crc"),
        }
    }
}

impl Op {
    /// Parses the Display form.
    pub fn parse(s: &str) -> Option<Op> {
        let unhex = |h: &str| -> Option<Vec<u8>> {
            (0..h.len() / 2)
                .map(|i| u8::from_str_radix(&h[2 * i..2 * i + 2], 16).ok())
                .collect()
        };
        if s == "crc" {
            return Some(Op::Crc);
        }
        if let Some(n) = s.strip_prefix("truncate=") {
            return n.parse().ok().map(Op::Truncate);
        }
        if let Some(rest) = s.strip_prefix("splice@") {
            let (an, val) = rest.split_once('=')?;
            let (a, n) = an.split_once('+')?;
            return Some(Op::Splice(a.parse().ok()?, n.parse().ok()?, unhex(val)?));
        }
        let (kind, rest) = s.split_once('@')?;
        let (at, val) = rest.split_once('=')?;
        let at: usize = at.parse().ok()?;
        match kind {
            "set" => Some(Op::Set(at, unhex(val)?)),
            "xor" => Some(Op::Xor(at, u8::from_str_radix(val, 16).ok()?)),
            "insert" => Some(Op::Insert(at, unhex(val)?)),
            "delete" => Some(Op::Delete(at, val.parse().ok()?)),
            _ => None,
        }
    }
}

/// Applies ops to a copy of `seed`.
pub fn apply(seed: &[u8], ops: &[Op]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for op in ops {
        match op {
            Op::Set(at, v) => {
                for (i, x) in v.iter().enumerate() {
                    if let Some(y) = b.get_mut(at + i) {
                        *y = *x;
                    }
                }
            }
            Op::Xor(at, m) => {
                if let Some(y) = b.get_mut(*at) {
                    *y ^= m;
                }
            }
            Op::Truncate(n) => b.truncate(*n),
            Op::Insert(at, v) => {
                let at = (*at).min(b.len());
                b.splice(at..at, v.iter().copied());
            }
            Op::Delete(at, n) => {
                let at = (*at).min(b.len());
                let end = (at + n).min(b.len());
                b.drain(at..end);
            }
            Op::Splice(at, n, v) => {
                let at = (*at).min(b.len());
                let end = (at + n).min(b.len());
                b.splice(at..end, v.iter().copied());
            }
            Op::Crc => e57fuzz::fix_crc(&mut b),
        }
    }
    b
}

// ---------------------------------------------------------------- seed layout

fn rd(b: &[u8], at: usize, w: usize) -> u64 {
    let mut v = 0u64;
    for i in 0..w {
        v |= (*b.get(at + i).unwrap_or(&0) as u64) << (8 * i);
    }
    v
}

/// Where things are in a (valid) seed file.
#[derive(Clone, Debug, Default)]
pub struct Layout {
    pub len: usize,
    pub minor: u8,
    pub header_size: usize,
    pub otp: usize,
    pub compressed: bool,
    pub record_len: usize,
    pub count: u64,
    /// (start of VLR header, payload length)
    pub vlrs: Vec<(usize, usize)>,
    /// Start of the laszip VLR payload.
    pub laszip: Option<usize>,
    /// Start of the LAZ chunk table.
    pub chunk_table: Option<usize>,
    /// Starts of the compressed chunks (from the chunk table).
    pub chunk_starts: Vec<usize>,
    /// Start of the first EVLR.
    pub evlr_start: Option<usize>,
    /// A PLY file (header_size = otp = end of the text header).
    pub ply: bool,
    /// An E57 file (mutated by `e57fuzz::mutation`).
    pub e57: bool,
}

impl Layout {
    pub fn of(b: &[u8]) -> Layout {
        if b.starts_with(b"ASTM-E57") {
            return Layout {
                len: b.len(),
                e57: true,
                ..Layout::default()
            };
        }
        if b.starts_with(b"ply") {
            // "end_header\n" or "end_header\r\n" (trimesh's metadata.ply has CRLF lines).
            let end = b
                .windows(10)
                .position(|w| w == b"end_header")
                .map(|p| {
                    let rest = &b[p + 10..];
                    p + 10
                        + if rest.starts_with(b"\r\n") {
                            2
                        } else {
                            usize::from(rest.starts_with(b"\n"))
                        }
                })
                .unwrap_or(0);
            return Layout {
                len: b.len(),
                ply: true,
                header_size: end,
                otp: end,
                ..Layout::default()
            };
        }
        let mut l = Layout {
            len: b.len(),
            minor: b[25],
            header_size: rd(b, 94, 2) as usize,
            otp: rd(b, 96, 4) as usize,
            compressed: b[104] & 0xC0 != 0,
            record_len: rd(b, 105, 2) as usize,
            count: rd(b, 107, 4),
            ..Layout::default()
        };
        if l.minor >= 4 {
            let c = rd(b, 247, 8);
            if c != 0 {
                l.count = c;
            }
            let e = rd(b, 235, 8) as usize;
            if e > 0 && e < b.len() {
                l.evlr_start = Some(e);
            }
        }
        let mut at = l.header_size;
        for _ in 0..rd(b, 100, 4) {
            let n = rd(b, at + 20, 2) as usize;
            if &b[at + 2..at + 16] == b"laszip encoded" {
                l.laszip = Some(at + 54);
            }
            l.vlrs.push((at, n));
            at += 54 + n;
        }
        if l.compressed {
            let ct = rd(b, l.otp, 8) as usize;
            if ct > l.otp && ct < b.len() {
                l.chunk_table = Some(ct);
            }
            if let Some(p) = l.laszip {
                if let Ok(vlr) = laz::LazVlr::read_from(&b[p..]) {
                    let mut cur = std::io::Cursor::new(b);
                    cur.set_position(l.otp as u64);
                    if let Ok(t) = laz::laszip::ChunkTable::read_from(&mut cur, &vlr) {
                        let mut s = l.otp + 8;
                        for e in t.as_ref() {
                            l.chunk_starts.push(s);
                            s += e.byte_count as usize;
                        }
                    }
                }
            }
        }
        l
    }
}

// ---------------------------------------------------------------- mutators

const F64S: [f64; 14] = [
    0.0,
    -0.0,
    f64::NAN,
    f64::INFINITY,
    f64::NEG_INFINITY,
    1e-300,
    1e300,
    1e-9,
    1.0,
    -1.0,
    0.001,
    1e6,
    5e6,
    f64::MAX,
];

fn interesting(r: &mut Rng, width: usize, cur: u64, l: &Layout) -> u64 {
    let max = if width >= 8 {
        u64::MAX
    } else {
        (1u64 << (8 * width)) - 1
    };
    let len = l.len as u64;
    let v = match r.below(24) {
        0 => 0,
        1 => 1,
        2 => 2,
        3 => max,
        4 => max - 1,
        5 => max / 2,
        6 => max / 2 + 1,
        7 => cur.wrapping_add(1),
        8 => cur.wrapping_sub(1),
        9 => cur.wrapping_add(r.range(1, 1000) as u64),
        10 => cur.wrapping_sub(r.range(1, 1000) as u64),
        11 => cur.wrapping_mul(2),
        12 => cur / 2,
        13 => len,
        14 => len - 1,
        15 => len + 1,
        16 => len / 2,
        17 => l.otp as u64,
        18 => l.header_size as u64,
        19 => [227, 235, 375, 54, 60, 20, 28, 34, 30][r.range(0, 9)],
        20 => 1u64 << r.below(8 * width as u64),
        21 => (1u64 << r.below(8 * width as u64)).wrapping_sub(1),
        22 => cur ^ (1 << r.below(8 * width as u64)),
        _ => r.next(),
    };
    v & max
}

fn set_int(r: &mut Rng, b: &[u8], l: &Layout, at: usize, width: usize) -> Op {
    let cur = rd(b, at, width);
    let v = interesting(r, width, cur, l);
    Op::Set(at, v.to_le_bytes()[..width].to_vec())
}

fn flip(r: &mut Rng, lo: usize, hi: usize) -> Op {
    Op::Xor(r.range(lo, hi), 1 << r.below(8))
}

/// Header fields (offset, width) of the LAS version of the seed.
fn header_fields(l: &Layout) -> Vec<(usize, usize)> {
    let mut v = vec![
        (24, 1),
        (25, 1),
        (94, 2),
        (96, 4),
        (100, 4),
        (104, 1),
        (105, 2),
        (107, 4),
        (111, 4),
        (115, 4),
        (119, 4),
        (123, 4),
        (127, 4),
    ];
    if l.minor >= 3 {
        v.push((227, 8));
    }
    if l.minor >= 4 {
        v.extend([(235, 8), (243, 4), (247, 8), (255, 8), (263, 8)]);
    }
    v
}

/// One random op, aware of the seed's structure.
fn one_op(r: &mut Rng, b: &[u8], l: &Layout) -> Op {
    let len = b.len();
    loop {
        match r.below(100) {
            // Anywhere.
            0..=7 => return flip(r, 0, len),
            8..=11 => {
                let at = r.range(0, len);
                let n = r.range(1, 9);
                let v = match r.below(3) {
                    0 => vec![0u8; n],
                    1 => vec![0xFF; n],
                    _ => r.bytes(n),
                };
                return Op::Set(at, v);
            }
            // Header.
            12..=17 => return flip(r, 0, l.header_size.min(len)),
            18..=39 => {
                let f = header_fields(l);
                let (at, w) = f[r.range(0, f.len())];
                // The format byte: a compression bit or a format number.
                if at == 104 && r.chance(50) {
                    let fmt = b[104] & 0x3F;
                    let v = match r.below(4) {
                        0 => fmt ^ 0x80,
                        1 => (b[104] & 0xC0) | r.below(16) as u8,
                        2 => b[104] ^ 0x40,
                        _ => r.next() as u8,
                    };
                    return Op::Set(104, vec![v]);
                }
                return set_int(r, b, l, at, w);
            }
            40..=43 => {
                // Scale, offset or bounds doubles.
                let at = 131 + 8 * r.range(0, 12);
                let v = F64S[r.range(0, F64S.len())];
                return Op::Set(at, v.to_le_bytes().to_vec());
            }
            // VLR headers.
            44..=50 if !l.vlrs.is_empty() => {
                let (at, _) = l.vlrs[r.range(0, l.vlrs.len())];
                return match r.below(5) {
                    0..=2 => set_int(r, b, l, at + 20, 2),
                    3 => set_int(r, b, l, at + 18, 2),
                    _ => flip(r, at, at + 54),
                };
            }
            // laszip VLR payload.
            51..=60 if l.laszip.is_some() => {
                let p = l.laszip.unwrap();
                let n_items = rd(b, p + 32, 2) as usize;
                let fields = [
                    (0, 2),
                    (2, 2),
                    (4, 1),
                    (5, 1),
                    (6, 2),
                    (8, 4),
                    (12, 4),
                    (12, 4),
                    (16, 8),
                    (24, 8),
                    (32, 2),
                    (32, 2),
                ];
                if r.chance(35) && n_items > 0 {
                    let i = r.range(0, n_items);
                    let off = [0, 2, 4][r.range(0, 3)];
                    return set_int(r, b, l, p + 34 + 6 * i + off, 2);
                }
                let (o, w) = fields[r.range(0, fields.len())];
                return set_int(r, b, l, p + o, w);
            }
            // LAZ chunk-table offset (start of point data, or the copy at the end).
            61..=64 if l.compressed => {
                let at = if r.chance(80) { l.otp } else { len - 8 };
                let cur = rd(b, at, 8);
                let v: u64 = match r.below(6) {
                    0 => cur.wrapping_add(r.range(1, 64) as u64),
                    1 => cur.wrapping_sub(r.range(1, 64) as u64),
                    2 => [0, u64::MAX, i64::MAX as u64, len as u64, len as u64 - 8][r.range(0, 5)],
                    3 => r.range(0, len + 100) as u64,
                    4 => l.otp as u64 + 8,
                    _ => interesting(r, 8, cur, l),
                };
                return Op::Set(at, v.to_le_bytes().to_vec());
            }
            // LAZ chunk table.
            65..=74 if l.chunk_table.is_some() => {
                let ct = l.chunk_table.unwrap();
                let end = l.evlr_start.filter(|&e| e > ct).unwrap_or(len);
                return match r.below(6) {
                    0 => set_int(r, b, l, ct, 4),
                    1 | 2 => set_int(r, b, l, ct + 4, 4),
                    3 => flip(r, ct + 8, end),
                    4 => {
                        let at = r.range(ct + 8, end);
                        let n = r.range(1, 9);
                        Op::Set(at, r.bytes(n))
                    }
                    _ => Op::Truncate(r.range(ct, end)),
                };
            }
            // Compressed data / point records.
            75..=84 => {
                let lo = l.otp + if l.compressed { 8 } else { 0 };
                let hi = l.chunk_table.or(l.evlr_start).unwrap_or(len).max(lo + 1);
                // Near a chunk start: the raw first point and the decoder's init bytes.
                let at = if !l.chunk_starts.is_empty() && r.chance(40) {
                    l.chunk_starts[r.range(0, l.chunk_starts.len())] + r.range(0, 48)
                } else {
                    r.range(lo, hi)
                };
                return match r.below(5) {
                    0 | 1 => Op::Xor(at, 1 << r.below(8)),
                    2 => {
                        let n = r.range(1, 65);
                        Op::Set(at, r.bytes(n))
                    }
                    3 => Op::Set(at, vec![0; r.range(1, 65)]),
                    _ => Op::Set(at, vec![0xFF; r.range(1, 65)]),
                };
            }
            // Truncation.
            85..=91 => {
                let n = match r.below(6) {
                    0 => r.range(0, l.header_size + 1),
                    1 => r.range(l.header_size, l.otp + 1),
                    2 => (l.otp + r.range(0, 64)).min(len - 1),
                    3 => r.range(l.otp, len),
                    4 => len - r.range(1, 200.min(len)),
                    _ => r.range(0, len),
                };
                return Op::Truncate(n);
            }
            // Insertions and deletions (everything behind them shifts).
            92..=95 => {
                let at = r.range(0, len);
                return if r.chance(50) {
                    let n = r.range(1, 65);
                    Op::Insert(at, r.bytes(n))
                } else {
                    Op::Delete(at, r.range(1, 65))
                };
            }
            // EVLRs.
            96..=99 if l.minor >= 4 => {
                if let Some(e) = l.evlr_start {
                    return match r.below(3) {
                        0 => set_int(r, b, l, e + 20, 8),
                        1 => flip(r, e, (e + 60).min(len)),
                        _ => set_int(r, b, l, 235, 8),
                    };
                }
                return set_int(r, b, l, 243, 4);
            }
            _ => continue,
        }
    }
}

/// One op on a PLY file: header words and numbers, or generic byte edits.
fn one_ply_op(r: &mut Rng, b: &[u8], l: &Layout) -> Op {
    let len = b.len();
    let hdr = &b[..l.header_size.min(len)];
    // Numbers and words of the header, as (start, end) ranges.
    let mut nums = Vec::new();
    let mut words = Vec::new();
    let mut i = 0;
    while i < hdr.len() {
        let j = (i..hdr.len())
            .find(|&j| !hdr[j].is_ascii_alphanumeric() && hdr[j] != b'_' && hdr[j] != b'.')
            .unwrap_or(hdr.len());
        if j > i {
            if hdr[i..j].iter().all(|c| c.is_ascii_digit()) {
                nums.push((i, j));
            } else {
                words.push((i, j));
            }
            i = j;
        } else {
            i += 1;
        }
    }
    match r.below(10) {
        0..=2 if !nums.is_empty() => {
            let (a, e) = nums[r.range(0, nums.len())];
            let cur: u64 = std::str::from_utf8(&hdr[a..e])
                .unwrap()
                .parse()
                .unwrap_or(0);
            let v = match r.below(8) {
                0 => 0,
                1 => u64::MAX,
                2 => u32::MAX as u64,
                3 => cur + 1,
                4 => cur.saturating_sub(1),
                5 => cur * 1000,
                6 => 1 << r.below(64),
                _ => r.below(100),
            };
            let mut bytes = v.to_string().into_bytes();
            if r.chance(10) {
                bytes.insert(0, b'-');
            }
            return Op::Splice(a, e - a, bytes);
        }
        3..=5 if !words.is_empty() => {
            let (a, e) = words[r.range(0, words.len())];
            const W: [&str; 14] = [
                "float",
                "double",
                "uchar",
                "int",
                "list",
                "x",
                "y",
                "z",
                "vertex",
                "face",
                "ascii",
                "binary_big_endian",
                "char",
                "property",
            ];
            let w = W[r.range(0, W.len())];
            if r.chance(50) {
                // Same length: overwrite with a prefix of the word, padded.
                let mut v = w.as_bytes().to_vec();
                v.resize(e - a, b' ');
                return Op::Set(a, v);
            }
            return Op::Insert(a, format!("{w} ").into_bytes());
        }
        6 => return Op::Truncate(r.range(l.header_size.min(len), len)),
        7 => {
            // Delete or duplicate a header line.
            let starts: Vec<usize> = std::iter::once(0)
                .chain(
                    hdr.iter()
                        .enumerate()
                        .filter(|(_, c)| **c == b'\n')
                        .map(|(i, _)| i + 1),
                )
                .filter(|&i| i < hdr.len())
                .collect();
            if starts.is_empty() {
                return flip(r, 0, len);
            }
            let a = starts[r.range(0, starts.len())];
            let e = (a..hdr.len())
                .find(|&j| hdr[j] == b'\n')
                .map(|j| j + 1)
                .unwrap_or(hdr.len());
            return if r.chance(50) {
                Op::Delete(a, e - a)
            } else {
                Op::Insert(a, hdr[a..e].to_vec())
            };
        }
        _ => {}
    }
    match r.below(3) {
        0 => flip(r, 0, len),
        1 => flip(r, l.header_size.min(len - 1), len),
        _ => {
            let at = r.range(0, len);
            let n = r.range(1, 9);
            Op::Set(at, r.bytes(n))
        }
    }
}

/// A list of 1–3 ops for a seed.
pub fn mutation(r: &mut Rng, b: &[u8], l: &Layout) -> Vec<Op> {
    let n = match r.below(10) {
        0..=5 => 1,
        6..=8 => 2,
        _ => 3,
    };
    if l.ply {
        return (0..n).map(|_| one_ply_op(r, b, l)).collect();
    }
    if l.e57 {
        return e57fuzz::mutation(r, b);
    }
    (0..n).map(|_| one_op(r, b, l)).collect()
}

// ---------------------------------------------------------------- seeds
//
// Seeds are written with the `las` crate (not pointsieve's writer), so the fuzzer does not
// depend on pointsieve's API beyond `LasInput::open` + `for_each_block`.

/// Writes the first `n` points of `input` as LAS `version`, point format `format`
/// (compressed: LAZ), keeping the input's VLRs, with one EVLR when `evlr`.
fn write_seed(
    input: &Path,
    out: &Path,
    version: (u8, u8),
    format: u8,
    compressed: bool,
    n: usize,
    evlr: bool,
) {
    let mut reader = ::las::Reader::from_path(input).unwrap();
    let mut b = ::las::Builder::from(reader.header().clone());
    b.version = ::las::Version::new(version.0, version.1);
    b.point_format = ::las::point::Format::new(format).unwrap();
    b.point_format.is_compressed = compressed;
    if version.1 < 2 {
        b.gps_time_type = ::las::GpsTimeType::Week;
    }
    b.vlrs.retain(|v| v.user_id != "laszip encoded");
    b.vlrs.push(::las::Vlr {
        user_id: "seed".into(),
        record_id: 1,
        description: "a seed VLR".into(),
        data: b"a VLR payload".to_vec(),
    });
    b.evlrs.clear();
    if evlr {
        b.evlrs.push(::las::Vlr {
            user_id: "seed".into(),
            record_id: 2,
            description: "a seed EVLR".into(),
            data: b"an EVLR payload of some length".to_vec(),
        });
    }
    let fmt = b.point_format;
    let header = b.into_header().unwrap();
    let mut w = ::las::Writer::from_path(out, header).unwrap();
    let data = reader
        .read_points(n.min(reader.header().number_of_points() as usize) as u64)
        .unwrap();
    for p in data.points() {
        let mut p = p.unwrap();
        p.gps_time = if fmt.has_gps_time {
            Some(p.gps_time.unwrap_or(0.0))
        } else {
            None
        };
        p.color = if fmt.has_color {
            Some(p.color.unwrap_or_default())
        } else {
            None
        };
        if !fmt.is_extended && p.return_number > 5 {
            p.return_number = 5;
        }
        if !fmt.is_extended && p.number_of_returns > 5 {
            p.number_of_returns = 5;
        }
        w.write_point(p).unwrap();
    }
    w.close().unwrap();
}

/// A small PLY seed: `n` vertices of a noisy patch, `faces` triangles.
fn write_ply(out: &Path, format: &str, n: usize, faces: usize, double: bool) {
    let mut r = Rng(n as u64);
    let t = if double { "double" } else { "float" };
    let mut h =
        format!("ply\nformat {format} 1.0\ncomment pointsieve fuzz seed\nelement vertex {n}\n");
    h += &format!(
        "property {t} x\nproperty {t} y\nproperty {t} z\nproperty uchar red\nproperty float intensity\n"
    );
    if faces > 0 {
        h += &format!("element face {faces}\nproperty list uchar int vertex_indices\n");
    }
    h += "end_header\n";
    let mut b = h.into_bytes();
    let unit = |r: &mut Rng| (r.next() >> 11) as f64 / (1u64 << 53) as f64;
    for i in 0..n {
        let v = [unit(&mut r) * 20.0, unit(&mut r) * 20.0, unit(&mut r) * 0.1];
        match format {
            "ascii" => b.extend(
                format!(
                    "{} {} {} {} {}\n",
                    v[0],
                    v[1],
                    v[2],
                    i % 256,
                    i as f32 * 0.5
                )
                .into_bytes(),
            ),
            _ => {
                let be = format == "binary_big_endian";
                for x in v {
                    if double {
                        b.extend(if be { x.to_be_bytes() } else { x.to_le_bytes() });
                    } else {
                        let x = x as f32;
                        b.extend(if be { x.to_be_bytes() } else { x.to_le_bytes() });
                    }
                }
                b.push((i % 256) as u8);
                let f = i as f32 * 0.5;
                b.extend(if be { f.to_be_bytes() } else { f.to_le_bytes() });
            }
        }
    }
    for i in 0..faces {
        let idx = [i % n, (i + 1) % n, (i + 7) % n].map(|v| v as i32);
        match format {
            "ascii" => b.extend(format!("3 {} {} {}\n", idx[0], idx[1], idx[2]).into_bytes()),
            _ => {
                let be = format == "binary_big_endian";
                b.push(3);
                for v in idx {
                    b.extend(if be { v.to_be_bytes() } else { v.to_le_bytes() });
                }
            }
        }
    }
    std::fs::write(out, b).unwrap();
}

/// Writes the seed files into `dir`; returns their paths.
pub fn make_seeds(dir: &Path, data: &Path) -> Vec<PathBuf> {
    std::fs::create_dir_all(dir).unwrap();
    let norway = data.join("norway_class7.laz");
    let autzen = data.join("autzen_trim.laz");
    let mut out = Vec::new();
    for (name, src) in [("norway_class7.laz", &norway), ("autzen_trim.laz", &autzen)] {
        let p = dir.join(name);
        let _ = std::fs::remove_file(&p);
        std::fs::copy(src, &p).unwrap();
        out.push(p);
    }
    type Job<'a> = (&'a str, &'a Path, (u8, u8), u8, bool, usize, bool);
    let jobs: [Job; 6] = [
        (
            "norway_11_f1.las",
            &norway,
            (1, 1),
            1,
            false,
            usize::MAX,
            false,
        ),
        (
            "autzen_12_f3_4000.las",
            &autzen,
            (1, 2),
            3,
            false,
            4000,
            false,
        ),
        (
            "autzen_13_f0_500.las",
            &autzen,
            (1, 3),
            0,
            false,
            500,
            false,
        ),
        (
            "norway_14_f6_evlr.las",
            &norway,
            (1, 4),
            6,
            false,
            3000,
            true,
        ),
        (
            "autzen_14_f7_evlr_300.las",
            &autzen,
            (1, 4),
            7,
            false,
            300,
            true,
        ),
        (
            "autzen_14_f6_evlr_3000.laz",
            &autzen,
            (1, 4),
            6,
            true,
            3000,
            true,
        ),
    ];
    for (name, src, v, f, c, n, e) in jobs {
        let p = dir.join(name);
        let _ = std::fs::remove_file(&p);
        write_seed(src, &p, v, f, c, n, e);
        out.push(p);
    }
    for (name, format, n, faces, double) in [
        ("ply_ascii_500.ply", "ascii", 500, 100, false),
        ("ply_le_2000.ply", "binary_little_endian", 2000, 300, true),
        ("ply_be_300.ply", "binary_big_endian", 300, 0, false),
    ] {
        let p = dir.join(name);
        write_ply(&p, format, n, faces, double);
        out.push(p);
    }
    out.extend(e57fuzz::seeds(dir));
    out
}

/// trimesh's test models used as PLY seeds (`mutate seeds DIR --ply-corpus
/// /work/conformance/corpus/trimesh`): ascii and binary little-endian, texcoords and
/// extra face properties, a `point_list` element, comments and obj_info, 4–1024 vertices.
const TRIMESH_SEEDS: [&str; 9] = [
    "models__BoxTextured.ply",
    "models__cube_blender_uv_meshlab.ply",
    "models__mirror.ply",
    "models__points_ascii_with_lists.ply",
    "models__metadata.ply",
    "models__multi.ply",
    "models__tet.ply",
    "models__points_emptyface.ply",
    "models__reference.ply",
];

// ---------------------------------------------------------------- the child

/// `mutate one FILE`: open and read, print the outcome on stdout. LAS/LAZ through
/// `LasInput` (blocks must be whole records, numbered in order, and as many as the header
/// says); PLY through `Source` (the same block checks) and then every face.
fn child_one(path: &Path) -> i32 {
    let mut magic = [0u8; 8];
    let n_magic = std::fs::File::open(path)
        .and_then(|mut f| f.read(&mut magic))
        .unwrap_or(0);
    let is_ply = n_magic >= 3 && &magic[..3] == b"ply";
    let is_e57 = n_magic == 8 && &magic == b"ASTM-E57";
    if is_ply || is_e57 {
        match Source::open(path) {
            Err(e) => println!("ERR open: {e}"),
            Ok(src) => {
                let rl = src.record_len().max(1);
                let mut n = 0u64;
                let mut bad_block = false;
                let r = src.for_each_block(|first, b| {
                    if b.len() % rl != 0 || first != n {
                        bad_block = true;
                    }
                    n += (b.len() / rl) as u64;
                    Ok(())
                });
                let faces = match &src {
                    Source::Ply { ply: p, .. } => {
                        let mut k = 0u64;
                        let vc = p.vertex_count;
                        let mut bad_index = false;
                        let r = p.for_each_face(|ix| {
                            if ix.iter().any(|&i| i >= vc) {
                                bad_index = true;
                            }
                            k += 1;
                            Ok(())
                        });
                        r.map(|()| (k, p.face_count(), bad_index))
                    }
                    Source::Las(_) | Source::E57(_) => Ok((0, 0, false)),
                };
                match (r, faces) {
                    (Err(e), _) => println!("ERR read: {e}"),
                    (Ok(()), _) if bad_block => println!("BADBLOCK"),
                    (Ok(()), _) if n != src.count() => {
                        println!("COUNT read {n} vertices, header says {}", src.count())
                    }
                    (Ok(()), Err(e)) => println!("ERR faces: {} {e}", path.display()),
                    (Ok(()), Ok((_, _, true))) => println!("BADFACE an index >= vertex count"),
                    (Ok(()), Ok((k, fc, _))) if k != fc => {
                        println!("COUNT read {k} faces, header says {fc}")
                    }
                    (Ok(()), Ok((k, _, _))) => println!("OK {n} vertices {k} faces"),
                }
            }
        }
        return 0;
    }
    match LasInput::open(path) {
        Err(e) => {
            println!("ERR open: {e}");
        }
        Ok(f) => {
            let rl = f.header.record_len as usize;
            let mut n = 0u64;
            let mut bad_block = false;
            let r = f.for_each_block(|first, b| {
                if b.len() % rl != 0 || first != n {
                    bad_block = true;
                }
                n += (b.len() / rl) as u64;
                Ok(())
            });
            match r {
                Err(e) => println!("ERR read: {e}"),
                Ok(()) if bad_block => println!("BADBLOCK"),
                Ok(()) if n != f.header.count => {
                    println!("COUNT read {n} records, header says {}", f.header.count)
                }
                Ok(()) => println!("OK {n}"),
            }
        }
    }
    0
}

// ---------------------------------------------------------------- running children

struct Outcome {
    code: Option<i32>,
    signal: Option<i32>,
    timed_out: bool,
    stdout: String,
    stderr: String,
    secs: f64,
}

fn run_child(prog: &Path, args: &[&str], mem_mb: u64, timeout: Duration) -> Outcome {
    let mut cmd = Command::new("/bin/sh");
    cmd.arg("-c")
        .arg(format!("ulimit -v {} && exec \"$0\" \"$@\"", mem_mb * 1024))
        .arg(prog)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .env("RUST_BACKTRACE", "1");
    let t = Instant::now();
    // Retry: a busy machine (or a package manager replacing /bin/sh) can make a spawn fail.
    let mut tries = 0;
    let mut child = loop {
        match cmd.spawn() {
            Ok(c) => break c,
            Err(e) if tries < 50 => {
                tries += 1;
                eprintln!("spawn failed ({e}), retrying");
                std::thread::sleep(Duration::from_millis(200 * tries));
            }
            Err(e) => panic!("spawn child: {e}"),
        }
    };
    let mut so = child.stdout.take().unwrap();
    let mut se = child.stderr.take().unwrap();
    let ho = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = so.read_to_end(&mut s);
        s
    });
    let he = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = se.read_to_end(&mut s);
        s
    });
    let mut timed_out = false;
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t.elapsed() > timeout {
            timed_out = true;
            let _ = child.kill();
            break child.wait().unwrap();
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    let stdout = String::from_utf8_lossy(&ho.join().unwrap()).to_string();
    let stderr = String::from_utf8_lossy(&he.join().unwrap()).to_string();
    #[cfg(unix)]
    let signal = {
        use std::os::unix::process::ExitStatusExt;
        status.signal()
    };
    #[cfg(not(unix))]
    let signal = None;
    Outcome {
        code: status.code(),
        signal,
        timed_out,
        stdout,
        stderr,
        secs: t.elapsed().as_secs_f64(),
    }
}

/// Digits → '#', temp names and paths stripped: a stable signature of a message.
fn normalise(s: &str) -> String {
    let mut o = String::new();
    let mut last_digit = false;
    for c in s.chars() {
        if c.is_ascii_digit() {
            if !last_digit {
                o.push('#');
            }
            last_digit = true;
        } else {
            o.push(c);
            last_digit = false;
        }
    }
    o.chars().take(160).collect()
}

/// The first backtrace frame in laz or pointsieve code (skipping std, the panic
/// machinery and the fuzzer), e.g. `laz::laszip::chunk_table::ChunkTable::read`.
fn first_frame(stderr: &str) -> String {
    for l in stderr.lines() {
        let t = l.trim_start();
        let Some((num, f)) = t.split_once(": ") else {
            continue;
        };
        if !num.chars().all(|c| c.is_ascii_digit()) {
            continue;
        }
        let f = f.trim_start_matches('<');
        if f.starts_with("laz::") || f.starts_with("pointsieve::") || f.starts_with("las::") {
            // Drop generic arguments and closure hashes.
            let mut s = String::new();
            let mut depth = 0;
            for c in f.chars() {
                match c {
                    '<' => depth += 1,
                    '>' => depth -= 1,
                    _ if depth == 0 => s.push(c),
                    _ => {}
                }
            }
            return s.split(" as ").next().unwrap_or("").to_string();
        }
    }
    String::new()
}

fn panic_sig(stderr: &str) -> Option<String> {
    let line = stderr.lines().find(|l| l.contains("panicked at"))?;
    let loc = line.split("panicked at").nth(1).unwrap_or("").trim();
    // "src/foo.rs:12:5:" → file and line; the message is on the next line.
    let loc: String = loc.split(':').take(2).collect::<Vec<_>>().join(":");
    let loc = loc.rsplit("/src/").next().unwrap_or(&loc).to_string();
    let msg = stderr
        .lines()
        .skip_while(|l| !l.contains("panicked at"))
        .nth(1)
        .unwrap_or("");
    Some(format!(
        "{loc} {} in {}",
        normalise(msg),
        first_frame(stderr)
    ))
}

fn abort_sig(o: &Outcome) -> String {
    let first = o
        .stderr
        .lines()
        .find(|l| l.contains("memory allocation") || l.contains("error"))
        .or_else(|| o.stderr.lines().find(|l| !l.trim().is_empty()))
        .unwrap_or("");
    format!("{} in {}", normalise(first), first_frame(&o.stderr))
}

/// A finding: (kind, signature, detail).
type Finding = (String, String, String);

fn judge_lib(o: &Outcome, path: &str) -> Option<Finding> {
    let det = || format!("stdout: {}\nstderr: {}", o.stdout.trim(), o.stderr.trim());
    if o.timed_out {
        return Some(("hang-lib".into(), "timeout".into(), det()));
    }
    if let Some(s) = o.signal {
        return Some((
            "signal-lib".into(),
            format!("signal {s}: {}", abort_sig(o)),
            det(),
        ));
    }
    if let Some(p) = panic_sig(&o.stderr) {
        let kind = if o.code == Some(101) {
            "panic-lib"
        } else {
            "caught-panic-lib"
        };
        return Some((kind.into(), p, det()));
    }
    if o.code != Some(0) {
        return Some((
            "exit-lib".into(),
            format!("exit {:?}: {}", o.code, abort_sig(o)),
            det(),
        ));
    }
    let out = o.stdout.trim();
    if out.starts_with("COUNT") || out.starts_with("BADBLOCK") || out.starts_with("BADFACE") {
        return Some(("count-lib".into(), normalise(out), det()));
    }
    if out.starts_with("ERR") && !out.contains(path) {
        return Some(("nopath-lib".into(), normalise(out), det()));
    }
    if !out.starts_with("ERR") && !out.starts_with("OK") {
        return Some(("weird-lib".into(), normalise(out), det()));
    }
    None
}

fn leftovers(dir: &Path, allowed: &[&str]) -> Vec<String> {
    std::fs::read_dir(dir)
        .map(|r| {
            r.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().to_string())
                .filter(|n| !allowed.contains(&n.as_str()))
                .collect()
        })
        .unwrap_or_default()
}

fn judge_bin(
    o: &Outcome,
    path: &str,
    what: &str,
    outdir: Option<(&Path, &str)>,
) -> Option<Finding> {
    let det = || {
        format!(
            "exit {:?} signal {:?} in {:.2}s\nstderr: {}",
            o.code,
            o.signal,
            o.secs,
            o.stderr.trim()
        )
    };
    if o.timed_out {
        return Some((format!("hang-{what}"), "timeout".into(), det()));
    }
    if let Some(s) = o.signal {
        return Some((
            format!("signal-{what}"),
            format!("signal {s}: {}", abort_sig(o)),
            det(),
        ));
    }
    if let Some(p) = panic_sig(&o.stderr) {
        let kind = if o.code == Some(101) {
            "panic"
        } else {
            "caught-panic"
        };
        return Some((format!("{kind}-{what}"), p, det()));
    }
    let err_line = o
        .stderr
        .lines()
        .find(|l| l.contains("error"))
        .unwrap_or("")
        .to_string();
    match o.code {
        Some(0) => {}
        Some(2) => {
            if !err_line.contains(path) {
                return Some((format!("nopath-{what}"), normalise(&err_line), det()));
            }
        }
        c => {
            return Some((
                format!("exit-{what}"),
                format!("exit {c:?}: {}", normalise(&err_line)),
                det(),
            ));
        }
    }
    if let Some((d, name)) = outdir {
        let allowed: &[&str] = if o.code == Some(0) { &[name] } else { &[] };
        let left = leftovers(d, allowed);
        if !left.is_empty() {
            let names: Vec<String> = left.iter().map(|n| normalise(n)).collect();
            return Some((
                format!("leftover-{what}"),
                names.join(","),
                format!("left {left:?}\n{}", det()),
            ));
        }
        if o.code == Some(0) {
            let out = d.join(name);
            if !out.exists() {
                return Some((
                    format!("nooutput-{what}"),
                    "exit 0 without output".into(),
                    det(),
                ));
            }
        }
    }
    None
}

// ---------------------------------------------------------------- the fuzz loop

struct Cfg {
    me: PathBuf,
    bin: PathBuf,
    bin_every: u64,
    mem_mb: u64,
    timeout: Duration,
    out: PathBuf,
    /// laspy's interpreter (`POINTSIEVE_PYTHON`), to re-read LAS/LAZ outputs.
    python: Option<PathBuf>,
    /// Percentage of binary-mode denoise runs with the default method (adaptive rule).
    default_pct: u64,
    /// Percentage of binary-mode inputs left unmutated (the seed under a random plan).
    clean_pct: u64,
}

struct Seed {
    path: PathBuf,
    name: String,
    bytes: Vec<u8>,
    layout: Layout,
}

#[derive(Default)]
struct Stats {
    inputs: u64,
    lib_runs: u64,
    bin_runs: u64,
    lib_ok: u64,
    lib_err: u64,
    bin_ok: u64,
    bin_err: u64,
    per_seed: BTreeMap<String, u64>,
    /// "KIND WHAT" → count (KIND: las, laz, ply-ascii, ply-le, ply-be, or all).
    counts: BTreeMap<String, u64>,
    /// signature → (count, first seed, minimised ops, detail)
    findings: BTreeMap<(String, String), (u64, String, Vec<Op>, String)>,
}

/// What binary mode runs on one mutant (fixed per mutant, so that minimising replays
/// the same runs): the first denoise (method options, mode, output extension) and, when
/// that mode is `score`, a second denoise of the score output.
#[derive(Clone, Debug)]
struct Plan {
    method: Vec<&'static str>,
    mode: &'static str,
    ext: &'static str,
    method2: Vec<&'static str>,
    mode2: &'static str,
    ext2: &'static str,
}

const MODES: [&str; 5] = ["remove", "classify", "withheld", "score", "smooth"];
const EXTS: [&str; 3] = ["las", "laz", "ply"];

/// Method options: `--threshold paper` or `--method sor` mostly (fast), a few radius
/// runs, and `default_pct` % with the defaults (the adaptive rule, slower).
fn pick_method(r: &mut Rng, default_pct: u64) -> Vec<&'static str> {
    if r.chance(default_pct) {
        return vec![];
    }
    match r.below(10) {
        0..=4 => vec!["--threshold", "paper"],
        5..=8 => vec!["--method", "sor"],
        _ => vec!["--method", "radius"],
    }
}

/// A valid run (the usage errors are not what is tested): `smooth` needs the shift
/// method, `withheld` a LAS/LAZ output.
fn pick_run(r: &mut Rng, default_pct: u64) -> (Vec<&'static str>, &'static str, &'static str) {
    let mut method = pick_method(r, default_pct);
    let mode = MODES[r.below(5) as usize];
    let mut ext = EXTS[r.below(3) as usize];
    if mode == "smooth" && method.first() == Some(&"--method") {
        method = vec!["--threshold", "paper"];
    }
    if mode == "withheld" && ext == "ply" {
        ext = EXTS[r.below(2) as usize];
    }
    (method, mode, ext)
}

fn pick_plan(r: &mut Rng, default_pct: u64) -> Plan {
    let (method, mode, ext) = pick_run(r, default_pct);
    let (method2, mode2, ext2) = pick_run(r, default_pct);
    Plan {
        method,
        mode,
        ext,
        method2,
        mode2,
        ext2,
    }
}

/// The kind of a seed: las, laz, ply-ascii, ply-le, ply-be.
fn kind_of(b: &[u8]) -> &'static str {
    if b.starts_with(b"ASTM-E57") {
        return "e57";
    }
    if b.starts_with(b"ply") {
        let head = String::from_utf8_lossy(&b[..b.len().min(400)]).to_string();
        if head.contains("binary_little_endian") {
            "ply-le"
        } else if head.contains("binary_big_endian") {
            "ply-be"
        } else {
            "ply-ascii"
        }
    } else if b.len() > 104 && b[104] & 0xC0 != 0 {
        "laz"
    } else {
        "las"
    }
}

fn label(o: &Outcome) -> String {
    if o.timed_out {
        "timeout".into()
    } else if let Some(s) = o.signal {
        format!("signal {s}")
    } else {
        format!("exit {}", o.code.unwrap_or(-1))
    }
}

/// `points: N` (LAS/LAZ) or `vertex N` / `vertices: N` (PLY) from `pointsieve info`.
fn info_count(stdout: &str) -> Option<u64> {
    for l in stdout.lines() {
        let t = l.trim();
        for key in ["points: ", "vertices: ", "element vertex "] {
            if let Some(rest) = t.strip_prefix(key) {
                let d: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
                if let Ok(n) = d.parse() {
                    return Some(n);
                }
            }
        }
    }
    None
}

/// laspy's check of a LAS/LAZ output: reads every point (laspy refuses duplicate
/// extra-bytes names), the records read must equal the header count; prints `OK N`.
const LASPY_CHECK: &str = r#"
import sys, laspy
f = laspy.read(sys.argv[1])
n = len(f.points)
h = int(f.header.point_count)
names = list(f.point_format.dimension_names)
if n != h:
    sys.exit(f"laspy read {n} points, header says {h}")
if len(names) != len(set(names)):
    sys.exit(f"duplicate dimensions {names}")
print("OK", n)
"#;

/// What one mutant did, counted in the summary (key → count).
type Tally = Vec<String>;

/// One `denoise` of `input` under `plan`-like options into an empty folder, then the
/// re-reading of what it wrote: `pointsieve info OUT` (exit 0, the point count as
/// expected) and laspy for LAS/LAZ. Returns the output when one was written.
#[allow(clippy::too_many_arguments)]
fn denoise_and_reread(
    cfg: &Cfg,
    work: &Path,
    input: &str,
    in_count: Option<u64>,
    method: &[&str],
    mode: &str,
    ext: &str,
    tag: &str,
    found: &mut Vec<Finding>,
    tally: &mut Tally,
) -> Option<(PathBuf, Option<u64>)> {
    let outdir = work.join(format!("out-{tag}"));
    let _ = std::fs::remove_dir_all(&outdir);
    std::fs::create_dir_all(&outdir).unwrap();
    let name = format!("o.{ext}");
    let out = outdir.join(&name);
    let os = out.to_str().unwrap().to_string();
    let mut args = vec![
        "denoise",
        input,
        "-o",
        &os,
        "-q",
        "--threads",
        "1",
        "--passes",
        "2",
        "--mode",
        mode,
    ];
    args.extend_from_slice(method);
    let o = run_child(&cfg.bin, &args, cfg.mem_mb, cfg.timeout);
    let meth = if method.is_empty() {
        "default"
    } else {
        method[method.len() - 1]
    };
    tally.push(format!("{tag} {}", label(&o)));
    tally.push(format!("{tag} {meth} {}", label(&o)));
    let what = format!("{tag}-{mode}.{ext}");
    let before = found.len();
    found.extend(judge_bin(&o, input, &what, Some((&outdir, &name))));
    if o.code != Some(0) || found.len() > before || !out.exists() {
        return None;
    }
    tally.push(format!("{tag} wrote {mode}.{ext}"));
    // Re-open with the tool itself.
    let ri = run_child(&cfg.bin, &["info", &os], cfg.mem_mb, cfg.timeout);
    let before = found.len();
    found.extend(judge_bin(&ri, &os, &format!("reinfo-{mode}.{ext}"), None));
    if found.len() == before && ri.code != Some(0) {
        let err = ri
            .stderr
            .lines()
            .find(|l| l.contains("error"))
            .unwrap_or("");
        found.push((
            format!("reopen-{mode}.{ext}"),
            normalise(err.trim_start_matches(&os)),
            format!("{tag}: {args:?}\ninfo: {}", ri.stderr.trim()),
        ));
    }
    let out_count = info_count(&ri.stdout);
    if ri.code == Some(0) {
        tally.push(format!("{tag} reopened {mode}.{ext}"));
        // Every mode but remove writes every point; remove writes at most all of them.
        if let (Some(a), Some(b)) = (in_count, out_count) {
            let bad = if mode == "remove" { b > a } else { b != a };
            if bad {
                found.push((
                    format!("count-{tag}-{mode}.{ext}"),
                    format!("{mode}: input {{n}}, output {{m}}"),
                    format!("input {a} points, output {b}\n{args:?}"),
                ));
            }
        } else if out_count.is_none() {
            found.push((
                format!("nocount-{tag}-{mode}.{ext}"),
                "info prints no count".into(),
                ri.stdout.chars().take(600).collect(),
            ));
        }
    }
    // laspy reads back what is LAS-family (not PLY, not E57).
    let laspy = cfg.python.as_ref().filter(|_| ext != "ply" && ext != "e57");
    if let Some(py) = laspy {
        let lp = run_child(
            py,
            &["-c", LASPY_CHECK, &os],
            cfg.mem_mb.max(8192),
            cfg.timeout,
        );
        if lp.code == Some(0) && lp.stdout.starts_with("OK") {
            tally.push(format!("{tag} laspy ok {mode}.{ext}"));
            let n: Option<u64> = lp
                .stdout
                .split_whitespace()
                .nth(1)
                .and_then(|x| x.parse().ok());
            if out_count.is_some() && n != out_count {
                found.push((
                    format!("laspy-count-{tag}-{mode}.{ext}"),
                    "laspy and info disagree".into(),
                    format!("laspy {n:?}, info {out_count:?}\n{args:?}"),
                ));
            }
        } else {
            let last = lp
                .stderr
                .lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("");
            found.push((
                format!("laspy-{tag}-{mode}.{ext}"),
                normalise(last),
                format!("{}\n{args:?}\nlaspy: {}", label(&lp), lp.stderr.trim()),
            ));
        }
    }
    // Keep the output for a second run (moved out of the folder that is reused).
    let keep = work.join(format!("kept-{tag}.{ext}"));
    let _ = std::fs::rename(&out, &keep);
    let _ = std::fs::remove_dir_all(&outdir);
    Some((keep, out_count))
}

/// Runs every check on one mutant; returns the findings, whether the library read it,
/// and (binary mode) the tally of what happened.
fn check(
    cfg: &Cfg,
    work: &Path,
    seed: &Seed,
    ops: &[Op],
    plan: Option<&Plan>,
) -> (Vec<Finding>, bool, Tally) {
    let ext = seed.path.extension().unwrap().to_string_lossy().to_string();
    let file = work.join(format!("in.{ext}"));
    std::fs::write(&file, apply(&seed.bytes, ops)).unwrap();
    let fs = file.to_str().unwrap();
    let mut found = Vec::new();
    let o = run_child(&cfg.me, &["one", fs], cfg.mem_mb, cfg.timeout);
    let lib_ok = o.stdout.starts_with("OK");
    found.extend(judge_lib(&o, fs));
    let mut tally = Vec::new();
    if let Some(plan) = plan {
        let o = run_child(&cfg.bin, &["info", fs], cfg.mem_mb, cfg.timeout);
        tally.push(format!("info {}", label(&o)));
        found.extend(judge_bin(&o, fs, "info", None));
        let in_count = if o.code == Some(0) {
            info_count(&o.stdout)
        } else {
            None
        };
        // E57 seeds: four in five remove runs write E57 (the other modes and classify's
        // invalid states change the count info reads back).
        let ext = if seed.layout.e57 && plan.mode == "remove" && plan.mode2 != "remove" {
            "e57"
        } else {
            plan.ext
        };
        let first = denoise_and_reread(
            cfg,
            work,
            fs,
            in_count,
            &plan.method,
            plan.mode,
            ext,
            "denoise",
            &mut found,
            &mut tally,
        );
        if let Some((out, n)) = first {
            if plan.mode == "score" {
                let os = out.to_str().unwrap().to_string();
                let again = denoise_and_reread(
                    cfg,
                    work,
                    &os,
                    n,
                    &plan.method2,
                    plan.mode2,
                    plan.ext2,
                    "rerun",
                    &mut found,
                    &mut tally,
                );
                if let Some((o2, _)) = again {
                    let _ = std::fs::remove_file(o2);
                }
            }
            let _ = std::fs::remove_file(out);
        }
    }
    (found, lib_ok, tally)
}

/// Drops ops one by one while the same finding (kind, signature) persists.
fn minimise(
    cfg: &Cfg,
    work: &Path,
    seed: &Seed,
    ops: &[Op],
    f: &Finding,
    plan: Option<&Plan>,
) -> Vec<Op> {
    let mut cur = ops.to_vec();
    let mut i = 0;
    while cur.len() > 1 && i < cur.len() {
        let mut cand = cur.clone();
        cand.remove(i);
        let (found, _, _) = check(cfg, work, seed, &cand, plan);
        if found.iter().any(|g| g.0 == f.0 && g.1 == f.1) {
            cur = cand;
        } else {
            i += 1;
        }
    }
    cur
}

fn save(cfg: &Cfg, seed: &Seed, ops: &[Op], f: &Finding, n: u64, plan: Option<&Plan>) {
    let slug: String = format!("{}-{}", f.0, f.1)
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .take(80)
        .collect();
    let dir = cfg.out.join(slug);
    let _ = std::fs::create_dir_all(&dir);
    let ext = seed.path.extension().unwrap().to_string_lossy().to_string();
    let base = format!("{}-{n}", seed.name);
    let _ = std::fs::write(dir.join(format!("{base}.{ext}")), apply(&seed.bytes, ops));
    let ops_s: Vec<String> = ops.iter().map(|o| o.to_string()).collect();
    let _ = std::fs::write(
        dir.join(format!("{base}.txt")),
        format!(
            "kind: {}\nsignature: {}\nseed: {}\nops: {}\nplan: {:?}\n{}\n",
            f.0,
            f.1,
            seed.path.display(),
            ops_s.join(" "),
            plan,
            f.2
        ),
    );
}

fn worker(
    cfg: Arc<Cfg>,
    seeds: Arc<Vec<Seed>>,
    stats: Arc<Mutex<Stats>>,
    mut rng: Rng,
    deadline: Instant,
    id: usize,
    counter: Arc<AtomicU64>,
) {
    let work = std::env::temp_dir().join(format!("pointsieve-fuzz-{}-w{id}", std::process::id()));
    let _ = std::fs::remove_dir_all(&work);
    std::fs::create_dir_all(&work).unwrap();
    while Instant::now() < deadline {
        let _ = std::fs::create_dir_all(&work);
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            one_iteration(&cfg, &seeds, &stats, &mut rng, &work, &counter)
        }));
        if r.is_err() {
            eprintln!("worker {id}: iteration failed (harness error), continuing");
            std::thread::sleep(Duration::from_secs(1));
        }
    }
    let _ = std::fs::remove_dir_all(&work);
}

fn one_iteration(
    cfg: &Cfg,
    seeds: &[Seed],
    stats: &Mutex<Stats>,
    rng: &mut Rng,
    work: &Path,
    counter: &AtomicU64,
) {
    {
        let k = counter.fetch_add(1, Ordering::Relaxed);
        let seed = &seeds[(k % seeds.len() as u64) as usize];
        let ops = mutation(rng, &seed.bytes, &seed.layout);
        let small = seed.bytes.len() < 200_000;
        let bin_mode = cfg.bin_every > 0
            && small
            && (seed.layout.ply || (k / seeds.len() as u64) % cfg.bin_every == 0);
        // A share of binary-mode inputs unmutated: the seed itself under a random plan,
        // so that every output mode and format (and the re-run on score outputs) is
        // exercised on valid input too, not only on the mutants that still parse.
        let ops = if bin_mode && rng.chance(cfg.clean_pct) {
            Vec::new()
        } else {
            ops
        };
        let plan = bin_mode.then(|| pick_plan(rng, cfg.default_pct));
        let (found, lib_ok, tally) = check(cfg, work, seed, &ops, plan.as_ref());
        let kind = kind_of(&seed.bytes);
        {
            let mut s = stats.lock().unwrap();
            s.inputs += 1;
            s.lib_runs += 1;
            *s.per_seed.entry(seed.name.clone()).or_default() += 1;
            if lib_ok {
                s.lib_ok += 1
            } else {
                s.lib_err += 1
            }
            *s.counts.entry(format!("{kind} inputs")).or_default() += 1;
            if ops.is_empty() {
                *s.counts
                    .entry(format!("{kind} inputs unmutated"))
                    .or_default() += 1;
            }
            *s.counts
                .entry(format!(
                    "{kind} lib {}",
                    if lib_ok { "ok" } else { "error" }
                ))
                .or_default() += 1;
            if plan.is_some() {
                s.bin_runs += 1;
                if tally.iter().any(|t| t == "denoise exit 0") {
                    s.bin_ok += 1
                } else {
                    s.bin_err += 1
                }
            }
            for t in tally {
                // Per kind: outcomes without the mode/extension; all kinds: everything.
                let coarse = if t.contains(" wrote ")
                    || t.contains(" reopened ")
                    || t.contains(" laspy ok ")
                {
                    t.rsplit_once(' ').map_or(t.clone(), |(a, _)| a.to_string())
                } else if t.split(' ').count() == 4 {
                    String::new()
                } else {
                    t.clone()
                };
                if !coarse.is_empty() {
                    *s.counts.entry(format!("{kind} {coarse}")).or_default() += 1;
                }
                *s.counts.entry(format!("all {t}")).or_default() += 1;
            }
        }
        for f in found {
            let key = (f.0.clone(), f.1.clone());
            let new = {
                let mut s = stats.lock().unwrap();
                let e = s.findings.entry(key.clone()).or_insert((
                    0,
                    String::new(),
                    Vec::new(),
                    String::new(),
                ));
                e.0 += 1;
                e.0 == 1
            };
            let n = stats.lock().unwrap().findings[&key].0;
            if new {
                let min = minimise(cfg, work, seed, &ops, &f, plan.as_ref());
                let ops_s: Vec<String> = min.iter().map(|o| o.to_string()).collect();
                eprintln!(
                    "NEW [{}] {}\n    seed {} ops {}\n    plan {:?}\n    {}",
                    f.0,
                    f.1,
                    seed.name,
                    ops_s.join(" "),
                    plan,
                    f.2.lines().take(6).collect::<Vec<_>>().join("\n    ")
                );
                save(cfg, seed, &min, &f, n, plan.as_ref());
                let mut s = stats.lock().unwrap();
                let e = s.findings.get_mut(&key).unwrap();
                e.1 = seed.name.clone();
                e.2 = min;
                e.3 = f.2.clone();
            } else if n <= 3 {
                save(cfg, seed, &ops, &f, n, plan.as_ref());
            }
        }
    }
}

fn summary(s: &Stats, secs: f64) -> String {
    let mut o = format!(
        "{:.0}s: {} inputs ({:.1}/s); library runs {} (ok {}, error {}); binary runs {} (exit 0 {}, nonzero {}); {} distinct findings\n",
        secs,
        s.inputs,
        s.inputs as f64 / secs.max(1e-9),
        s.lib_runs,
        s.lib_ok,
        s.lib_err,
        s.bin_runs,
        s.bin_ok,
        s.bin_err,
        s.findings.len()
    );
    for (seed, n) in &s.per_seed {
        o += &format!("  seed {seed}: {n}\n");
    }
    for (k, n) in &s.counts {
        o += &format!("  {k}: {n}\n");
    }
    for ((k, sig), (n, seed, ops, _)) in &s.findings {
        let ops_s: Vec<String> = ops.iter().map(|o| o.to_string()).collect();
        o += &format!(
            "  [{k}] x{n} {sig}\n      e.g. {seed}: {}\n",
            ops_s.join(" ")
        );
    }
    o
}

fn fuzz(args: &[String]) -> i32 {
    let me = std::env::current_exe().unwrap();
    let mut seconds = 60u64;
    let mut jobs = 2usize;
    let mut rng_seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    let mut bin = me.parent().unwrap().join("pointsieve");
    let mut bin_every = 8;
    let mut out = PathBuf::from("/tmp/pointsieve-fuzz-out");
    let mut mem_mb = 4096;
    let mut timeout = 20u64;
    let mut default_pct = 15u64;
    let mut clean_pct = 15u64;
    let mut seed_paths = Vec::new();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut val = || it.next().expect("option value").clone();
        match a.as_str() {
            "--seconds" => seconds = val().parse().unwrap(),
            "--jobs" => jobs = val().parse().unwrap(),
            "--rng" => rng_seed = val().parse().unwrap(),
            "--bin" => bin = PathBuf::from(val()),
            "--bin-every" => bin_every = val().parse().unwrap(),
            "--out" => out = PathBuf::from(val()),
            "--mem-mb" => mem_mb = val().parse().unwrap(),
            "--timeout" => timeout = val().parse().unwrap(),
            "--default-pct" => default_pct = val().parse().unwrap(),
            "--clean-pct" => clean_pct = val().parse().unwrap(),
            s => seed_paths.push(PathBuf::from(s)),
        }
    }
    if seed_paths.is_empty() {
        eprintln!("no seeds given: use `mutate seeds DIR` and pass DIR/*");
        return 2;
    }
    if bin_every > 0 && !bin.exists() {
        eprintln!(
            "{}: no such binary (use --bin or --bin-every 0)",
            bin.display()
        );
        return 2;
    }
    let seeds: Vec<Seed> = seed_paths
        .iter()
        .map(|p| {
            let bytes = std::fs::read(p).unwrap();
            Seed {
                name: p.file_name().unwrap().to_string_lossy().to_string(),
                layout: Layout::of(&bytes),
                path: p.clone(),
                bytes,
            }
        })
        .collect();
    for s in &seeds {
        eprintln!(
            "seed {}: {} bytes, LAS 1.{}, {} points, {}{} VLRs, {} chunks",
            s.name,
            s.bytes.len(),
            s.layout.minor,
            s.layout.count,
            if s.layout.compressed { "LAZ, " } else { "" },
            s.layout.vlrs.len(),
            s.layout.chunk_starts.len()
        );
    }
    eprintln!(
        "rng seed {rng_seed}, {jobs} jobs, {seconds} s, findings in {}",
        out.display()
    );
    std::fs::create_dir_all(&out).unwrap();
    let cfg = Arc::new(Cfg {
        me,
        bin,
        bin_every,
        mem_mb,
        timeout: Duration::from_secs(timeout),
        out: out.clone(),
        python: std::env::var_os("POINTSIEVE_PYTHON").map(PathBuf::from),
        default_pct,
        clean_pct,
    });
    eprintln!(
        "laspy check: {}",
        cfg.python
            .as_ref()
            .map_or("off (POINTSIEVE_PYTHON unset)".into(), |p| p
                .display()
                .to_string())
    );
    let seeds = Arc::new(seeds);
    let stats = Arc::new(Mutex::new(Stats::default()));
    let t0 = Instant::now();
    let deadline = t0 + Duration::from_secs(seconds);
    let counter = Arc::new(AtomicU64::new(0));
    let mut rng = Rng(rng_seed);
    let handles: Vec<_> = (0..jobs)
        .map(|j| {
            let (cfg, seeds, stats, counter) =
                (cfg.clone(), seeds.clone(), stats.clone(), counter.clone());
            let r = Rng(rng.next());
            std::thread::spawn(move || worker(cfg, seeds, stats, r, deadline, j, counter))
        })
        .collect();
    let mut last = Instant::now();
    while Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(500));
        if last.elapsed() > Duration::from_secs(60) {
            last = Instant::now();
            let s = stats.lock().unwrap();
            eprintln!("... {} inputs, {} findings", s.inputs, s.findings.len());
        }
    }
    for h in handles {
        h.join().unwrap();
    }
    let s = stats.lock().unwrap();
    let text = summary(&s, t0.elapsed().as_secs_f64());
    print!("{text}");
    let _ = std::fs::write(out.join(format!("summary-{rng_seed}.txt")), &text);
    0
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let code = match args.first().map(|s| s.as_str()) {
        Some("one") => child_one(Path::new(&args[1])),
        Some("seeds") => {
            let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/data");
            let dir = Path::new(&args[1]);
            for p in make_seeds(dir, &data) {
                println!("{}", p.display());
            }
            // `--ply-corpus DIR`: small real PLYs (trimesh's test models) as seeds too.
            if args.get(2).map(|s| s.as_str()) == Some("--ply-corpus") {
                let corpus = Path::new(&args[3]);
                for name in TRIMESH_SEEDS {
                    let src = corpus.join(name);
                    if !src.exists() {
                        eprintln!("{}: missing, skipped", src.display());
                        continue;
                    }
                    let p = dir.join(format!("trimesh_{}", name.trim_start_matches("models__")));
                    let _ = std::fs::remove_file(&p);
                    std::fs::copy(&src, &p).unwrap();
                    println!("{}", p.display());
                }
            }
            0
        }
        Some("replay") => {
            let seed = std::fs::read(&args[1]).unwrap();
            let ops: Vec<Op> = args[2..]
                .iter()
                .flat_map(|s| s.split_whitespace())
                .map(|s| Op::parse(s).unwrap_or_else(|| panic!("bad op {s}")))
                .collect();
            std::io::stdout().write_all(&apply(&seed, &ops)).unwrap();
            0
        }
        Some("run") => fuzz(&args[1..]),
        _ => {
            eprintln!(
                "usage: mutate seeds DIR | run [options] SEED... | one FILE | replay SEED OPS..."
            );
            2
        }
    };
    std::process::exit(code);
}
