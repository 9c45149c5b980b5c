//! Validated run configuration. Built once (by the CLI or a library user) and checked
//! before any file is opened; nothing downstream re-validates.

use pointsieve_core::Error;
pub use pointsieve_core::params::{
    Method, Params, RadiusParams, ShiftKind, ShiftParams, ShiftRule, Smoother, SorParams,
};
pub use pointsieve_io::output::Mode;
use std::path::PathBuf;

/// Which points take part, and how the output is written.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    /// Output path: a file for one input, a folder for several.
    pub path: PathBuf,
    /// Output mode.
    pub mode: Mode,
    /// Class given to removed points in classify mode.
    pub class: u8,
    /// PLY to LAS/LAZ: write even when the LAS grid rounds coordinates by more than the
    /// input's own precision.
    pub allow_precision_loss: bool,
}

/// A whole validated run.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Input files (LAS/LAZ/PLY), treated as one cloud.
    pub inputs: Vec<PathBuf>,
    /// Output.
    pub output: Output,
    /// Detector parameters.
    pub params: Params,
    /// Classes that take no part (neither judged nor neighbours).
    pub ignore_classes: Vec<u8>,
    /// Use points flagged withheld as ordinary points.
    pub include_withheld: bool,
    /// Classes that label true noise, for precision/recall.
    pub truth_classes: Vec<u8>,
    /// Worker threads (0 = all cores).
    pub threads: usize,
    /// Memory budget in bytes.
    pub memory: u64,
    /// Override: core points per chunk.
    pub chunk_points: Option<usize>,
    /// JSON report path.
    pub report: Option<PathBuf>,
    /// SVG plot path.
    pub plot: Option<PathBuf>,
    /// Map of the removed points (`.png` or `.svg`).
    pub map: Option<PathBuf>,
    /// Silence progress and summary.
    pub quiet: bool,
    /// Merge inputs whose coordinate reference systems differ.
    pub allow_mixed_crs: bool,
}

impl Config {
    /// Validates everything that can be checked without I/O.
    pub fn validate(&self) -> Result<(), Error> {
        self.params.validate()?;
        if self.inputs.is_empty() {
            return Err(Error::Config("no input files given".into()));
        }
        if self.memory < 16 << 20 {
            return Err(Error::Config(format!(
                "--memory: must be at least 16MiB, got {} bytes",
                self.memory
            )));
        }
        let limit = max_threads();
        if self.threads > limit {
            return Err(Error::Config(format!(
                "--threads: at most {limit} (4 x the {} cores, at least 8), got {}",
                cores(),
                self.threads
            )));
        }
        if let Some(c) = self.chunk_points
            && c < 64
        {
            return Err(Error::Config(format!(
                "--chunk-points: must be at least 64, got {c}"
            )));
        }
        if self.output.mode == Mode::Smooth && !matches!(self.params.method, Method::Shift(_)) {
            return Err(Error::Config("--mode smooth needs --method shift".into()));
        }
        Ok(())
    }
}

/// Cores available to this process.
fn cores() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// The most worker threads `--threads` accepts: 4 x the cores, at least 8 (more only
/// costs thread start-up and makes the run slow to stop).
pub fn max_threads() -> usize {
    (4 * cores()).max(8)
}

/// Parses a size such as `2GiB`, `512MiB`, `64MB` or `1000000`.
pub fn parse_size(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let v: f64 = num
        .parse()
        .map_err(|_| format!("not a size: {s:?} (e.g. 2GiB, 512MiB)"))?;
    let mult: f64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "k" | "kb" => 1e3,
        "kib" => 1024.0,
        "m" | "mb" => 1e6,
        "mib" => 1024.0 * 1024.0,
        "g" | "gb" => 1e9,
        "gib" => 1024.0 * 1024.0 * 1024.0,
        "t" | "tb" => 1e12,
        "tib" => 1024f64.powi(4),
        _ => return Err(format!("unknown size unit in {s:?} (use KiB, MiB, GiB)")),
    };
    Ok((v * mult) as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes() {
        assert_eq!(parse_size("2GiB").unwrap(), 2 << 30);
        assert_eq!(parse_size("64MiB").unwrap(), 64 << 20);
        assert_eq!(parse_size("1000").unwrap(), 1000);
        assert!(parse_size("12 parsecs").is_err());
    }
}
