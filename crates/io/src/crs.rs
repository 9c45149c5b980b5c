//! The coordinate reference system a LAS file declares (its WKT or GeoTIFF-keys VLR),
//! in words, and whether several inputs agree on it.

use crate::Source;
use crate::las::LasInput;
use std::path::PathBuf;

/// Record id of the OGC WKT CRS record (VLR or EVLR).
pub const WKT: u16 = 2112;
/// Record id of the GeoTIFF GeoKeyDirectoryTag record.
pub const GEOKEYS: u16 = 34735;

/// The `LASF_Projection` record `record_id` of a file ([`WKT`], [`GEOKEYS`]), among its
/// VLRs and EVLRs.
pub fn projection(input: &LasInput, record_id: u16) -> Option<&crate::las::Vlr> {
    input
        .vlrs
        .iter()
        .chain(&input.evlrs)
        .find(|v| v.user_id == "LASF_Projection" && v.record_id == record_id)
}

/// The CRS of a file: the WKT VLR if present, else an EPSG code from the GeoTIFF keys.
pub fn describe(input: &LasInput) -> Option<String> {
    if let Some(v) = projection(input, WKT) {
        let wkt = String::from_utf8_lossy(v.payload())
            .trim_end_matches('\0')
            .to_string();
        let name = wkt.split('"').nth(1).unwrap_or("").to_string();
        let epsg = top_level_epsg(&wkt);
        return Some(match epsg {
            Some(e) => format!("{name} (EPSG:{e}, WKT)"),
            None => format!("{name} (WKT)"),
        });
    }
    let keys = input
        .vlrs
        .iter()
        .find(|v| v.user_id == "LASF_Projection" && v.record_id == 34735)?;
    let p = keys.payload();
    let u16_at = |o: usize| p.get(o..o + 2).map(|b| u16::from_le_bytes([b[0], b[1]]));
    let n = u16_at(6)? as usize;
    for k in 0..n {
        let o = 8 + 8 * k;
        let (id, loc, val) = (u16_at(o)?, u16_at(o + 2)?, u16_at(o + 6)?);
        if loc == 0 && (id == 3072 || id == 2048) && val != 32767 {
            let what = if id == 3072 {
                "projected"
            } else {
                "geographic"
            };
            return Some(format!("EPSG:{val} ({what}, GeoTIFF keys)"));
        }
    }
    Some("GeoTIFF keys without an EPSG code".into())
}

/// The EPSG code of the top-level WKT element (AUTHORITY or ID directly inside it, not
/// the one of a unit or datum nested deeper).
fn top_level_epsg(wkt: &str) -> Option<String> {
    let b = wkt.as_bytes();
    let mut depth = 0usize;
    for i in 0..b.len() {
        match b[i] {
            b'[' | b'(' => depth += 1,
            b']' | b')' => depth = depth.saturating_sub(1),
            _ => {}
        }
        if depth == 1
            && let Some(rest) = wkt.get(i..)
        {
            for tag in ["AUTHORITY[\"EPSG\",", "ID[\"EPSG\","] {
                if let Some(r) = rest.strip_prefix(tag) {
                    let code: String = r
                        .trim_start_matches('"')
                        .chars()
                        .take_while(|c| c.is_ascii_digit())
                        .collect();
                    if !code.is_empty() {
                        return Some(code);
                    }
                }
            }
        }
    }
    None
}

/// What two CRS descriptions are compared by: the EPSG code if there is one, else the
/// whole description.
fn key(c: &str) -> String {
    match c.find("EPSG:") {
        Some(i) => c[i..]
            .chars()
            .take_while(|ch| *ch != ',' && *ch != ')' && *ch != ' ')
            .collect(),
        None => c.to_string(),
    }
}

/// Two inputs that declare different CRSs.
#[derive(Debug, Clone, PartialEq)]
pub struct Mismatch {
    /// The first input that declares a CRS.
    pub first: PathBuf,
    /// Its CRS ([`describe`]).
    pub first_crs: String,
    /// The first input whose CRS differs from it.
    pub other: PathBuf,
    /// Its CRS.
    pub other_crs: String,
}

/// The first pair of inputs whose CRSs differ (inputs without one are not compared;
/// CRSs with EPSG codes are compared by code).
pub fn mismatch(inputs: &[Source]) -> Option<Mismatch> {
    let mut first: Option<(&Source, String)> = None;
    for i in inputs {
        let Source::Las(l) = i else { continue };
        let Some(c) = describe(l) else { continue };
        match &first {
            None => first = Some((i, c)),
            Some((f, fc)) if key(fc) != key(&c) => {
                return Some(Mismatch {
                    first: f.path().to_path_buf(),
                    first_crs: fc.clone(),
                    other: i.path().to_path_buf(),
                    other_crs: c,
                });
            }
            Some(_) => {}
        }
    }
    None
}
