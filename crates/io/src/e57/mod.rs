//! E57 (ASTM E2807) input: every scan of a file as one stream of normalised records in
//! world coordinates (each scan's pose applied, spherical records converted), with
//! intensity, colour and the scan's index. Points whose coordinates are invalid (the
//! invalid-state fields: no range, or no point at all) are skipped and counted.
//!
//! Decoding is the `e57` crate's (pure Rust; checksums of every page verified). The file is
//! read once when opened, to count the valid points and to find a truncated or corrupt file
//! before any work; its records then stream in blocks as often as the run asks.

mod record;

pub use record::{RECORD_LEN, Record};

use e57::{E57Reader, PointCloud, RecordName};
use pointsieve_core::{Error, Fault};
use std::path::{Path, PathBuf};

/// Points handed on per block.
const BLOCK_POINTS: usize = 64 * 1024;

/// What a scan of an E57 file holds, from its XML section and its records.
#[derive(Debug, Clone)]
pub struct Scan {
    /// The scan's name (or its GUID, or `scan N`).
    pub name: String,
    /// Records in the file, valid or not.
    pub records: u64,
    /// Records skipped: coordinates invalid (no range) or missing.
    pub invalid: u64,
    /// Rotation as a unit quaternion (w, x, y, z); identity when the scan has no pose.
    pub rotation: [f64; 4],
    /// Translation (x, y, z).
    pub translation: [f64; 3],
    /// Row and column counts of its grid, when the file gives row/column bounds.
    pub grid: Option<(u64, u64)>,
    /// The fields of its records (E57 names: `cartesianX`, `intensity`, ...).
    pub fields: Vec<String>,
    /// Records are spherical (range, azimuth, elevation) and no cartesian ones.
    pub spherical: bool,
    /// Has intensity.
    pub intensity: bool,
    /// Has colour.
    pub color: bool,
}

impl Scan {
    /// Valid points: what the run reads of this scan.
    pub fn points(&self) -> u64 {
        self.records - self.invalid
    }
}

/// An opened E57 file: its scans, counted.
pub struct E57Input {
    /// The file.
    pub path: PathBuf,
    /// Its scans in file order; a point's scan index is its place here.
    pub scans: Vec<Scan>,
    /// Valid points of every scan.
    pub count: u64,
    /// The file's coordinate metadata (a CRS in words), if it has one.
    pub coordinate_metadata: Option<String>,
    /// Notes for the user (invalid points skipped).
    pub notes: Vec<String>,
}

/// The first bytes of every E57 file.
pub const MAGIC: &[u8; 8] = b"ASTM-E57";

/// A message about an E57 file (the caller names the file).
fn msg(what: &str, e: e57::Error) -> String {
    format!("not a readable E57 file: {what}: {e}")
}

/// The kind of fault of a decoding error: what the crate does not implement is
/// unsupported, the rest (bad XML, failed page checksums, short pages) malformed.
fn fault_of(e: &e57::Error) -> Fault {
    match e {
        e57::Error::NotImplemented { .. } => Fault::Unsupported,
        _ => Fault::Malformed,
    }
}

impl E57Input {
    /// Opens `path` and reads every record once: counts valid and invalid points per scan,
    /// so that a truncated or corrupt file is refused here, before any work. The error
    /// names the file and its kind of fault.
    pub fn open(path: &Path) -> pointsieve_core::Result<E57Input> {
        let decode = |what: &str, e: e57::Error| Error::bad_as(path, fault_of(&e), msg(what, e));
        let mut r = E57Reader::from_file(path).map_err(|e| decode("header or XML", e))?;
        let clouds = r.pointclouds();
        if clouds.len() > u16::MAX as usize + 1 {
            return Err(Error::bad_as(
                path,
                Fault::Unsupported,
                format!(
                    "{} scans: at most 65536 fit a LAS point_source_id",
                    clouds.len()
                ),
            ));
        }
        let coordinate_metadata = r
            .coordinate_metadata()
            .map(str::to_string)
            .filter(|s| !s.trim().is_empty());
        let mut scans = Vec::with_capacity(clouds.len());
        for (i, pc) in clouds.iter().enumerate() {
            let mut s = describe(i, pc).map_err(|(fault, m)| Error::bad_as(path, fault, m))?;
            let mut it = reader_for(&mut r, pc).map_err(|e| decode(&s.name, e))?;
            for p in &mut it {
                let p = p.map_err(|e| decode(&format!("scan {} ({})", i, s.name), e))?;
                if Record::world(&p).is_none() {
                    s.invalid += 1;
                }
            }
            scans.push(s);
        }
        let count = scans.iter().map(Scan::points).sum();
        let invalid: u64 = scans.iter().map(|s| s.invalid).sum();
        let notes = if invalid > 0 {
            vec![format!(
                "{}: {invalid} invalid E57 points (no coordinates) skipped",
                path.display()
            )]
        } else {
            vec![]
        };
        Ok(E57Input {
            path: path.to_path_buf(),
            scans,
            count,
            coordinate_metadata,
            notes,
        })
    }

    /// Streams the valid points in order as [`Record`]s, `BLOCK_POINTS` at a time:
    /// `f(first_point, records)`. Errors of `f` come back as they are; a decoding error
    /// (the file changed since it was opened) is `bad(message)`.
    pub fn for_each_block<E>(
        &self,
        mut f: impl FnMut(u64, &[u8]) -> Result<(), E>,
        bad: impl Fn(String) -> E,
    ) -> Result<(), E> {
        let mut r = E57Reader::from_file(&self.path).map_err(|e| bad(msg("header or XML", e)))?;
        let clouds = r.pointclouds();
        if clouds.len() != self.scans.len() {
            return Err(bad("its scans changed since it was opened".into()));
        }
        let mut buf = Vec::with_capacity(BLOCK_POINTS * RECORD_LEN);
        let mut first = 0u64;
        for (i, pc) in clouds.iter().enumerate() {
            let it = reader_for(&mut r, pc).map_err(|e| bad(msg(&self.scans[i].name, e)))?;
            let mut valid = 0u64;
            for p in it {
                let p = p.map_err(|e| bad(msg(&self.scans[i].name, e)))?;
                let Some(rec) = Record::of(&p, i as u16) else {
                    continue;
                };
                rec.put(&mut buf);
                valid += 1;
                if buf.len() == BLOCK_POINTS * RECORD_LEN {
                    f(first, &buf)?;
                    first += BLOCK_POINTS as u64;
                    buf.clear();
                }
            }
            if valid != self.scans[i].points() {
                return Err(bad(format!(
                    "scan {i} ({}) has {valid} valid points, {} when opened: the file changed",
                    self.scans[i].name,
                    self.scans[i].points()
                )));
            }
        }
        if !buf.is_empty() {
            f(first, &buf)?;
        }
        Ok(())
    }
}

/// The simple reader as the run reads it: pose applied, spherical converted, intensity and
/// colour normalised to 0..1 by the scan's limits, intensity not copied into colour.
/// (The E57 writer walks it beside the raw reader to know which records are points.)
pub fn reader_for<'a>(
    r: &'a mut E57Reader<std::io::BufReader<std::fs::File>>,
    pc: &PointCloud,
) -> e57::Result<e57::PointCloudReaderSimple<'a, std::io::BufReader<std::fs::File>>> {
    let mut it = r.pointcloud_simple(pc)?;
    it.apply_pose(true);
    it.spherical_to_cartesian(true);
    it.intensity_to_color(false);
    it.normalize_intensity(true);
    it.normalize_color(true);
    Ok(it)
}

/// A scan's description from its XML section (its invalid points are counted later),
/// or why it cannot be read.
fn describe(i: usize, pc: &PointCloud) -> std::result::Result<Scan, (Fault, String)> {
    let name = pc
        .name
        .clone()
        .or_else(|| pc.guid.clone())
        .unwrap_or_else(|| format!("scan {i}"));
    if !pc.has_cartesian() && !pc.has_spherical() {
        return Err((
            Fault::Unsupported,
            format!("scan {i} ({name}) has neither cartesian nor spherical coordinates"),
        ));
    }
    let (rotation, translation) = match &pc.transform {
        Some(t) => {
            let q = &t.rotation;
            let n = (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
            // The reader's rotation matrix assumes a unit quaternion: refuse others.
            if !n.is_finite() || (n - 1.0).abs() > 1e-6 {
                return Err((
                    Fault::Malformed,
                    format!(
                        "scan {i} ({name}): its pose's rotation quaternion has norm {n}, not 1"
                    ),
                ));
            }
            let v = &t.translation;
            ([q.w, q.x, q.y, q.z], [v.x, v.y, v.z])
        }
        None => ([1.0, 0.0, 0.0, 0.0], [0.0; 3]),
    };
    let grid = pc.index_bounds.as_ref().and_then(|b| match b {
        e57::IndexBounds {
            row_min: Some(r0),
            row_max: Some(r1),
            column_min: Some(c0),
            column_max: Some(c1),
            ..
        } => Some(((r1 - r0 + 1).max(0) as u64, (c1 - c0 + 1).max(0) as u64)),
        _ => None,
    });
    let fields = pc.prototype.iter().map(|r| field_name(&r.name)).collect();
    Ok(Scan {
        name,
        records: pc.records,
        invalid: 0,
        rotation,
        translation,
        grid,
        fields,
        spherical: pc.has_spherical() && !pc.has_cartesian(),
        intensity: pc.has_intensity(),
        color: pc.has_color(),
    })
}

/// The E57 name of a record field.
fn field_name(n: &RecordName) -> String {
    let s = format!("{n:?}");
    match n {
        RecordName::Unknown { name, .. } => name.clone(),
        _ => {
            // CartesianX -> cartesianX, as the standard spells it.
            let mut c = s.chars();
            c.next()
                .map(|f| f.to_ascii_lowercase().to_string() + c.as_str())
                .unwrap_or_default()
        }
    }
}

#[cfg(test)]
mod tests;
