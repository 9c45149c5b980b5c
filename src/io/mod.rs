//! File formats and the plumbing around them.
//!
//! - [`las`]: LAS/LAZ reading (streamed blocks) and byte-faithful LAS/LAZ writing.
//! - [`ply`]: PLY (ascii, binary LE/BE) reading and writing, every vertex property kept.
//! - [`source`]: one input of either kind, as the engine sees it.
//! - [`mmap`]: the memory maps (input files, scratch arrays), the only `unsafe`.
//!
//! Temporary files (outputs being written, scratch arrays) are registered here so an
//! interrupt handler can remove them before the process exits.

pub mod las;
pub mod mmap;
pub mod ply;
pub mod source;

use std::path::{Path, PathBuf};
use std::sync::Mutex;

static TEMPS: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

/// Records a temporary file to remove if the run is interrupted.
pub fn register_temp(p: &Path) {
    if let Ok(mut t) = TEMPS.lock() {
        t.push(p.to_path_buf());
    }
}

/// Forgets a temporary file (renamed into place or removed).
pub fn unregister_temp(p: &Path) {
    if let Ok(mut t) = TEMPS.lock() {
        t.retain(|q| q != p);
    }
}

/// Removes every registered temporary file or folder (called on SIGINT/SIGTERM).
pub fn remove_temps() {
    if let Ok(t) = TEMPS.lock() {
        for p in t.iter() {
            // The scratch folder is registered as a whole; its files are not.
            if p.is_dir() {
                let _ = std::fs::remove_dir_all(p);
            } else {
                let _ = std::fs::remove_file(p);
            }
        }
    }
}

use crate::error::Result;
use crate::synth::{SynthKind, Truth};

/// Writes a generated cloud as LAS 1.2 point format 1: injected noise has class 7
/// (low noise), surface points class 1; the user-data byte holds the [`Truth`] kind
/// and GPS time the generation index. Clouds up to `shuffle_limit` points are written
/// in shuffled order (like merged tiles); larger ones are streamed in generation order.
pub fn write_synth_las(
    kind: SynthKind,
    n: usize,
    seed: u64,
    path: &Path,
    shuffle_limit: usize,
) -> Result<u64> {
    let offset = if kind == SynthKind::Scene {
        crate::synth::SCENE_OFFSET
    } else {
        [0.0; 3]
    };
    let h = las::new_header(1, [0.001; 3], offset);
    let mut w = las::LasWriter::with_header(path, &h, &[], &[], false)?;
    let mut rec = [0u8; 28];
    rec[14] = 1 | (1 << 3);
    let mut idx = 0u64;
    let mut put = |x: f64, y: f64, z: f64, t: Truth, w: &mut las::LasWriter| -> Result<()> {
        let q = |v: f64, o: f64| ((v - o) / 0.001).round() as i32;
        las::Format(1).set_xyz(
            &mut rec,
            [q(x, offset[0]), q(y, offset[1]), q(z, offset[2])],
        );
        rec[15] = if t.is_noise() { 7 } else { 1 };
        rec[17] = t as u8;
        rec[20..28].copy_from_slice(&(idx as f64).to_le_bytes());
        idx += 1;
        w.write(&rec)
    };
    if n <= shuffle_limit {
        let c = crate::synth::generate(kind, n, seed);
        for i in 0..c.len() {
            put(c.x[i], c.y[i], c.z[i], c.truth[i], &mut w)?;
        }
    } else {
        let mut err = None;
        crate::synth::generate_into(kind, n, seed, |x, y, z, t| {
            if err.is_none()
                && let Err(e) = put(x, y, z, t, &mut w)
            {
                err = Some(e);
            }
        });
        if let Some(e) = err {
            return Err(e);
        }
    }
    let count = w.count();
    w.finish()?;
    Ok(count)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Regression: a second Ctrl-C (immediate exit) left the scratch folder and its
    /// scratch files behind, because only plain files were removed.
    #[test]
    fn remove_temps_removes_registered_folders() {
        let d = std::env::temp_dir().join(format!("ps-temps-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("store-x.bin"), b"x").unwrap();
        let f = std::env::temp_dir().join(format!("ps-temps-{}.tmp", std::process::id()));
        std::fs::write(&f, b"y").unwrap();
        register_temp(&d);
        register_temp(&f);
        remove_temps();
        assert!(!d.exists() && !f.exists());
        unregister_temp(&d);
        unregister_temp(&f);
    }
}
