//! LAS files built byte by byte through the named offsets of `las::raw`: inputs the
//! writer would never make (gaps before the points, waveform packets, odd counts), and
//! valid files for the refusal cases to corrupt.

use super::{Lcg, at, put, raw};

/// What a crafted LAS file holds. `Crafted::new` gives a file without points or
/// records; set the fields, then take its `bytes`.
pub struct Crafted {
    /// LAS 1.`minor` (2, 3 or 4).
    pub minor: u8,
    /// Point format (0–10).
    pub fmt: u8,
    /// Scale of each axis.
    pub scale: [f64; 3],
    /// Offset of each axis.
    pub offset: [f64; 3],
    /// The records' integer coordinates; every record is return 1 of 1, class 1, its
    /// GPS time (where the format has one) its index.
    pub points: Vec<[i32; 3]>,
    /// Raw VLRs, in order ([`raw_vlr`]).
    pub vlrs: Vec<Vec<u8>>,
    /// Bytes between the last VLR and the points.
    pub gap: Vec<u8>,
    /// LAS 1.4 EVLRs after the points ([`raw_vlr`] with `extended`).
    pub evlrs: Vec<Vec<u8>>,
    /// LAS 1.3: the waveform data packet record after the points (global encoding bit 1).
    pub waveform13: Option<Vec<u8>>,
    /// LAS 1.4: the first EVLR is the waveform record (bit 1).
    pub waveform14: bool,
}

impl Crafted {
    /// LAS 1.`minor`, point format `fmt`, scale 0.001, offset 0, nothing else.
    pub fn new(minor: u8, fmt: u8) -> Crafted {
        Crafted {
            minor,
            fmt,
            scale: [0.001; 3],
            offset: [0.0; 3],
            points: Vec::new(),
            vlrs: Vec::new(),
            gap: Vec::new(),
            evlrs: Vec::new(),
            waveform13: None,
            waveform14: false,
        }
    }

    /// With `n` points of a noisy 30 m × 30 m plane, 1 % of them outliers 5–15 m above.
    pub fn plane(mut self, n: usize) -> Crafted {
        let mut r = Lcg(7);
        self.points = (0..n)
            .map(|i| {
                let (x, y) = (r.next() * 30.0, r.next() * 30.0);
                let z = if i % 100 == 7 {
                    5.0 + r.next() * 10.0
                } else {
                    0.01 * r.next()
                };
                let p = [x, y, z];
                [0, 1, 2].map(|a| ((p[a] - self.offset[a]) / self.scale[a]).round() as i32)
            })
            .collect();
        self
    }

    /// The file's bytes.
    pub fn bytes(&self) -> Vec<u8> {
        let mut out = self.header();
        for v in &self.vlrs {
            out.extend_from_slice(v);
        }
        out.extend_from_slice(&self.gap);
        let rl = self.record_len();
        for (i, p) in self.points.iter().enumerate() {
            out.extend_from_slice(&self.record(i, p, rl));
        }
        if let Some(w) = &self.waveform13 {
            let start = out.len() as u64;
            put(&mut out, at::WAVEFORM_START, &start.to_le_bytes());
            put(&mut out, at::GLOBAL_ENCODING, &2u16.to_le_bytes());
            out.extend_from_slice(w);
        }
        if !self.evlrs.is_empty() {
            let start = out.len() as u64;
            put(&mut out, at::EVLR_START, &start.to_le_bytes());
            let n = self.evlrs.len() as u32;
            put(&mut out, at::NUM_EVLRS, &n.to_le_bytes());
            if self.waveform14 {
                put(&mut out, at::WAVEFORM_START, &start.to_le_bytes());
                put(&mut out, at::GLOBAL_ENCODING, &2u16.to_le_bytes());
            }
            for e in &self.evlrs {
                out.extend_from_slice(e);
            }
        }
        out
    }

    fn record_len(&self) -> usize {
        pointsieve::io::las::FORMAT_SIZES[self.fmt as usize] as usize
    }

    /// The header block: counts, scales, offsets and the points' bounds.
    fn header(&self) -> Vec<u8> {
        let hs = raw::header_size_for(self.minor);
        let n = self.points.len();
        let mut h = vec![0u8; hs];
        put(&mut h, at::SIGNATURE, b"LASF");
        h[at::VERSION_MAJOR] = 1;
        h[at::VERSION_MINOR] = self.minor;
        put(&mut h, at::SYSTEM_ID, b"pointsieve test");
        put(&mut h, at::HEADER_SIZE, &(hs as u16).to_le_bytes());
        let vlr_bytes: usize = self.vlrs.iter().map(Vec::len).sum();
        let otp = (hs + vlr_bytes + self.gap.len()) as u32;
        put(&mut h, at::OFFSET_TO_POINTS, &otp.to_le_bytes());
        put(
            &mut h,
            at::NUM_VLRS,
            &(self.vlrs.len() as u32).to_le_bytes(),
        );
        h[at::FORMAT] = self.fmt;
        put(
            &mut h,
            at::RECORD_LEN,
            &(self.record_len() as u16).to_le_bytes(),
        );
        // LAS 1.4 formats 6–10 leave the legacy counts at 0.
        if !(self.minor >= 4 && self.fmt >= 6) {
            put(&mut h, at::LEGACY_COUNT, &(n as u32).to_le_bytes());
            put(&mut h, at::LEGACY_BY_RETURN, &(n as u32).to_le_bytes());
        }
        if self.minor >= 4 {
            put(&mut h, at::COUNT, &(n as u64).to_le_bytes());
            put(&mut h, at::BY_RETURN, &(n as u64).to_le_bytes());
        }
        for a in 0..3 {
            put(&mut h, at::SCALE + 8 * a, &self.scale[a].to_le_bytes());
            put(&mut h, at::OFFSET + 8 * a, &self.offset[a].to_le_bytes());
            let world = |v: i32| v as f64 * self.scale[a] + self.offset[a];
            let (lo, hi) = self
                .points
                .iter()
                .fold((f64::MAX, f64::MIN), |(lo, hi), p| {
                    (lo.min(world(p[a])), hi.max(world(p[a])))
                });
            let (lo, hi) = if n == 0 { (0.0, 0.0) } else { (lo, hi) };
            put(&mut h, at::BOUNDS + 16 * a, &hi.to_le_bytes());
            put(&mut h, at::BOUNDS + 8 + 16 * a, &lo.to_le_bytes());
        }
        h
    }

    /// Record `i`: return 1 of 1, class 1, GPS time `i` where the format has one.
    fn record(&self, i: usize, p: &[i32; 3], rl: usize) -> Vec<u8> {
        let mut r = vec![0u8; rl];
        for (a, v) in p.iter().enumerate() {
            put(&mut r, 4 * a, &v.to_le_bytes());
        }
        let gps = if self.fmt >= 6 {
            r[14] = 1 | (1 << 4);
            r[16] = 1;
            Some(22)
        } else {
            r[14] = 1 | (1 << 3);
            r[15] = 1;
            matches!(self.fmt, 1 | 3 | 4 | 5).then_some(20)
        };
        if let Some(g) = gps {
            put(&mut r, g, &(i as f64).to_le_bytes());
        }
        r
    }
}

/// A raw VLR (54-byte header) or, `extended`, EVLR (60-byte header).
pub fn raw_vlr(user: &str, id: u16, description: &str, payload: &[u8], extended: bool) -> Vec<u8> {
    let mut r = vec![
        0u8;
        if extended {
            raw::EVLR_HEADER
        } else {
            raw::VLR_HEADER
        }
    ];
    put(&mut r, raw::VLR_USER_ID, user.as_bytes());
    put(&mut r, raw::VLR_RECORD_ID, &id.to_le_bytes());
    if extended {
        let len = payload.len() as u64;
        put(&mut r, raw::VLR_LENGTH, &len.to_le_bytes());
        put(&mut r, raw::EVLR_DESCRIPTION, description.as_bytes());
    } else {
        let len = payload.len() as u16;
        put(&mut r, raw::VLR_LENGTH, &len.to_le_bytes());
        put(&mut r, raw::VLR_DESCRIPTION, description.as_bytes());
    }
    r.extend_from_slice(payload);
    r
}
