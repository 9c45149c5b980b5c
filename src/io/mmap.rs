//! Memory maps: the one module with `unsafe`.
//!
//! Input files are mapped read-only; large per-point scratch arrays are mapped from a
//! temporary file so they live in the kernel's page cache instead of the process heap
//! (they count against `--memory` only as far as they are resident and dirty).

use crate::error::{Error, Result};
use memmap2::{Mmap, MmapMut};
use std::fs::File;
use std::path::{Path, PathBuf};

/// Maps a whole file read-only (an empty file gives an empty map).
pub fn map_file(path: &Path, file: &File) -> Result<Option<Mmap>> {
    let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    if len == 0 {
        return Ok(None);
    }
    // SAFETY: the map is read-only and private to this process. Another process could
    // truncate or rewrite the file while it is mapped (that would be a SIGBUS or torn
    // reads, as for every mmap-based reader); pointsieve never writes to an input
    // (the writer refuses output paths that resolve to an input).
    let map = unsafe { Mmap::map(file) }.map_err(|e| Error::io(path, e))?;
    Ok(Some(map))
}

/// Plain-old-data element types that a scratch array may hold.
pub trait Pod: Copy + Default + Send + Sync + 'static {}
impl Pod for u8 {}
impl Pod for u16 {}
impl Pod for u32 {}
impl Pod for u64 {}
impl Pod for f32 {}
impl Pod for f64 {}

/// A fixed-length array of `T`, on the heap or in a memory-mapped scratch file.
pub struct ScratchVec<T: Pod> {
    heap: Vec<T>,
    map: Option<(MmapMut, PathBuf)>,
    len: usize,
}

impl<T: Pod> ScratchVec<T> {
    /// A heap array of `len` default values.
    pub fn heap(len: usize) -> ScratchVec<T> {
        ScratchVec {
            heap: vec![T::default(); len],
            map: None,
            len,
        }
    }

    /// An array of `len` zeroed values in a new scratch file at `path` (removed on drop).
    /// `T::default()` must be all-zero bytes, as it is for every [`Pod`] type here.
    pub fn file(len: usize, path: PathBuf) -> Result<ScratchVec<T>> {
        if len == 0 {
            return Ok(ScratchVec::heap(0));
        }
        let bytes = len
            .checked_mul(std::mem::size_of::<T>())
            .ok_or_else(|| Error::Internal("scratch size overflow".into()))?;
        let f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|e| Error::io(&path, e))?;
        f.set_len(bytes as u64).map_err(|e| Error::io(&path, e))?;
        // Reserve the blocks now: writing into a sparse map on a full disk is a SIGBUS,
        // whereas a failed reservation is an ordinary error (ENOSPC) we can report.
        {
            use std::os::unix::io::AsRawFd;
            // SAFETY: posix_fallocate only reads its integer arguments; the descriptor
            // belongs to `f`, which is open for writing for the whole call.
            let rc = unsafe { libc::posix_fallocate(f.as_raw_fd(), 0, bytes as libc::off_t) };
            if rc != 0 && rc != libc::EOPNOTSUPP && rc != libc::EINVAL {
                drop(f);
                let _ = std::fs::remove_file(&path);
                return Err(Error::io(&path, std::io::Error::from_raw_os_error(rc)));
            }
        }
        // SAFETY: the file was created just now with create_new, so no other mapping or
        // handle of ours aliases it; it has exactly `bytes` bytes (set_len), and it is
        // removed when this value drops. A page-aligned map satisfies T's alignment.
        let map = unsafe { MmapMut::map_mut(&f) }.map_err(|e| Error::io(&path, e))?;
        Ok(ScratchVec {
            heap: Vec::new(),
            map: Some((map, path)),
            len,
        })
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True if empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Heap bytes held (0 when file-backed).
    pub fn heap_bytes(&self) -> usize {
        self.heap.capacity() * std::mem::size_of::<T>()
    }

    /// The elements.
    pub fn as_slice(&self) -> &[T] {
        match &self.map {
            None => &self.heap,
            // SAFETY: the map holds exactly len·size_of::<T>() bytes, is page aligned
            // (≥ align_of::<T>()), and every bit pattern is a valid T for these Pod types.
            Some((m, _)) => unsafe { std::slice::from_raw_parts(m.as_ptr() as *const T, self.len) },
        }
    }

    /// The elements, mutably.
    pub fn as_mut_slice(&mut self) -> &mut [T] {
        let len = self.len;
        match &mut self.map {
            None => &mut self.heap,
            // SAFETY: as in as_slice; &mut self guarantees exclusive access.
            Some((m, _)) => unsafe {
                std::slice::from_raw_parts_mut(m.as_mut_ptr() as *mut T, len)
            },
        }
    }
}

impl<T: Pod> Drop for ScratchVec<T> {
    fn drop(&mut self) {
        if let Some((m, path)) = self.map.take() {
            drop(m);
            let _ = std::fs::remove_file(path);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_backed_scratch_reads_back_and_cleans_up() {
        let dir = std::env::temp_dir().join(format!("ps-scratch-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.bin");
        {
            let mut v = ScratchVec::<f64>::file(1000, path.clone()).unwrap();
            v.as_mut_slice()[999] = 2.5;
            assert_eq!(v.as_slice()[999], 2.5);
            assert_eq!(v.as_slice()[0], 0.0);
            assert!(path.exists());
        }
        assert!(!path.exists());
        std::fs::remove_dir_all(dir).unwrap();
    }
}
