//! Input files mapped read-only: the one `unsafe` of the readers.

use memmap2::Mmap;
use pointsieve_core::{Error, Result};
use std::fs::File;
use std::path::Path;

/// Maps a whole file read-only (an empty file gives an empty map).
pub fn map_file(path: &Path, file: &File) -> Result<Option<Mmap>> {
    let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    if len == 0 {
        return Ok(None);
    }
    // SAFETY: the map is read-only and private to this process. Another process could
    // truncate or rewrite the file while it is mapped (that would be a SIGBUS or torn
    // reads, as for every mmap-based reader); pointsieve never writes to an input
    // (the output plan refuses paths that resolve to an input).
    let map = unsafe { Mmap::map(file) }.map_err(|e| Error::io(path, e))?;
    Ok(Some(map))
}
