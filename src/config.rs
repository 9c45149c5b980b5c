//! Validated run configuration. Built once (by the CLI or a library user) and checked
//! before any file is opened; nothing downstream re-validates.

use pointsieve_core::Error;
pub use pointsieve_core::params::{
    Field, Method, Params, RadiusParams, ShiftKind, ShiftParams, ShiftRule, Smoother, SorParams,
};
pub use pointsieve_io::output::{Kind, Mode, Setting};
use std::path::PathBuf;

/// Default memory budget for every method. SOR and radius run as fast with it as with
/// gigabytes; the shift method 3 % slower than with 1 GiB at 20M points, for 42 instead of
/// 621 MB of heap (benches/results/BENCHMARKS-2026-12-14-to-17.md §8), so it no longer defaults to a quarter of RAM.
pub const DEFAULT_MEMORY: u64 = 64 << 20;

/// The CLI flag of a detector parameter (`Field::EpsFloor`: `--eps-floor`). The Python
/// module's refusals use the same words, so that a refusal reads alike in both.
pub fn flag(field: Field) -> String {
    format!("--{}", field.name().replace('_', "-"))
}

/// The CLI flag of an output setting that a message of the io layer names
/// (`Setting::LasScale`: `--las-scale`), as [`flag`] for a detector parameter.
pub fn setting_flag(setting: Setting) -> String {
    format!("--{}", setting.name().replace('_', "-"))
}

/// Checks the detector parameters ([`Params::validate`]); the refusal names the flag.
pub fn check_params(params: &Params) -> Result<(), Error> {
    params
        .validate()
        .map_err(|e| Error::Config(format!("{}: {}", flag(e.field), e.msg)))
}

/// The detector (`--method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum MethodName {
    /// The paper's shift method (the default).
    #[default]
    Shift,
    /// Statistical outlier removal.
    Sor,
    /// Radius outlier removal.
    Radius,
}

/// How the shift method judges its scores (`--threshold`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Threshold {
    /// A cluster pass, then T = max(m + c·σ, a·ε) with c = 3.
    Adaptive,
    /// The paper's rule exactly (docs/method.md §1): T = m + c·σ with c = 2, no cluster pass.
    Paper,
}

/// The detector's options as given (the CLI's flags, or a library caller's keywords):
/// `None` is "not given". [`MethodOptions::params`] applies the defaults and refuses an
/// option of another method, so every front end gets the same decisions and messages.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MethodOptions {
    /// `--method`.
    pub method: MethodName,
    /// `--k`.
    pub k: Option<usize>,
    /// `--lambda`.
    pub lambda: Option<f64>,
    /// `--mu`.
    pub mu: Option<f64>,
    /// `--iterations`.
    pub iterations: Option<usize>,
    /// `--sigma`.
    pub sigma: Option<f64>,
    /// `--threshold`.
    pub threshold: Option<Threshold>,
    /// `--eps-floor`.
    pub eps_floor: Option<f64>,
    /// `--clusters` (on: true).
    pub clusters: Option<bool>,
    /// `--passes`.
    pub passes: Option<usize>,
    /// `--shift`.
    pub shift: Option<ShiftKind>,
    /// `--smoother`.
    pub smoother: Option<Smoother>,
    /// `--radius`.
    pub radius: Option<f64>,
    /// `--min-neighbours`.
    pub min_neighbours: Option<usize>,
}

impl MethodOptions {
    /// The validated parameters: defaults for what is not given; an option of another
    /// method is an error rather than silently ignored.
    pub fn params(&self) -> Result<Params, Error> {
        let method = self.method()?;
        let params = Params {
            passes: self.passes.unwrap_or(method.default_passes()),
            method,
        };
        check_params(&params)?;
        Ok(params)
    }

    fn method(&self) -> Result<Method, Error> {
        let given = |set: bool, flag: &str, methods: &str| -> Result<(), Error> {
            if set {
                Err(Error::Config(format!(
                    "--{flag} applies to --method {methods} only"
                )))
            } else {
                Ok(())
            }
        };
        let shift_only = [
            (self.threshold.is_some(), "threshold"),
            (self.eps_floor.is_some(), "eps-floor"),
            (self.clusters.is_some(), "clusters"),
            (self.lambda.is_some(), "lambda"),
            (self.mu.is_some(), "mu"),
            (self.iterations.is_some(), "iterations"),
            (self.shift.is_some(), "shift"),
            (self.smoother.is_some(), "smoother"),
        ];
        let radius_only = [
            (self.radius.is_some(), "radius"),
            (self.min_neighbours.is_some(), "min-neighbours"),
        ];
        let knn = [(self.k.is_some(), "k"), (self.sigma.is_some(), "sigma")];
        Ok(match self.method {
            MethodName::Shift => {
                for (set, flag) in radius_only {
                    given(set, flag, "radius")?;
                }
                let rule = match self.threshold.unwrap_or(Threshold::Adaptive) {
                    Threshold::Paper => {
                        given(
                            self.eps_floor.is_some(),
                            "eps-floor",
                            "shift --threshold adaptive",
                        )?;
                        given(
                            self.clusters.is_some(),
                            "clusters",
                            "shift --threshold adaptive",
                        )?;
                        ShiftRule::Paper
                    }
                    Threshold::Adaptive => ShiftRule::Adaptive {
                        eps_floor: self.eps_floor.unwrap_or(ShiftRule::EPS_FLOOR),
                        clusters: self.clusters != Some(false),
                    },
                };
                let d = ShiftParams::default();
                Method::Shift(ShiftParams {
                    rule,
                    k: self.k.unwrap_or(d.k),
                    lambda: self.lambda.unwrap_or(d.lambda),
                    mu: self.mu.unwrap_or(d.mu),
                    iterations: self.iterations.unwrap_or(d.iterations),
                    sigma: self.sigma.unwrap_or(rule.default_sigma()),
                    shift: self.shift.unwrap_or(d.shift),
                    smoother: self.smoother.unwrap_or(d.smoother),
                })
            }
            MethodName::Sor => {
                for (set, flag) in shift_only {
                    given(set, flag, "shift")?;
                }
                for (set, flag) in radius_only {
                    given(set, flag, "radius")?;
                }
                let d = SorParams::default();
                Method::Sor(SorParams {
                    k: self.k.unwrap_or(d.k),
                    sigma: self.sigma.unwrap_or(d.sigma),
                })
            }
            MethodName::Radius => {
                for (set, flag) in shift_only {
                    given(set, flag, "shift")?;
                }
                for (set, flag) in knn {
                    given(set, flag, "shift and sor")?;
                }
                let d = RadiusParams::default();
                Method::Radius(RadiusParams {
                    radius: self.radius.unwrap_or(d.radius),
                    min_neighbours: self.min_neighbours.unwrap_or(d.min_neighbours),
                })
            }
        })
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
    /// PLY to LAS/LAZ: write even when the LAS grid rounds coordinates by more than the
    /// input's own precision.
    pub allow_precision_loss: bool,
    /// PLY to LAS/LAZ/COPC: the LAS coordinate step to write (None: the finest power of
    /// ten that fits the data, checked against the input's own precision).
    pub las_scale: Option<f64>,
    /// With `-o DIR`: every output in this format, named after its input's stem (None:
    /// each output keeps its input's file name, and so its format).
    pub format: Option<Kind>,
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
    /// Log each step on stderr as it ends, with the time since the start.
    pub verbose: bool,
    /// Merge inputs whose coordinate reference systems differ.
    pub allow_mixed_crs: bool,
    /// Where the scan positions come from, for the mixed-pixel test (`docs/method.md` §6).
    pub scanner: Scanner,
}

/// The scan position of each point, for the mixed-pixel test (`--scanner`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Scanner {
    /// E57 inputs' scan poses, under the adaptive default only (other rules stay the
    /// methods they name); other inputs have none.
    #[default]
    Auto,
    /// E57 inputs' scan poses, whatever the method (`--scanner poses`).
    Poses,
    /// One station for LAS, LAZ and PLY inputs (E57 inputs keep their poses).
    At([f64; 3]),
    /// No scan positions: the test does not run, E57 or not.
    Off,
}

/// Parses `--scanner`: `X,Y,Z` (three finite numbers, the inputs' coordinates), `poses`
/// or `off`.
pub fn parse_scanner(s: &str) -> Result<Scanner, String> {
    if s.trim().eq_ignore_ascii_case("off") {
        return Ok(Scanner::Off);
    }
    if s.trim().eq_ignore_ascii_case("poses") {
        return Ok(Scanner::Poses);
    }
    let v: Vec<&str> = s.split(',').map(str::trim).collect();
    let bad = || {
        format!(
            "'{s}' is not a scanner position: give X,Y,Z (three numbers in the \
             inputs' coordinates, e.g. 12.5,-3,1.6), poses or off"
        )
    };
    if v.len() != 3 {
        return Err(bad());
    }
    let mut p = [0.0; 3];
    for (a, t) in v.iter().enumerate() {
        p[a] = t.parse::<f64>().map_err(|_| bad())?;
        if !p[a].is_finite() || p[a].abs() > 1e150 {
            return Err(bad());
        }
    }
    Ok(Scanner::At(p))
}

impl Config {
    /// A run of `params` over `inputs` into `output` with the CLI's defaults for
    /// everything else (remove mode, class 7, all cores, [`DEFAULT_MEMORY`]); not yet
    /// validated.
    pub fn new(inputs: Vec<PathBuf>, output: PathBuf, params: Params) -> Config {
        Config {
            inputs,
            output: Output {
                path: output,
                mode: Mode::Remove,
                class: 7,
                allow_precision_loss: false,
                las_scale: None,
                format: None,
            },
            params,
            ignore_classes: Vec::new(),
            include_withheld: false,
            truth_classes: Vec::new(),
            threads: 0,
            memory: DEFAULT_MEMORY,
            chunk_points: None,
            report: None,
            plot: None,
            map: None,
            quiet: false,
            verbose: false,
            allow_mixed_crs: false,
            scanner: Scanner::Auto,
        }
    }

    /// Validates everything that can be checked without I/O: the only way to a [`Valid`]
    /// configuration, which is what a run takes.
    pub fn validate(self) -> Result<Valid, Error> {
        self.check()?;
        Ok(Valid(self))
    }

    fn check(&self) -> Result<(), Error> {
        check_params(&self.params)?;
        if self.inputs.is_empty() {
            return Err(Error::Config("no input files given".into()));
        }
        check_resources(self.threads, self.memory, self.chunk_points)?;
        if let Some(s) = self.output.las_scale
            && !(1e-9..=1e6).contains(&s)
        {
            return Err(Error::Config(format!(
                "--las-scale {s:e}: the LAS coordinate step must be between 1e-9 and 1e6 \
                 (e.g. 0.001 for millimetres)"
            )));
        }
        if self.output.mode == Mode::Smooth && !matches!(self.params.method, Method::Shift(_)) {
            return Err(Error::Config("--mode smooth needs --method shift".into()));
        }
        Ok(())
    }
}

/// A configuration that [`Config::validate`] accepted (the only way to make one); it reads
/// as the [`Config`] it holds.
#[derive(Debug, Clone, PartialEq)]
pub struct Valid(Config);

impl std::ops::Deref for Valid {
    type Target = Config;
    fn deref(&self) -> &Config {
        &self.0
    }
}

impl Valid {
    /// The configuration, to change it (and validate it again).
    pub fn into_inner(self) -> Config {
        self.0
    }
}

/// Checks `--threads`, `--memory` and `--chunk-points` (shared by every kind of run).
pub fn check_resources(
    threads: usize,
    memory: u64,
    chunk_points: Option<usize>,
) -> Result<(), Error> {
    if memory < 16 << 20 {
        return Err(Error::Config(format!(
            "--memory: must be at least 16MiB, got {memory} bytes"
        )));
    }
    let limit = max_threads();
    if threads > limit {
        return Err(Error::Config(format!(
            "--threads: at most {limit} (4 x the {} cores, at least 8), got {threads}",
            cores()
        )));
    }
    if let Some(c) = chunk_points
        && c < 64
    {
        return Err(Error::Config(format!(
            "--chunk-points: must be at least 64, got {c}"
        )));
    }
    Ok(())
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
