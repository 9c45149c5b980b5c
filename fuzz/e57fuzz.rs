//! E57 seeds and mutations for `mutate`: seeds written with the `e57` crate (two scans with
//! poses, intensity, colour and invalid records; a spherical scan of scaled integers on a
//! grid), structure-aware edits of the 48-byte header and of the XML section, bytes of the
//! binary sections, truncations, and the page checksums recomputed afterwards (`Op::Crc`)
//! so that most mutants get past the CRC check into the parsers.

use super::{Op, Rng};
use e57::{
    E57Writer, IndexBounds, Quaternion, Record, RecordDataType, RecordName, RecordValue, Transform,
    Translation,
};
use std::path::{Path, PathBuf};

/// E57 pages: 1020 bytes of data and a CRC-32C (big-endian).
const PAGE: usize = 1024;

/// CRC-32C (Castagnoli), reflected, as E57 pages carry it.
fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0x82F6_3B78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// Recomputes the checksum of every whole page.
pub fn fix_crc(b: &mut [u8]) {
    for page in b.chunks_exact_mut(PAGE) {
        let c = crc32c(&page[..PAGE - 4]);
        page[PAGE - 4..].copy_from_slice(&c.to_be_bytes());
    }
}

/// Logical offset (checksums skipped) to physical offset.
fn physical(logical: usize) -> usize {
    logical / (PAGE - 4) * PAGE + logical % (PAGE - 4)
}

fn rd64(b: &[u8], at: usize) -> u64 {
    b.get(at..at + 8)
        .map_or(0, |s| u64::from_le_bytes(s.try_into().unwrap()))
}

/// One mutation of an E57 seed.
pub fn one_op(r: &mut Rng, b: &[u8]) -> Op {
    let len = b.len();
    let xml = rd64(b, 24) as usize; // xmlPhysicalOffset
    let xml_len = rd64(b, 32) as usize; // xmlLogicalLength
    let pick = r.below(100);
    if pick < 15 {
        // A header field: version, file length, XML offset/length, page size.
        let at = [8usize, 12, 16, 24, 32, 40][r.below(6) as usize];
        let w = if at < 16 { 4 } else { 8 };
        let cur = rd64(b, at);
        let v: u64 = match r.below(9) {
            0 => 0,
            1 => 1,
            2 => u64::MAX,
            3 => cur.wrapping_add(1),
            4 => cur.wrapping_sub(1),
            5 => cur.wrapping_mul(2),
            6 => len as u64,
            7 => 1 << r.below(63),
            _ => r.next(),
        };
        return Op::Set(at, v.to_le_bytes()[..w].to_vec());
    }
    if pick < 55 && xml > 0 && xml < len {
        // A number or a word of the XML: digits replaced, a byte changed.
        let at = physical(physical_to_logical(xml) + r.range(0, xml_len.max(1)));
        let at = at.min(len.saturating_sub(1));
        let v: Vec<u8> = match r.below(5) {
            0 => b"-1".to_vec(),
            1 => b"99999999999999999999".to_vec(),
            2 => b"0".to_vec(),
            3 => b"1e308".to_vec(),
            _ => vec![b"<>\"/=x9 "[r.below(8) as usize]],
        };
        return Op::Set(at, v);
    }
    if pick < 80 {
        // Bytes of the binary sections (before the XML).
        let at = r.range(48, xml.clamp(49, len.max(49)));
        return match r.below(3) {
            0 => Op::Xor(at, 1 << r.below(8)),
            1 => Op::Set(at, vec![0xff; r.range(1, 9)]),
            _ => {
                let n = r.range(1, 9);
                Op::Set(at, r.bytes(n))
            }
        };
    }
    if pick < 92 {
        return Op::Truncate(r.range(0, len));
    }
    Op::Delete(r.range(48, len.max(49)), r.range(1, 64))
}

fn physical_to_logical(p: usize) -> usize {
    p / PAGE * (PAGE - 4) + (p % PAGE).min(PAGE - 4)
}

/// A mutation list for an E57 seed: 1–2 ops, then (80 %) the checksums recomputed.
pub fn mutation(r: &mut Rng, b: &[u8]) -> Vec<Op> {
    let mut ops: Vec<Op> = (0..r.range(1, 3)).map(|_| one_op(r, b)).collect();
    if r.chance(80) {
        ops.push(Op::Crc);
    }
    ops
}

/// Writes the E57 seeds into `dir`.
pub fn seeds(dir: &Path) -> Vec<PathBuf> {
    let a = dir.join("e57_two_scans.e57");
    let _ = std::fs::remove_file(&a);
    let mut w = E57Writer::from_file(&a, "seed-a").unwrap();
    for s in 0..2u32 {
        let proto = vec![
            Record::CARTESIAN_X_F64,
            Record::CARTESIAN_Y_F64,
            Record::CARTESIAN_Z_F32,
            Record::CARTESIAN_INVALID_STATE,
            Record::INTENSITY_U16,
            Record::COLOR_RED_U8,
            Record::COLOR_GREEN_U8,
            Record::COLOR_BLUE_U8,
        ];
        let mut pc = w.add_pointcloud(&format!("scan-{s}"), proto).unwrap();
        pc.set_name(Some(format!("station {s}")));
        pc.set_transform(Some(Transform {
            rotation: Quaternion {
                w: 0.0,
                x: 0.0,
                y: s as f64,
                z: 1.0 - s as f64,
            },
            translation: Translation {
                x: 10.0 * s as f64,
                y: 3.0,
                z: -1.0,
            },
        }));
        for i in 0..1500u32 {
            let (x, y) = ((i % 50) as f64 * 0.05, (i / 50) as f64 * 0.05);
            let z = if i % 97 == 0 {
                2.5
            } else {
                0.1 * (x + y).sin()
            };
            pc.add_point(vec![
                RecordValue::Double(x),
                RecordValue::Double(y),
                RecordValue::Single(z as f32),
                RecordValue::Integer(if i % 61 == 0 { 2 } else { 0 }),
                RecordValue::Integer((i * 37 % 65536) as i64),
                RecordValue::Integer((i % 256) as i64),
                RecordValue::Integer((i * 3 % 256) as i64),
                RecordValue::Integer((i * 7 % 256) as i64),
            ])
            .unwrap();
        }
        pc.finalize().unwrap();
    }
    w.finalize().unwrap();
    let b = dir.join("e57_spherical_grid.e57");
    let _ = std::fs::remove_file(&b);
    let mut w = E57Writer::from_file(&b, "seed-b").unwrap();
    let scaled = |name: RecordName, scale: f64| Record {
        name,
        data_type: RecordDataType::ScaledInteger {
            min: -4_000_000,
            max: 4_000_000,
            scale,
            offset: 0.0,
        },
    };
    let proto = vec![
        scaled(RecordName::SphericalRange, 1e-4),
        scaled(RecordName::SphericalAzimuth, 1e-6),
        scaled(RecordName::SphericalElevation, 1e-6),
        Record::SPHERICAL_INVALID_STATE,
        Record {
            name: RecordName::RowIndex,
            data_type: RecordDataType::Integer { min: 0, max: 39 },
        },
        Record {
            name: RecordName::ColumnIndex,
            data_type: RecordDataType::Integer { min: 0, max: 49 },
        },
    ];
    let mut pc = w.add_pointcloud("sph", proto).unwrap();
    for row in 0..40i64 {
        for col in 0..50i64 {
            let range =
                5.0 + 0.01 * col as f64 + if (row * 50 + col) % 83 == 0 { 1.5 } else { 0.0 };
            pc.add_point(vec![
                RecordValue::ScaledInteger((range / 1e-4).round() as i64),
                RecordValue::ScaledInteger(col * 20_000 - 500_000),
                RecordValue::ScaledInteger(row * 20_000 - 400_000),
                RecordValue::Integer(if (row + col) % 71 == 0 { 1 } else { 0 }),
                RecordValue::Integer(row),
                RecordValue::Integer(col),
            ])
            .unwrap();
        }
    }
    pc.set_index_bounds(Some(IndexBounds {
        row_min: Some(0),
        row_max: Some(39),
        column_min: Some(0),
        column_max: Some(49),
        ..Default::default()
    }));
    pc.finalize().unwrap();
    w.finalize().unwrap();
    vec![a, b]
}
