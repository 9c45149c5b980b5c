//! # pointsieve-core
//!
//! The arithmetic of pointsieve, with no files, no engine and no CLI: everything here
//! works on slices and small point sets handed to it.
//!
//! - [`points`]: a point set (positions, global ids, core flags) and the region of
//!   space it certainly covers; [`ids`]: what an integer means (point id, point state).
//! - [`neighbours`]: k-NN with the (distance, id) tie-break over a k-d tree of its own.
//! - [`clusters`]: union-find and the rule for small detached clusters.
//! - [`detect`]: per-point scores on a point set (k-th distance, SOR, radius).
//! - [`smooth`], [`normal`]: λ/μ or Laplacian smoothing over neighbourhoods, PCA normals.
//! - [`stats`]: exact, order-independent merging of ε, m and σ; [`floor`]: the
//!   threshold floor's quantum.
//! - [`params`]: each detector's parameters, validated once.
//! - [`run`]: what a long run is given from outside: cancellation and progress.
#![deny(missing_docs)]

pub mod beam;
pub mod clusters;
pub mod detect;
pub mod error;
pub mod floor;
pub mod ids;
pub mod neighbours;
pub mod normal;
pub mod params;
pub mod points;
pub mod run;
pub mod smooth;
pub mod stats;

pub use error::{Error, Fault, Result};
