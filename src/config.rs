//! Validated run configuration. Built once (by the CLI or a library user) and checked
//! before any file is opened; nothing downstream re-validates.

use crate::error::Error;
use std::path::PathBuf;

/// Which detector runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// The paper's method: shift after low-pass smoothing, Gaussian threshold.
    Shift,
    /// Statistical outlier removal: mean k-NN distance, threshold m + c·σ.
    Sor,
    /// Radius outlier removal: fewer than M neighbours within R.
    Radius,
}

/// The low-pass smoother of the shift method.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Smoother {
    /// λ/μ (Taubin): λ step then μ step, N times.
    Taubin,
    /// Plain Laplacian (Gaussian): λ step N times (μ = 0).
    Laplacian,
}

/// How the shift is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShiftKind {
    /// Along the PCA normal of the smoothed neighbourhood.
    Normal,
    /// The full displacement |x − p|.
    Full,
}

/// What the output holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Kept points only.
    Remove,
    /// All points; removed ones get the noise class.
    Classify,
    /// All points; removed ones get the withheld flag.
    Withheld,
    /// All points plus extra bytes `sieve_shift` and `sieve_pass`.
    Score,
    /// All points with their λ/μ-smoothed coordinates (the classic smoothing result).
    Smooth,
}

/// Parameters of the detector, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    /// Detector.
    pub method: Method,
    /// Neighbours per point.
    pub k: usize,
    /// λ (0 < λ < 1).
    pub lambda: f64,
    /// μ (μ < −λ).
    pub mu: f64,
    /// Smoothing iterations N.
    pub iterations: usize,
    /// Threshold coefficient c in T = m + c·σ.
    pub sigma: f64,
    /// Maximum passes.
    pub passes: usize,
    /// Shift measure.
    pub shift: ShiftKind,
    /// Smoother.
    pub smoother: Smoother,
    /// Radius R of the radius method.
    pub radius: f64,
    /// Minimum neighbours M of the radius method.
    pub min_neighbours: usize,
}

impl Default for Params {
    fn default() -> Params {
        Params {
            method: Method::Shift,
            k: 10,
            lambda: 0.5,
            mu: -0.53,
            iterations: 10,
            sigma: 2.0,
            passes: 3,
            shift: ShiftKind::Normal,
            smoother: Smoother::Taubin,
            radius: 1.0,
            min_neighbours: 2,
        }
    }
}

impl Params {
    /// Checks every value against its allowed range; the error names the flag.
    pub fn validate(&self) -> Result<(), Error> {
        let bad = |flag: &str, msg: String| Err(Error::Config(format!("--{flag}: {msg}")));
        if self.k < 1 || self.k > 1000 {
            return bad("k", format!("must be in 1..=1000, got {}", self.k));
        }
        if !(self.lambda > 0.0 && self.lambda < 1.0) {
            return bad(
                "lambda",
                format!("must satisfy 0 < λ < 1, got {}", self.lambda),
            );
        }
        if self.smoother == Smoother::Taubin && !(self.mu < -self.lambda && self.mu > -1.0) {
            return bad(
                "mu",
                format!(
                    "must satisfy -1 < μ < -λ = {}, got {}",
                    -self.lambda, self.mu
                ),
            );
        }
        if self.iterations < 1 || self.iterations > 10_000 {
            return bad(
                "iterations",
                format!("must be in 1..=10000, got {}", self.iterations),
            );
        }
        if !(self.sigma > 0.0 && self.sigma.is_finite()) {
            return bad(
                "sigma",
                format!("must be a finite number > 0, got {}", self.sigma),
            );
        }
        if self.passes < 1 || self.passes > 100 {
            return bad("passes", format!("must be in 1..=100, got {}", self.passes));
        }
        if self.method == Method::Radius {
            if !(self.radius > 0.0 && self.radius.is_finite()) {
                return bad(
                    "radius",
                    format!("must be a finite number > 0, got {}", self.radius),
                );
            }
            if self.min_neighbours < 1 {
                return bad("min-neighbours", "must be at least 1".into());
            }
        }
        Ok(())
    }

    /// The step factors of the smoother, in order.
    pub fn factors(&self) -> Vec<f64> {
        crate::smooth::factors(
            self.smoother == Smoother::Taubin,
            self.lambda,
            self.mu,
            self.iterations,
        )
    }

    /// Smoothing steps (each widens the dependency radius by one ε).
    pub fn steps(&self) -> usize {
        match self.smoother {
            Smoother::Taubin => 2 * self.iterations,
            Smoother::Laplacian => self.iterations,
        }
    }
}

/// Which points take part, and how the output is written.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    /// Output path: a file for one input, a folder for several.
    pub path: PathBuf,
    /// Output mode.
    pub mode: Mode,
    /// Class given to removed points in classify mode.
    pub class: u8,
}

/// A whole validated run.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Input files (LAS/LAZ), treated as one cloud.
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
    /// Silence progress and summary.
    pub quiet: bool,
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
        if let Some(c) = self.chunk_points
            && c < 64
        {
            return Err(Error::Config(format!(
                "--chunk-points: must be at least 64, got {c}"
            )));
        }
        if self.output.mode == Mode::Smooth && self.params.method != Method::Shift {
            return Err(Error::Config("--mode smooth needs --method shift".into()));
        }
        Ok(())
    }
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
    fn ranges_are_checked_and_named() {
        let ok = Params::default();
        assert!(ok.validate().is_ok());
        for (p, flag) in [
            (Params { k: 0, ..ok.clone() }, "--k"),
            (
                Params {
                    lambda: 1.0,
                    ..ok.clone()
                },
                "--lambda",
            ),
            (
                Params {
                    mu: -0.4,
                    ..ok.clone()
                },
                "--mu",
            ),
            (
                Params {
                    sigma: 0.0,
                    ..ok.clone()
                },
                "--sigma",
            ),
            (
                Params {
                    passes: 0,
                    ..ok.clone()
                },
                "--passes",
            ),
            (
                Params {
                    iterations: 0,
                    ..ok.clone()
                },
                "--iterations",
            ),
        ] {
            let e = p.validate().unwrap_err().to_string();
            assert!(e.contains(flag), "{e}");
        }
    }

    #[test]
    fn sizes() {
        assert_eq!(parse_size("2GiB").unwrap(), 2 << 30);
        assert_eq!(parse_size("64MiB").unwrap(), 64 << 20);
        assert_eq!(parse_size("1000").unwrap(), 1000);
        assert!(parse_size("12 parsecs").is_err());
    }
}
