//! # pointsieve-io
//!
//! File formats and the plumbing around them; no arithmetic.
//!
//! - [`las`]: LAS/LAZ reading (streamed blocks) and byte-faithful LAS/LAZ writing.
//! - [`copc`]: COPC output (LAS 1.4 point formats 6–8, octree-ordered LAZ chunks).
//! - [`crs`]: the coordinate reference system a LAS file declares, in words.
//! - [`extra_bytes`]: LAS extra-bytes type codes and descriptors (the score fields).
//! - [`e57`]: E57 reading (every scan, its pose applied, invalid points skipped).
//! - [`ply`]: PLY (ascii, binary LE/BE) reading and writing, every vertex property kept.
//! - [`source`]: one input of either kind, as the application sees it.
//! - [`output`]: one output per input, in the format its extension names, per mode.
//! - [`staged`]: outputs written under temporary names and renamed together at the end;
//!   the registry of temporary files.
//! - [`mmap`]: input files mapped read-only (the one `unsafe` here).
#![deny(missing_docs)]

pub mod copc;
pub mod crs;
pub mod e57;
pub mod extra_bytes;
pub mod las;
pub mod mmap;
pub mod names;
pub mod output;
pub mod ply;
pub mod source;
pub mod staged;

pub use source::Source;
pub use staged::{Staged, Temps};
