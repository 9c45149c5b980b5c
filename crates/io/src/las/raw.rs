//! The raw layer: the public header block and the VLR/EVLR headers by named field
//! (LAS 1.4 R15, tables 3, 7 and 10), read and patched in place. Every byte offset of
//! the format is written once, here; the typed layer above (`Header`, `Vlr`) and the
//! writers use these names.

/// Byte offsets of the public header block's fields. The block is 227 bytes in LAS
/// 1.0–1.2; 1.3 adds the waveform start (235 bytes), 1.4 the EVLRs and the 64-bit
/// counts (375 bytes).
pub mod at {
    /// "LASF".
    pub const SIGNATURE: usize = 0;
    /// File source id (u16).
    pub const FILE_SOURCE_ID: usize = 4;
    /// Global encoding bits (u16).
    pub const GLOBAL_ENCODING: usize = 6;
    /// Project GUID (16 bytes).
    pub const GUID: usize = 8;
    /// Version major (u8).
    pub const VERSION_MAJOR: usize = 24;
    /// Version minor (u8).
    pub const VERSION_MINOR: usize = 25;
    /// System identifier (32 bytes).
    pub const SYSTEM_ID: usize = 26;
    /// Generating software (32 bytes).
    pub const SOFTWARE: usize = 58;
    /// Header size (u16).
    pub const HEADER_SIZE: usize = 94;
    /// Offset to the point data (u32).
    pub const OFFSET_TO_POINTS: usize = 96;
    /// Number of VLRs (u32).
    pub const NUM_VLRS: usize = 100;
    /// Point data format (u8; the top two bits mark LAZ).
    pub const FORMAT: usize = 104;
    /// Point record length (u16).
    pub const RECORD_LEN: usize = 105;
    /// Legacy point count (u32).
    pub const LEGACY_COUNT: usize = 107;
    /// Legacy counts by return 1–5 (5 × u32).
    pub const LEGACY_BY_RETURN: usize = 111;
    /// Scale factors x, y, z (3 × f64).
    pub const SCALE: usize = 131;
    /// Offsets x, y, z (3 × f64).
    pub const OFFSET: usize = 155;
    /// Bounds as max x, min x, max y, min y, max z, min z (6 × f64).
    pub const BOUNDS: usize = 179;
    /// Start of the waveform data packet record (u64, LAS 1.3+).
    pub const WAVEFORM_START: usize = 227;
    /// Start of the first EVLR (u64, LAS 1.4).
    pub const EVLR_START: usize = 235;
    /// Number of EVLRs (u32, LAS 1.4).
    pub const NUM_EVLRS: usize = 243;
    /// 64-bit point count (u64, LAS 1.4).
    pub const COUNT: usize = 247;
    /// 64-bit counts by return 1–15 (15 × u64, LAS 1.4).
    pub const BY_RETURN: usize = 255;
}

/// Bytes of the public header block a reader needs before it knows the version.
pub const MIN_HEADER: usize = 227;

/// The smallest header block of LAS 1.`minor`.
pub fn header_size_for(minor: u8) -> usize {
    match minor {
        0..=2 => 227,
        3 => 235,
        _ => 375,
    }
}

/// Bytes of a VLR header; an EVLR's is [`EVLR_HEADER`].
pub const VLR_HEADER: usize = 54;
/// Bytes of an EVLR header.
pub const EVLR_HEADER: usize = 60;
/// Offset of the user id (16 bytes) in a VLR or EVLR header.
pub const VLR_USER_ID: usize = 2;
/// Offset of the record id (u16) in a VLR or EVLR header.
pub const VLR_RECORD_ID: usize = 18;
/// Offset of the payload length (u16 in a VLR, u64 in an EVLR).
pub const VLR_LENGTH: usize = 20;
/// Offset of the description (32 bytes) in a VLR header.
pub const VLR_DESCRIPTION: usize = 22;
/// Offset of the description (32 bytes) in an EVLR header.
pub const EVLR_DESCRIPTION: usize = 28;

/// Little-endian reads at a byte offset; the caller has checked the length.
pub fn u16_at(b: &[u8], o: usize) -> u16 {
    u16::from_le_bytes([b[o], b[o + 1]])
}
/// See [`u16_at`].
pub fn u32_at(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes(b[o..o + 4].try_into().unwrap())
}
/// See [`u16_at`].
pub fn u64_at(b: &[u8], o: usize) -> u64 {
    u64::from_le_bytes(b[o..o + 8].try_into().unwrap())
}
/// See [`u16_at`].
pub fn f64_at(b: &[u8], o: usize) -> f64 {
    f64::from_le_bytes(b[o..o + 8].try_into().unwrap())
}
/// Three f64 (x, y, z) from `o`.
pub fn xyz_at(b: &[u8], o: usize) -> [f64; 3] {
    [f64_at(b, o), f64_at(b, o + 8), f64_at(b, o + 16)]
}

/// Writes `v`'s little-endian bytes at `o`.
pub fn put(b: &mut [u8], o: usize, v: &[u8]) {
    b[o..o + v.len()].copy_from_slice(v);
}

/// Writes three f64 (x, y, z) from `o`.
pub fn put_xyz(b: &mut [u8], o: usize, v: [f64; 3]) {
    for (a, x) in v.iter().enumerate() {
        put(b, o + 8 * a, &x.to_le_bytes());
    }
}

/// The header's bounds as (min, max).
pub fn bounds(b: &[u8]) -> ([f64; 3], [f64; 3]) {
    let f = |a: usize, hi: bool| f64_at(b, at::BOUNDS + 16 * a + if hi { 0 } else { 8 });
    (
        [0, 1, 2].map(|a| f(a, false)),
        [0, 1, 2].map(|a| f(a, true)),
    )
}

/// Writes bounds (min, max) in the header's max-before-min order.
pub fn put_bounds(b: &mut [u8], min: [f64; 3], max: [f64; 3]) {
    for a in 0..3 {
        put(b, at::BOUNDS + 16 * a, &max[a].to_le_bytes());
        put(b, at::BOUNDS + 16 * a + 8, &min[a].to_le_bytes());
    }
}

/// Copies `text` into a fixed-size, zero-padded field at `o` of `len` bytes (cut to fit).
pub fn put_text(b: &mut [u8], o: usize, len: usize, text: &str) {
    let n = text.len().min(len);
    b[o..o + n].copy_from_slice(&text.as_bytes()[..n]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_round_trip_in_max_min_order() {
        let mut b = vec![0u8; 227];
        put_bounds(&mut b, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0]);
        // The format stores max x first, then min x.
        assert_eq!(f64_at(&b, 179), 4.0);
        assert_eq!(f64_at(&b, 187), 1.0);
        assert_eq!(f64_at(&b, 219), 3.0);
        assert_eq!(bounds(&b), ([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]));
    }

    #[test]
    fn header_sizes_by_version() {
        assert_eq!(header_size_for(2), 227);
        assert_eq!(header_size_for(3), at::EVLR_START);
        assert_eq!(header_size_for(4), at::BY_RETURN + 15 * 8);
    }
}
