//! Scratch arrays and the memory budget they report to.
//!
//! Large per-point arrays are mapped from a temporary file so they live in the kernel's
//! page cache instead of the process heap (they count against `--memory` only as far as
//! they are resident and dirty); small ones stay on the heap while the budget's heap
//! share lasts. Every array is allocated through a [`Scratch`], which charges it.

use memmap2::MmapMut;
use pointsieve_core::ids::{PointId, PointState};
use pointsieve_core::{Error, Result};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

/// Bytes of scratch files: how many exist now and the most that existed at once (what a
/// run needs in free disk, reported by the run).
#[derive(Debug, Default)]
pub struct DiskGauge {
    now: AtomicU64,
    peak: AtomicU64,
}

impl DiskGauge {
    fn add(&self, bytes: u64) {
        let now = self.now.fetch_add(bytes, Ordering::Relaxed) + bytes;
        self.peak.fetch_max(now, Ordering::Relaxed);
    }

    fn sub(&self, bytes: u64) {
        self.now.fetch_sub(bytes, Ordering::Relaxed);
    }

    /// Bytes of scratch files that exist now.
    pub fn now(&self) -> u64 {
        self.now.load(Ordering::Relaxed)
    }

    /// The most bytes of scratch files that existed at once.
    pub fn peak(&self) -> u64 {
        self.peak.load(Ordering::Relaxed)
    }
}

/// Reserves the blocks of `len` bytes of `f` from `offset`: writing into a sparse map on
/// a full disk is a SIGBUS, whereas a failed reservation is an ordinary error (ENOSPC)
/// that a run can report. File systems without the call are let through.
fn reserve_blocks(f: &std::fs::File, offset: u64, len: u64) -> std::io::Result<()> {
    use std::os::unix::io::AsRawFd;
    if len == 0 {
        return Ok(());
    }
    // SAFETY: posix_fallocate only reads its integer arguments; the descriptor belongs to
    // `f`, which is open for writing for the whole call.
    let rc =
        unsafe { libc::posix_fallocate(f.as_raw_fd(), offset as libc::off_t, len as libc::off_t) };
    if rc != 0 && rc != libc::EOPNOTSUPP && rc != libc::EINVAL {
        return Err(std::io::Error::from_raw_os_error(rc));
    }
    Ok(())
}

/// `map` made `bytes` long over the file `f` it maps, which has that length now. On
/// Linux by `mremap`, which keeps the page tables of the pages already touched (a new map
/// would fault each of them in again: a region buffer of 500 MB grows about twenty times).
fn remap(map: MmapMut, f: &std::fs::File, bytes: usize) -> std::io::Result<MmapMut> {
    #[cfg(target_os = "linux")]
    {
        let (_, mut map) = (f, map);
        // SAFETY: the file has exactly `bytes` bytes now, so the longer map lies within
        // it; it may move, and no reference into the old one exists (`map` was taken out
        // of the array, whose slices all borrow it); page aligned as before.
        unsafe { map.remap(bytes, memmap2::RemapOptions::new().may_move(true))? };
        Ok(map)
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = bytes;
        drop(map);
        // SAFETY: the file is ours alone (created with create_new by `ScratchVec::file`,
        // its old map dropped here, no other handle maps it); a page-aligned map
        // satisfies T's alignment.
        unsafe { MmapMut::map_mut(f) }
    }
}

/// Element types that a scratch array may hold, read straight from mapped bytes.
///
/// # Safety
/// Every bit pattern of `size_of::<Self>()` bytes must be a valid value, the all-zero
/// pattern must equal `Self::default()`, and the type must have no padding and an
/// alignment of at most a page. (An enum, a `bool` or a reference would break the first
/// rule: mapped bytes could then produce invalid values from safe code.)
pub unsafe trait Pod: Copy + Default + Send + Sync + 'static {}
// SAFETY: primitive integers and floats accept every bit pattern; zero is their default.
unsafe impl Pod for u8 {}
// SAFETY: as above.
unsafe impl Pod for u16 {}
// SAFETY: as above.
unsafe impl Pod for u32 {}
// SAFETY: as above.
unsafe impl Pod for u64 {}
// SAFETY: as above.
unsafe impl Pod for f32 {}
// SAFETY: as above.
unsafe impl Pod for f64 {}
// SAFETY: three f64 without padding (a position): every bit pattern is valid; zero is
// the default.
unsafe impl Pod for [f64; 3] {}
// SAFETY: repr(transparent) over u64; every value is a valid id; the default is 0.
unsafe impl Pod for PointId {}
// SAFETY: repr(transparent) over u8; every byte decodes (alive, ignored or a pass);
// the default is ALIVE = 0.
unsafe impl Pod for PointState {}
// SAFETY: repr(transparent) over u32; the default is 0.
unsafe impl Pod for crate::Slot {}

/// A fixed-length array of `T`, on the heap or in a memory-mapped scratch file.
pub struct ScratchVec<T: Pod> {
    heap: Vec<T>,
    map: Option<(MmapMut, PathBuf)>,
    len: usize,
    /// The gauge a file-backed array counts its bytes in.
    gauge: Option<Arc<DiskGauge>>,
}

impl<T: Pod> ScratchVec<T> {
    /// A heap array of `len` default values.
    pub fn heap(len: usize) -> ScratchVec<T> {
        ScratchVec {
            heap: vec![T::default(); len],
            map: None,
            len,
            gauge: None,
        }
    }

    /// An array of `len` zeroed values in a new scratch file at `path` (removed on drop).
    /// Zero bytes are `T::default()` (a [`Pod`] rule).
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
        if let Err(e) = reserve_blocks(&f, 0, bytes as u64) {
            drop(f);
            let _ = std::fs::remove_file(&path);
            return Err(Error::io(&path, e));
        }
        // SAFETY: the file was created just now with create_new, so no other mapping or
        // handle of ours aliases it; it has exactly `bytes` bytes (set_len), and it is
        // removed when this value drops. A page-aligned map satisfies T's alignment.
        let map = unsafe { MmapMut::map_mut(&f) }.map_err(|e| Error::io(&path, e))?;
        Ok(ScratchVec {
            heap: Vec::new(),
            map: Some((map, path)),
            len,
            gauge: None,
        })
    }

    /// Lengthens a file-backed array to `len` elements in place: the file is extended
    /// (its new blocks reserved as in [`ScratchVec::file`]) and mapped again, so the
    /// elements stay where they are and no second file exists meanwhile (a copy into a
    /// new file needs both at once: 2.5 times the old size on disk for a growth by
    /// half). New elements are zero. Returns false, changing nothing, for a heap array.
    fn extend_file(&mut self, len: usize) -> Result<bool> {
        let Some((map, path)) = self.map.take() else {
            return Ok(false);
        };
        debug_assert!(len >= self.len);
        let size = std::mem::size_of::<T>();
        let old = (self.len * size) as u64;
        let bytes = len
            .checked_mul(size)
            .ok_or_else(|| Error::Internal("scratch size overflow".into()))?;
        let grown = (|| {
            let f = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .open(&path)?;
            f.set_len(bytes as u64)?;
            reserve_blocks(&f, old, bytes as u64 - old)?;
            remap(map, &f, bytes)
        })();
        match grown {
            Ok(m) => {
                if let Some(g) = &self.gauge {
                    g.add(bytes as u64 - old);
                }
                self.map = Some((m, path));
                self.len = len;
                Ok(true)
            }
            Err(e) => {
                // The array is lost (its map is gone): remove its file and count it out.
                let _ = std::fs::remove_file(&path);
                if let Some(g) = self.gauge.take() {
                    g.sub(old);
                }
                self.len = 0;
                Err(Error::io(&path, e))
            }
        }
    }

    /// As [`ScratchVec::file`], with the file's bytes counted in `gauge` while it exists.
    fn file_counted(len: usize, path: PathBuf, gauge: &Arc<DiskGauge>) -> Result<ScratchVec<T>> {
        let mut v = ScratchVec::file(len, path)?;
        if v.map.is_some() {
            gauge.add(v.file_bytes());
            v.gauge = Some(gauge.clone());
        }
        Ok(v)
    }

    /// Bytes of its scratch file (0 on the heap).
    pub fn file_bytes(&self) -> u64 {
        if self.map.is_some() {
            (self.len * std::mem::size_of::<T>()) as u64
        } else {
            0
        }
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
            // (≥ align_of::<T>()), and every bit pattern is a valid T (the Pod contract).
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

impl<T: Pod> std::fmt::Debug for ScratchVec<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Its length and where it lives, not its (possibly millions of) elements.
        f.debug_struct("ScratchVec")
            .field("len", &self.len)
            .field("file", &self.map.is_some())
            .finish()
    }
}

impl<T: Pod> Drop for ScratchVec<T> {
    fn drop(&mut self) {
        if let Some((m, path)) = self.map.take() {
            drop(m);
            let _ = std::fs::remove_file(path);
            if let Some(g) = self.gauge.take() {
                g.sub((self.len * std::mem::size_of::<T>()) as u64);
            }
        }
    }
}

/// A scratch array whose length varies, for working buffers reused unit after unit (a
/// region of the shift method): it grows when too short, through its [`Scratch`] (so on
/// the heap while small and the budget lasts, else in a file, which then grows in
/// place), and never shrinks. Elements beyond the old length are unspecified after a resize.
pub struct GrowVec<T: Pod> {
    buf: ScratchVec<T>,
    len: usize,
    name: &'static str,
    grown: u32,
}

impl<T: Pod> GrowVec<T> {
    /// An empty buffer whose files are named after `name`.
    pub fn new(name: &'static str) -> GrowVec<T> {
        GrowVec {
            buf: ScratchVec::heap(0),
            len: 0,
            name,
            grown: 0,
        }
    }

    /// Sets the length to `n`, keeping the first `min(len, n)` elements.
    pub fn resize(&mut self, n: usize, scratch: &Scratch) -> Result<()> {
        self.reserve(n, scratch)?;
        self.len = n;
        Ok(())
    }

    /// Appends `v`.
    #[inline]
    pub fn push(&mut self, v: T, scratch: &Scratch) -> Result<()> {
        self.reserve(self.len + 1, scratch)?;
        self.buf.as_mut_slice()[self.len] = v;
        self.len += 1;
        Ok(())
    }

    /// Room for `n` elements (the first `len` kept). A file-backed buffer grows in place
    /// by an eighth again at least (no copy, so small steps cost little and leave little
    /// unused room on disk); a heap buffer by half again, into a new array (heap or
    /// file, as the budget decides).
    fn reserve(&mut self, n: usize, scratch: &Scratch) -> Result<()> {
        if n > self.buf.len() {
            let have = self.buf.len();
            match self.buf.extend_file(n.max(have + have / 8)) {
                Ok(true) => return Ok(()),
                Ok(false) => {}
                Err(e) => {
                    // The buffer was lost with its map: empty, not pointing past it.
                    self.len = 0;
                    return Err(e);
                }
            }
            let cap = n.max(have + have / 2);
            self.grown += 1;
            let mut next = scratch.alloc::<T>(cap, &format!("{}-{}.bin", self.name, self.grown))?;
            next.as_mut_slice()[..self.len].copy_from_slice(&self.buf.as_slice()[..self.len]);
            self.buf = next;
        }
        Ok(())
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True if empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Length 0 (the buffer stays).
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Heap bytes held (0 when file-backed).
    pub fn heap_bytes(&self) -> usize {
        self.buf.heap_bytes()
    }

    /// The elements.
    pub fn as_slice(&self) -> &[T] {
        &self.buf.as_slice()[..self.len]
    }

    /// The elements, mutably.
    pub fn as_mut_slice(&mut self) -> &mut [T] {
        let len = self.len;
        &mut self.buf.as_mut_slice()[..len]
    }
}

/// Where per-point arrays go: the heap while they are small and the heap share of the
/// budget lasts, else a memory-mapped scratch file in `dir`. Clones share one budget and
/// one gauge (a detector keeps one to allocate a phase's arrays when the phase starts).
#[derive(Debug, Clone)]
pub struct Scratch {
    /// Folder for scratch files (None: always the heap).
    pub dir: Option<Arc<Path>>,
    /// Arrays larger than this many bytes are file-backed.
    pub threshold: usize,
    /// Heap bytes still available to arrays; every heap array is charged here (and not
    /// refunded when dropped, so the sum of all heap arrays stays within it).
    heap_left: Arc<AtomicUsize>,
    /// The heap share the budget started with (`heap_left`'s first value).
    pub heap_share: usize,
    /// Bytes of the scratch files made through this `Scratch`.
    pub disk: Arc<DiskGauge>,
}

impl Scratch {
    /// Everything on the heap.
    pub fn heap() -> Scratch {
        Scratch {
            dir: None,
            threshold: usize::MAX,
            heap_left: Arc::new(AtomicUsize::new(usize::MAX)),
            heap_share: usize::MAX,
            disk: Arc::default(),
        }
    }

    /// The arrays of a run with `memory` bytes of budget and scratch files in `dir`:
    /// per-point arrays share half of the budget (each at most an eighth of it); the
    /// chunks being computed and loaded take most of the rest.
    pub fn for_budget(dir: &Path, memory: u64) -> Scratch {
        Scratch::with_share(Some(dir), (memory / 8) as usize, (memory / 2) as usize)
    }

    /// Arrays above `threshold` bytes in files under `dir`, the others on the heap
    /// while `heap_share` bytes last.
    pub fn with_share(dir: Option<&Path>, threshold: usize, heap_share: usize) -> Scratch {
        Scratch {
            dir: dir.map(Arc::from),
            threshold,
            heap_left: Arc::new(AtomicUsize::new(heap_share)),
            heap_share,
            disk: Arc::default(),
        }
    }

    /// Heap bytes the arrays may still take.
    pub fn heap_left(&self) -> usize {
        self.heap_left.load(Ordering::Relaxed)
    }

    /// Heap bytes charged to arrays so far (never refunded: an upper bound of what the
    /// per-point heap arrays held at once).
    pub fn heap_charged(&self) -> usize {
        self.heap_share - self.heap_left()
    }

    /// As [`Scratch::alloc`], but file-backed already beyond 1 MiB: for arrays that grow
    /// with the cloud but are read in place (the store's cell offsets), so that the
    /// heap does not grow with the cloud.
    pub fn alloc_mapped<T: Pod>(&self, len: usize, name: &str) -> Result<ScratchVec<T>> {
        let bytes = len.saturating_mul(std::mem::size_of::<T>());
        match &self.dir {
            Some(d) if bytes > 1 << 20 => ScratchVec::file_counted(len, d.join(name), &self.disk),
            _ => self.alloc(len, name),
        }
    }

    /// The indices below `n` that `keep` accepts, in order, as an array of `of(index)`
    /// ([`Scratch::alloc`]: lists of slots that grow with the cloud, such as the points
    /// a pass removes). Counted in one pass and written in a second, so nothing grows on
    /// the heap.
    pub fn indices<T: Pod>(
        &self,
        n: usize,
        keep: impl Fn(&usize) -> bool,
        of: impl Fn(usize) -> T,
        name: &str,
    ) -> Result<ScratchVec<T>> {
        let mut v = self.alloc::<T>((0..n).filter(&keep).count(), name)?;
        for (o, i) in v.as_mut_slice().iter_mut().zip((0..n).filter(&keep)) {
            *o = of(i);
        }
        Ok(v)
    }

    /// A new array of `len` zeros, heap or file by size and by what the budget has left.
    pub fn alloc<T: Pod>(&self, len: usize, name: &str) -> Result<ScratchVec<T>> {
        let bytes = len.saturating_mul(std::mem::size_of::<T>());
        if let Some(d) = &self.dir {
            // Charge the heap only if the whole array fits what is left (an atomic
            // update: clones may allocate from several places).
            let fits = bytes <= self.threshold
                && self
                    .heap_left
                    .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |left| {
                        left.checked_sub(bytes)
                    })
                    .is_ok();
            if !fits {
                return ScratchVec::file_counted(len, d.join(name), &self.disk);
            }
        } else {
            let left = self.heap_left();
            self.heap_left
                .store(left.saturating_sub(bytes), Ordering::Relaxed);
        }
        Ok(ScratchVec::heap(len))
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

    #[test]
    fn grow_vec_keeps_its_elements_across_files() {
        let dir = std::env::temp_dir().join(format!("ps-grow-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // Heap while under 64 bytes, files beyond.
        let s = Scratch::with_share(Some(&dir), 64, 64);
        let mut v = GrowVec::<u32>::new("g");
        for i in 0..100u32 {
            v.push(i, &s).unwrap();
        }
        assert_eq!(v.as_slice(), (0..100).collect::<Vec<u32>>().as_slice());
        assert!(s.disk.now() >= 400, "the grown buffer is a file");
        // It grew in place: one file, and never two at once (a copy into a new file
        // would have had both on disk, so a peak above what exists now).
        let files = std::fs::read_dir(&dir).unwrap().count();
        assert_eq!(files, 1, "one file for the buffer");
        assert_eq!(s.disk.peak(), s.disk.now(), "no second file meanwhile");
        // What it holds stays across further growth in place, and new room is zero.
        v.resize(5000, &s).unwrap();
        assert_eq!(
            &v.as_slice()[..100],
            (0..100).collect::<Vec<u32>>().as_slice()
        );
        assert!(v.as_slice()[100..].iter().all(|&x| x == 0));
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        assert_eq!(s.disk.now(), 5000 * 4);
        v.resize(100, &s).unwrap();
        v.resize(10, &s).unwrap();
        assert_eq!(v.as_slice(), (0..10).collect::<Vec<u32>>().as_slice());
        v.clear();
        assert!(v.is_empty());
        drop(v);
        assert_eq!(s.disk.now(), 0, "its files are removed");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn heap_arrays_share_one_budget() {
        let dir = std::env::temp_dir().join(format!("ps-budget-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let s = Scratch::with_share(Some(&dir), 1000, 100);
        let a = s.alloc::<f64>(10, "a.bin").unwrap(); // 80 bytes: heap
        let b = s.alloc::<f64>(10, "b.bin").unwrap(); // 80 more than the 20 left: file
        let c = s.alloc::<u8>(20, "c.bin").unwrap(); // fits what is left: heap
        assert_eq!(
            (a.heap_bytes(), b.heap_bytes(), c.heap_bytes()),
            (80, 0, 20)
        );
        assert_eq!(s.heap_left(), 0);
        assert_eq!(s.heap_charged(), 100);
        // The file-backed array is counted while it exists, and the peak stays.
        assert_eq!((s.disk.now(), s.disk.peak()), (80, 80));
        let d = s.alloc::<u32>(300, "d.bin").unwrap();
        assert_eq!((s.disk.now(), s.disk.peak()), (1280, 1280));
        drop(b);
        assert_eq!((s.disk.now(), s.disk.peak()), (1200, 1280));
        drop((a, c, d));
        assert_eq!((s.disk.now(), s.disk.peak()), (0, 1280));
        std::fs::remove_dir_all(dir).unwrap();
    }
}
