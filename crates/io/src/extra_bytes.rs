//! LAS extra bytes (LAS 1.4 R15 §2.7): the data-type codes, the 192-byte descriptors of
//! the `LASF_Spec`/4 VLR, and where each described field lies in a record.
//!
//! This is meant to be the one place for the type codes. `las.rs` still spells two of
//! them as literals (`extra_bytes_descriptor(0, n, "undocumented", ..)`, type 0 with the
//! size in `options`); they are left there because another change owns that file.

use crate::las::{self, LasInput, Vlr};
use crate::output::{Setting, Spell};

/// Type 0: `options` bytes without a documented type.
pub const UNDOCUMENTED: u8 = 0;
/// Type 1: unsigned char.
pub const U8: u8 = 1;
/// Type 2: char.
pub const I8: u8 = 2;
/// Type 3: unsigned short.
pub const U16: u8 = 3;
/// Type 4: short.
pub const I16: u8 = 4;
/// Type 5: unsigned long.
pub const U32: u8 = 5;
/// Type 6: long.
pub const I32: u8 = 6;
/// Type 7: unsigned long long.
pub const U64: u8 = 7;
/// Type 8: long long.
pub const I64: u8 = 8;
/// Type 9: float.
pub const F32: u8 = 9;
/// Type 10: double.
pub const F64: u8 = 10;

/// The name of `pointsieve`'s score field (f32, the last score of the point).
pub const SIEVE_SHIFT: &str = "sieve_shift";
/// The name of `pointsieve`'s pass field (u8, the pass that removed the point, 0 kept).
pub const SIEVE_PASS: &str = "sieve_pass";

/// Bytes of one value of a type code (types 11–30, deprecated arrays of 2 and 3, count
/// their elements); `None` for reserved codes.
pub fn type_size(code: u8, options: u8) -> Option<usize> {
    let base = |c: u8| -> usize {
        match c {
            1 | 2 => 1,
            3 | 4 => 2,
            5 | 6 | 9 => 4,
            _ => 8,
        }
    };
    match code {
        UNDOCUMENTED => Some(options as usize),
        1..=10 => Some(base(code)),
        11..=20 => Some(2 * base(code - 10)),
        21..=30 => Some(3 * base(code - 20)),
        _ => None,
    }
}

/// The short name of a type code, as `info` prints it.
pub fn type_name(code: u8, options: u8) -> String {
    match code {
        UNDOCUMENTED => format!("{options} undocumented bytes"),
        U8 => "u8".into(),
        I8 => "i8".into(),
        U16 => "u16".into(),
        I16 => "i16".into(),
        U32 => "u32".into(),
        I32 => "i32".into(),
        U64 => "u64".into(),
        I64 => "i64".into(),
        F32 => "f32".into(),
        F64 => "f64".into(),
        t => format!("type {t}"),
    }
}

/// One described field.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Field {
    /// Its name (up to 32 bytes).
    pub name: String,
    /// Its type code.
    pub code: u8,
    /// Its options byte (the size for type 0).
    pub options: u8,
    /// Byte offset inside the extra bytes of a record (after the point format's fields).
    pub offset: usize,
    /// Its size in bytes (`None` for a reserved type code: later offsets are unknown).
    pub size: Option<usize>,
}

/// Whether a VLR is an extra-bytes VLR.
pub fn is_extra_bytes(v: &Vlr) -> bool {
    v.user_id == "LASF_Spec" && v.record_id == 4
}

/// The fields the file's extra-bytes VLRs describe, in order (several VLRs are read as
/// one list, as [`las::vlrs_with_extra_bytes`] merges them).
pub fn fields(input: &LasInput) -> Vec<Field> {
    let mut out = Vec::new();
    let mut offset = Some(0usize);
    for v in input.vlrs.iter().filter(|v| is_extra_bytes(v)) {
        for d in v.payload().chunks_exact(192) {
            let name = String::from_utf8_lossy(&d[4..36])
                .trim_end_matches('\0')
                .to_string();
            let size = type_size(d[2], d[3]);
            out.push(Field {
                name,
                code: d[2],
                options: d[3],
                offset: offset.unwrap_or(usize::MAX),
                size,
            });
            offset = match (offset, size) {
                (Some(o), Some(s)) => Some(o + s),
                _ => None,
            };
        }
    }
    out
}

/// The two score fields `--mode score` writes.
pub fn score_descriptors() -> [[u8; 192]; 2] {
    [
        las::extra_bytes_descriptor(F32, 0, SIEVE_SHIFT, "pointsieve score"),
        las::extra_bytes_descriptor(U8, 0, SIEVE_PASS, "pass that removed it, 0 kept"),
    ]
}

/// Where an earlier run's `sieve_shift` (f32) and `sieve_pass` (u8) lie in a record
/// (byte offsets from the record's start).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScoreAt {
    /// Offset of `sieve_shift`.
    pub shift: usize,
    /// Offset of `sieve_pass`.
    pub pass: usize,
}

/// The score fields of an input written by an earlier `--mode score` run: `Ok(None)` if
/// it has neither; an error message if it has one of them, or either with another type
/// or outside the record (they cannot be updated in place).
pub fn score_fields(input: &LasInput, spell: Spell) -> Result<Option<ScoreAt>, String> {
    let fs = fields(input);
    let by = |n: &str| fs.iter().find(|f| f.name == n);
    let (s, p) = (by(SIEVE_SHIFT), by(SIEVE_PASS));
    if s.is_none() && p.is_none() {
        return Ok(None);
    }
    let base = input.header.record_len as usize - input.header.extra_bytes() as usize;
    let rl = input.header.record_len as usize;
    let fits = |f: &Field, code: u8, size: usize| {
        f.code == code && f.size == Some(size) && base + f.offset + size <= rl
    };
    match (s, p) {
        (Some(s), Some(p)) if fits(s, F32, 4) && fits(p, U8, 1) => Ok(Some(ScoreAt {
            shift: base + s.offset,
            pass: base + p.offset,
        })),
        _ => Err(format!(
            "the extra bytes describe {} but not as an earlier {} score wrote them \
             ({SIEVE_SHIFT} f32 and {SIEVE_PASS} u8 inside the record): they cannot be \
             updated in place",
            fs.iter()
                .filter(|f| f.name == SIEVE_SHIFT || f.name == SIEVE_PASS)
                .map(|f| format!("{} ({})", f.name, type_name(f.code, f.options)))
                .collect::<Vec<_>>()
                .join(" and "),
            spell(Setting::Mode)
        )),
    }
}
