//! A denoise of coordinates held in memory (the Python module's `denoise`): the same
//! pipeline (`pipeline`: bounds, grid, store, engine, threshold floor) as a run over files,
//! fed from a slice instead of `Source`s, so the same points get the same decisions.
//!
//! What a file run takes from its inputs beyond the coordinates is given explicitly:
//! which points take no part (`ignore`: the CLI's `--ignore-class` and withheld points)
//! and the coordinate step of the threshold floor (`quantum`: a LAS file's scale).

use crate::config::{self, Params};
use crate::pipeline::{Bounds, Coords, EngineRun, Points, run_engine, unusable};
use crate::run::{RunContext, ScratchDir, in_pool};
use pointsieve_core::floor;
use pointsieve_core::ids::PointState;
use pointsieve_core::{Error, Result};
use pointsieve_engine::report::PassReport;
use pointsieve_engine::scratch::Scratch;
use std::path::PathBuf;

/// How an in-memory run is done.
#[derive(Debug, Clone, PartialEq)]
pub struct PointsRun {
    /// Detector parameters (validated by [`config::MethodOptions::params`]).
    pub params: Params,
    /// Worker threads (0 = all cores).
    pub threads: usize,
    /// Memory budget in bytes.
    pub memory: u64,
    /// Override: core points per chunk.
    pub chunk_points: Option<usize>,
    /// The coordinate step of the points (a LAS file's smallest scale factor; with
    /// several LAS tiles, the largest of their smallest scales, as the CLI takes). `None`:
    /// the step of f64 coordinates at the cloud's magnitude, as for a PLY of doubles.
    pub quantum: Option<f64>,
    /// Folder for the scratch folder of arrays beyond the budget.
    pub scratch_parent: PathBuf,
}

impl PointsRun {
    /// `params` with the CLI's defaults for the rest, scratch under the system's
    /// temporary folder.
    pub fn new(params: Params) -> PointsRun {
        PointsRun {
            params,
            threads: 0,
            memory: config::DEFAULT_MEMORY,
            chunk_points: None,
            quantum: None,
            scratch_parent: std::env::temp_dir(),
        }
    }

    /// Checks what can be checked without the points, with the CLI's messages.
    pub fn validate(&self) -> Result<()> {
        config::check_params(&self.params)?;
        config::check_resources(self.threads, self.memory, self.chunk_points)?;
        if let Some(q) = self.quantum
            && !(q >= 0.0 && q.is_finite())
        {
            return Err(Error::Config(format!(
                "quantum: must be a finite number >= 0, got {q}"
            )));
        }
        // Not created: a typo would leave a chain of new folders behind.
        if !self.scratch_parent.is_dir() {
            return Err(Error::Config(format!(
                "scratch: {}: not an existing folder (give one, or check TMPDIR)",
                self.scratch_parent.display()
            )));
        }
        Ok(())
    }
}

/// What an in-memory run decided.
#[derive(Debug, Clone)]
pub struct PointsResult {
    /// Per point (in the order given): alive, ignored, or removed in pass p.
    pub state: Vec<PointState>,
    /// One report per pass run.
    pub passes: Vec<PassReport>,
    /// Warnings (degenerate input and the like).
    pub warnings: Vec<String>,
    /// The global origin (minimum corner of the participating points).
    pub origin: [f64; 3],
    /// The step the threshold floor was made of (see [`PointsRun::quantum`]).
    pub quantum: f64,
    /// Points that took part.
    pub participating: u64,
}

/// Denoises `xyz` (absolute coordinates, one row a point); `ignore[i]` marks a point
/// that takes no part (neither judged nor anyone's neighbour). `how` must be validated.
pub fn denoise_points(
    xyz: &[[f64; 3]],
    ignore: Option<&[bool]>,
    how: &PointsRun,
    cx: &RunContext,
) -> Result<PointsResult> {
    if let Some(ig) = ignore
        && ig.len() != xyz.len()
    {
        return Err(Error::Config(format!(
            "ignore: {} values for {} points",
            ig.len(),
            xyz.len()
        )));
    }
    let threads = if how.threads == 0 {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    } else {
        how.threads
    };
    in_pool(threads, || {
        let dir = ScratchDir::new(&how.scratch_parent, &cx.temps)?;
        let scratch = Scratch::for_budget(&dir.dir, how.memory);
        denoise_in(xyz, ignore, how, &scratch, cx)
    })
}

fn denoise_in(
    xyz: &[[f64; 3]],
    ignore: Option<&[bool]>,
    how: &PointsRun,
    scratch: &Scratch,
    cx: &RunContext,
) -> Result<PointsResult> {
    let n = xyz.len();
    let mut state = scratch.alloc::<PointState>(n, "state.bin")?;
    let mut bounds = Bounds::EMPTY;
    let st = state.as_mut_slice();
    // As a file run's ingest: every point checked, the bounds over participating ones.
    for (g, &p) in xyz.iter().enumerate() {
        if g % (1 << 20) == 0 {
            cx.cancel.check()?;
        }
        // A PLY's reader words non-finite coordinates so; beyond 1e150, as ingest does.
        if p.iter().any(|v| !v.is_finite()) {
            return Err(Error::bad(
                "xyz",
                format!("row {g}: coordinate is not finite"),
            ));
        }
        if let Some(msg) = unusable(p) {
            return Err(Error::bad("xyz", format!("row {g}: {msg}")));
        }
        if ignore.is_some_and(|ig| ig[g]) {
            st[g] = PointState::IGNORED;
        } else {
            bounds.add(p);
        }
    }
    let (lo, hi) = bounds.corners();
    let participating = bounds.points;
    let mut q = 0.0;
    let ran = run_engine(
        &how.params,
        &EngineRun {
            memory: how.memory,
            chunk_points: how.chunk_points,
            smooth_only: false,
        },
        Points {
            xyz: Coords::Rows(xyz),
            state,
            lo,
            hi,
            participating,
        },
        |diagonal| {
            // As a file run's, with the step of a PLY of doubles by default.
            q = floor::quantum(lo, hi, diagonal, |max_abs| {
                how.quantum
                    .unwrap_or_else(|| floor::float_step(max_abs, 52))
            });
            q
        },
        scratch,
        cx,
    )?;
    Ok(PointsResult {
        state: ran.engine.state().to_vec(),
        passes: ran.summary.passes,
        warnings: ran.summary.warnings,
        origin: lo,
        quantum: q,
        participating,
    })
}
