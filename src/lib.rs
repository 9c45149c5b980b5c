//! # pointsieve
//!
//! Removes noise and outliers from large point clouds (LAS/LAZ/PLY) with bounded
//! memory: the paper *Denoising point cloud* (2011), SOR and radius outlier removal on
//! one out-of-core engine whose result does not depend on chunks, threads or tiling.
//!
//! The layers, each a crate that depends only on the ones before it (ARCHITECTURE.md):
//!
//! - `pointsieve-core` ([`core`]): the arithmetic (k-NN, smoothing, normals, statistics,
//!   scores, parameters). No files, no engine.
//! - `pointsieve-engine` ([`engine`]): store, chunk plan, sweeps, graph, scratch arrays
//!   and the memory budget, the detectors and the pass loop. No file formats.
//! - `pointsieve-io` ([`io`]): LAS/LAZ/PLY readers and writers, staged outputs. No
//!   arithmetic.
//! - this crate: a whole run ([`run()`]): configuration ([`config`]), the output plan
//!   checked before any work ([`plan`]), ingest, engine, writing, the report and plot
//!   ([`report`]), `info` ([`info`]), and the same engine over coordinates in memory
//!   ([`memory`], for the Python module). The `pointsieve` binary adds the CLI and the
//!   generated clouds of its `synth` command (a test and benchmark tool, not library).
#![deny(missing_docs)]

pub mod config;
pub mod info;
pub mod map;
pub mod memory;
pub mod options;
mod pipeline;
pub mod plan;
pub mod report;
pub mod run;
mod scanner;
pub mod shard;
pub mod stale;
pub mod stdin;
pub mod units;
pub mod vpc;

pub use config::Config;
pub use pointsieve_core as core;
pub use pointsieve_core::run::{Cancel, NoProgress, Progress};
pub use pointsieve_core::{Error, Fault, Result};
pub use pointsieve_engine as engine;
pub use pointsieve_io as io;
pub use run::{RunContext, run};
