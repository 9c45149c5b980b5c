//! Command-line definitions: the only module that knows clap. Parses flags into a
//! validated [`Config`] (or the other subcommands' arguments) and nothing more.

use clap::{Args, Parser, Subcommand, ValueEnum};
use pointsieve::config::{self, Config, Mode, Output, ShiftKind, Smoother};
use std::path::PathBuf;

/// Removes noise and outliers from large point clouds (LAS/LAZ/PLY), with bounded memory.
#[derive(Debug, Parser)]
#[command(name = "pointsieve", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
#[allow(
    clippy::large_enum_variant,
    reason = "parsed once per process: boxing would only add noise"
)]
pub enum Command {
    /// Denoise one or more tiles, treated as one cloud.
    Denoise(Box<DenoiseArgs>),
    /// Generate a test cloud with ground truth (noise has class 7).
    Synth(SynthArgs),
    /// Show what a file holds.
    Info(InfoArgs),
    /// Sharded run, step 1: check a denoise and cut the cloud into shards (SHARED/plan.json).
    Plan(Box<PlanArgs>),
    /// Sharded run: one pass of one shard (exit 3: a reduction needs `merge` first, then run it again).
    Shard(ShardArgs),
    /// Sharded run: merge a reduction of a pass (--key K), or end the pass (--key end).
    Merge(MergeArgs),
    /// Sharded run, last step: write the outputs (all, or one input's).
    Write(WriteArgs),
}

/// `pointsieve plan`: the denoise arguments plus the shared folder.
#[derive(Debug, Args)]
pub struct PlanArgs {
    /// The denoise.
    #[command(flatten)]
    pub denoise: DenoiseArgs,
    /// Folder every worker sees (created beforehand; holds the run's files).
    #[arg(long)]
    pub shared: PathBuf,
    /// Core points per shard [default: --memory / 500 bytes, at least 10000].
    #[arg(long)]
    pub shard_points: Option<u64>,
    /// Keep the plan already in --shared if it is this command's (same arguments, inputs
    /// and outputs, inputs unchanged), without reading the inputs again; refuse another.
    #[arg(long)]
    pub resume: bool,
}

/// Re-parses the arguments a plan recorded (every step rebuilds the same configuration).
#[derive(Debug, Parser)]
#[command(name = "pointsieve-plan")]
pub struct Replan {
    /// The recorded arguments.
    #[command(flatten)]
    pub plan: PlanArgs,
}

/// `pointsieve shard`.
#[derive(Debug, Args)]
pub struct ShardArgs {
    /// The shared folder of the run.
    pub shared: PathBuf,
    /// The shard (0-based, as in plan.json).
    #[arg(long)]
    pub shard: usize,
    /// The pass (from 1).
    #[arg(long)]
    pub pass: usize,
}

/// `pointsieve merge`.
#[derive(Debug, Args)]
pub struct MergeArgs {
    /// The shared folder of the run.
    pub shared: PathBuf,
    /// The pass (from 1).
    #[arg(long)]
    pub pass: usize,
    /// The reduction a shard step asked for, or `end` to end the pass.
    #[arg(long)]
    pub key: String,
}

/// `pointsieve write`.
#[derive(Debug, Args)]
pub struct WriteArgs {
    /// The shared folder of the run.
    pub shared: PathBuf,
    /// Write only this input's output (0-based).
    #[arg(long)]
    pub input: Option<usize>,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum MethodArg {
    Shift,
    Sor,
    Radius,
}

#[derive(Debug, Clone, Copy, PartialEq, ValueEnum)]
pub enum ThresholdArg {
    /// The default: a cluster pass, then T = max(m + c·σ, a·ε) with c = 3.
    Adaptive,
    /// The paper's rule exactly (docs/method.md §1): T = m + c·σ with c = 2, no cluster pass.
    Paper,
}

#[derive(Debug, Clone, Copy, PartialEq, ValueEnum)]
pub enum OnOff {
    On,
    Off,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ShiftArg {
    Normal,
    Full,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum SmootherArg {
    Taubin,
    Laplacian,
}

/// `--format`.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FormatArg {
    /// LAS.
    Las,
    /// LAZ.
    Laz,
    /// COPC (.copc.laz).
    Copc,
    /// PLY.
    Ply,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ModeArg {
    Remove,
    Classify,
    Withheld,
    Score,
    Smooth,
}

/// `pointsieve denoise`.
#[derive(Debug, Args)]
pub struct DenoiseArgs {
    /// Input LAS, LAZ or PLY files, recognised by their first bytes (several tiles form one cloud); a .vpc virtual point cloud stands for its tiles; - reads LAS/LAZ from standard input (once).
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Output file (one input) or existing folder (several inputs): .las, .laz, .copc.laz (COPC) or .ply (the format follows the extension); - for LAS on stdout.
    #[arg(short, long)]
    pub output: PathBuf,
    /// With -o DIR: write every output in this format, named after its input (tile.laz → DIR/tile.copc.laz) [default: each output keeps its input's file name and format].
    #[arg(long, value_enum)]
    pub format: Option<FormatArg>,
    /// Detector: the shift score (judged by the adaptive rule unless --threshold paper), statistical (sor) or radius outlier removal.
    #[arg(long, value_enum, default_value = "shift")]
    pub method: MethodArg,
    /// Neighbours per point (1..=1000) [shift, sor; default: 10].
    #[arg(long)]
    pub k: Option<usize>,
    /// λ of the λ/μ smoother (0 < λ < 1) [shift; default: 0.5].
    #[arg(long, allow_negative_numbers = true)]
    pub lambda: Option<f64>,
    /// μ of the λ/μ smoother (-1 < μ < -λ) [shift; default: -0.53].
    #[arg(long, allow_negative_numbers = true)]
    pub mu: Option<f64>,
    /// Smoothing iterations N [shift; default: 10].
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Threshold coefficient c: remove scores above m + c·σ (> 0) [shift, sor; default: 3 for the adaptive shift rule, 2 for --threshold paper and sor].
    #[arg(long, allow_negative_numbers = true)]
    pub sigma: Option<f64>,
    /// How the shift method judges its scores: adaptive (cluster pass, then T = max(m + c·σ, a·ε)) or paper (the paper's rule, docs/method.md §1: T = m + c·σ) [shift; default: adaptive].
    #[arg(long, value_enum)]
    pub threshold: Option<ThresholdArg>,
    /// The ε floor a of the adaptive rule: no shift below a·ε is judged noise [shift, adaptive; default: 0.8].
    #[arg(long, allow_negative_numbers = true)]
    pub eps_floor: Option<f64>,
    /// The cluster pass of the adaptive rule: small detached blobs of the mutual k-NN graph removed whole [shift, adaptive; default: on].
    #[arg(long, value_enum)]
    pub clusters: Option<OnOff>,
    /// Maximum passes; stops early when a pass removes nothing [default: 3 for shift; 1 for sor and radius, as PCL, Open3D and PDAL run them].
    #[arg(long)]
    pub passes: Option<usize>,
    /// Shift measure: along the PCA normal, or the full displacement [shift; default: normal].
    #[arg(long, value_enum)]
    pub shift: Option<ShiftArg>,
    /// Low-pass smoother [shift; default: taubin].
    #[arg(long, value_enum)]
    pub smoother: Option<SmootherArg>,
    /// Radius R [radius; default: 1].
    #[arg(long, allow_negative_numbers = true)]
    pub radius: Option<f64>,
    /// Minimum neighbours M within R [radius; default: 2].
    #[arg(long)]
    pub min_neighbours: Option<usize>,
    /// Classes that take no part, e.g. 2,7,18.
    #[arg(long, value_delimiter = ',')]
    pub ignore_class: Vec<u8>,
    /// Let points flagged withheld take part.
    #[arg(long)]
    pub include_withheld: bool,
    /// Output mode.
    #[arg(long, value_enum, default_value = "remove")]
    pub mode: ModeArg,
    /// Class for removed points in classify mode (7 low noise; 18 high noise needs formats 6-10).
    #[arg(long, default_value_t = 7)]
    pub class: u8,
    /// Classes that label true noise: prints precision, recall and F1 of the removed points.
    #[arg(long, value_delimiter = ',')]
    pub truth_class: Vec<u8>,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Memory budget for the heap, e.g. 512MiB, 2GiB [default: 64MiB; more is barely faster].
    #[arg(long, value_parser = config::parse_size)]
    pub memory: Option<u64>,
    /// Core points per chunk (overrides what --memory implies).
    #[arg(long)]
    pub chunk_points: Option<usize>,
    /// Write a JSON report.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Draw the score histogram of each pass, with the fitted Gaussian and the threshold (SVG).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Draw a map of what was removed: plan and side view, removed points coloured by pass (.png or .svg).
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// No progress or summary on stderr.
    #[arg(long, short, conflicts_with = "verbose")]
    pub quiet: bool,
    /// One line on stderr as each step ends (read, bin, each sweep, the shift regions,
    /// each pass), with the seconds since the start: kept in logs, unlike the bars.
    #[arg(long, short)]
    pub verbose: bool,
    /// PLY to LAS/LAZ: write even when the LAS grid rounds coordinates by more than the input's own precision.
    #[arg(long)]
    pub allow_precision_loss: bool,
    /// PLY to LAS/LAZ/COPC: the coordinate step (scale) of the LAS written, e.g. 0.001 for millimetres; its rounding is taken as asked (reported, not refused) [default: the finest power of ten that fits the data, refused if it rounds by more than the input's own precision]
    #[arg(long, value_name = "STEP")]
    pub las_scale: Option<f64>,
    /// Merge inputs whose coordinate reference systems differ (no reprojection is done).
    #[arg(long)]
    pub allow_mixed_crs: bool,
}

/// `pointsieve synth`.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// plane, cylinder, sphere or scene.
    pub kind: String,
    /// Output .las file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Number of points (noise included).
    #[arg(long, default_value_t = 200_000)]
    pub points: usize,
    /// Random seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// `pointsieve info`.
#[derive(Debug, Args)]
pub struct InfoArgs {
    /// Input LAS, LAZ or PLY files, or .vpc virtual point clouds (their tiles and totals).
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
}

pub use pointsieve::config::DEFAULT_MEMORY;

impl DenoiseArgs {
    /// The detector's options as given; [`config::MethodOptions::params`] applies the
    /// defaults and refuses a flag of another method (shared with the Python module).
    fn method_options(&self) -> config::MethodOptions {
        config::MethodOptions {
            method: match self.method {
                MethodArg::Shift => config::MethodName::Shift,
                MethodArg::Sor => config::MethodName::Sor,
                MethodArg::Radius => config::MethodName::Radius,
            },
            k: self.k,
            lambda: self.lambda,
            mu: self.mu,
            iterations: self.iterations,
            sigma: self.sigma,
            threshold: self.threshold.map(|t| match t {
                ThresholdArg::Adaptive => config::Threshold::Adaptive,
                ThresholdArg::Paper => config::Threshold::Paper,
            }),
            eps_floor: self.eps_floor,
            clusters: self.clusters.map(|c| c == OnOff::On),
            passes: self.passes,
            shift: self.shift.map(|s| match s {
                ShiftArg::Normal => ShiftKind::Normal,
                ShiftArg::Full => ShiftKind::Full,
            }),
            smoother: self.smoother.map(|s| match s {
                SmootherArg::Taubin => Smoother::Taubin,
                SmootherArg::Laplacian => Smoother::Laplacian,
            }),
            radius: self.radius,
            min_neighbours: self.min_neighbours,
        }
    }

    /// Converts the flags into a validated configuration (no I/O).
    pub fn into_config(self) -> Result<Config, pointsieve::Error> {
        let params = self.method_options().params()?;
        let mode = match self.mode {
            ModeArg::Remove => Mode::Remove,
            ModeArg::Classify => Mode::Classify,
            ModeArg::Withheld => Mode::Withheld,
            ModeArg::Score => Mode::Score,
            ModeArg::Smooth => Mode::Smooth,
        };
        let cfg = Config {
            inputs: self.inputs,
            output: Output {
                path: self.output,
                mode,
                class: self.class,
                allow_precision_loss: self.allow_precision_loss,
                las_scale: self.las_scale,
                format: self.format.map(|f| match f {
                    FormatArg::Las => config::Kind::Las,
                    FormatArg::Laz => config::Kind::Laz,
                    FormatArg::Copc => config::Kind::Copc,
                    FormatArg::Ply => config::Kind::Ply,
                }),
            },
            params,
            ignore_classes: self.ignore_class,
            include_withheld: self.include_withheld,
            truth_classes: self.truth_class,
            threads: self.threads,
            memory: self.memory.unwrap_or(DEFAULT_MEMORY),
            chunk_points: self.chunk_points,
            report: self.report,
            plot: self.plot,
            map: self.map,
            quiet: self.quiet,
            verbose: self.verbose,
            allow_mixed_crs: self.allow_mixed_crs,
        };
        cfg.validate()?;
        Ok(cfg)
    }
}
