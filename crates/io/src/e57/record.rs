//! The normalised record an E57 point streams as: fixed layout, little-endian.
//!
//! ```text
//!  0..24  x, y, z   f64   world coordinates (the scan's pose applied)
//! 24..26  intensity u16   the scan's intensity limits mapped to 0..65535 (0 if none)
//! 26..32  r, g, b   u16   the scan's colour limits mapped to 0..65535 (0 if none)
//! 32..34  scan      u16   the scan's index in the file
//! 34      flags     u8    bit 0: has intensity, bit 1: has colour
//! ```

use e57::{CartesianCoordinate, Point};

/// Bytes of one normalised record.
pub const RECORD_LEN: usize = 35;

/// One valid E57 point as the run sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    /// World coordinates.
    pub xyz: [f64; 3],
    /// Intensity, 0..65535.
    pub intensity: u16,
    /// Colour, 0..65535 per channel.
    pub rgb: [u16; 3],
    /// The scan's index in its file.
    pub scan: u16,
    /// The point has an intensity.
    pub has_intensity: bool,
    /// The point has a colour.
    pub has_color: bool,
}

/// A value normalised to 0..1 as 0..65535.
#[inline]
fn to_u16(v: f32) -> u16 {
    (v as f64 * 65535.0).round().clamp(0.0, 65535.0) as u16
}

impl Record {
    /// The world coordinates of a point from the simple reader, `None` if it has none
    /// (invalid state 1 or 2 for cartesian and spherical alike).
    #[inline]
    pub fn world(p: &Point) -> Option<[f64; 3]> {
        match p.cartesian {
            CartesianCoordinate::Valid { x, y, z } => Some([x, y, z]),
            _ => None,
        }
    }

    /// The record of a point of scan `scan`, `None` if it has no coordinates.
    #[inline]
    pub fn of(p: &Point, scan: u16) -> Option<Record> {
        let xyz = Record::world(p)?;
        Some(Record {
            xyz,
            intensity: p.intensity.map_or(0, to_u16),
            rgb: p
                .color
                .as_ref()
                .map_or([0; 3], |c| [c.red, c.green, c.blue].map(to_u16)),
            scan,
            has_intensity: p.intensity.is_some(),
            has_color: p.color.is_some(),
        })
    }

    /// Appends the record's bytes to `buf`.
    #[inline]
    pub fn put(&self, buf: &mut Vec<u8>) {
        for v in self.xyz {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        buf.extend_from_slice(&self.intensity.to_le_bytes());
        for c in self.rgb {
            buf.extend_from_slice(&c.to_le_bytes());
        }
        buf.extend_from_slice(&self.scan.to_le_bytes());
        buf.push(self.has_intensity as u8 | (self.has_color as u8) << 1);
    }

    /// Reads a record back from its bytes (`rec.len() == RECORD_LEN`).
    #[inline]
    pub fn get(rec: &[u8]) -> Record {
        let f = |o: usize| f64::from_le_bytes(rec[o..o + 8].try_into().expect("8 bytes"));
        let u = |o: usize| u16::from_le_bytes([rec[o], rec[o + 1]]);
        Record {
            xyz: [f(0), f(8), f(16)],
            intensity: u(24),
            rgb: [u(26), u(28), u(30)],
            scan: u(32),
            has_intensity: rec[34] & 1 != 0,
            has_color: rec[34] & 2 != 0,
        }
    }

    /// World coordinates of a record's bytes, without decoding the rest.
    #[inline]
    pub fn xyz_of(rec: &[u8]) -> [f64; 3] {
        [0, 8, 16].map(|o| f64::from_le_bytes(rec[o..o + 8].try_into().expect("8 bytes")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_record_reads_back_as_written() {
        let r = Record {
            xyz: [1.5, -2.25, 1e6 + 0.125],
            intensity: 40000,
            rgb: [1, 65535, 300],
            scan: 7,
            has_intensity: true,
            has_color: false,
        };
        let mut buf = vec![];
        r.put(&mut buf);
        assert_eq!(buf.len(), RECORD_LEN);
        assert_eq!(Record::get(&buf), r);
        assert_eq!(Record::xyz_of(&buf), r.xyz);
    }
}
