//! Command-line definitions: the only module that knows clap. Parses flags into a
//! validated [`Config`] (or the other subcommands' arguments) and nothing more.

use clap::{Args, Parser, Subcommand, ValueEnum};
use pointsieve::config::{self, Config, Mode, Output, ShiftKind, Smoother};
use pointsieve::options;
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
    /// Sharded run, last step: write the outputs (all, or one input's), the report, the plot and the map.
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
    /// Cut the cloud into this many shards of about equal points instead (one per
    /// worker, for steps that run with --follow).
    #[arg(long, conflicts_with = "shard_points")]
    pub shards: Option<u64>,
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
    /// Wait for each merge instead of exiting 3 (the last shard to arrive makes it), and
    /// go on with the next passes until the run ends: no pass is computed twice, but
    /// every shard's step must be running at once.
    #[arg(long)]
    pub follow: bool,
    /// With --follow: seconds to wait for one merged value before giving up (exit 1).
    #[arg(long, default_value_t = 3600.0, requires = "follow")]
    pub wait_timeout: f64,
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
    /// Write only this input's output (0-based; refused when the run writes a report, a
    /// plot, a map, truth scores or a .vpc over the outputs, which `write` without it
    /// writes with every output).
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
    /// E57 (from E57 inputs).
    E57,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ModeArg {
    Remove,
    Classify,
    Withheld,
    Score,
    Smooth,
}

/// `pointsieve denoise`. The options' help lines and defaults are the option table's
/// (`pointsieve::options`), which the Python module and docs/cli.md follow too.
#[derive(Debug, Args)]
pub struct DenoiseArgs {
    /// Input LAS, LAZ or PLY files, recognised by their first bytes (several tiles form one cloud); a .vpc virtual point cloud stands for its tiles; - reads LAS/LAZ from standard input (once).
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Output file (one input) or existing folder (several inputs): .las, .laz, .copc.laz (COPC) or .ply (the format follows the extension); - for LAS on stdout.
    #[arg(short, long)]
    pub output: PathBuf,
    #[arg(long, help = options::help("format"), value_enum)]
    pub format: Option<FormatArg>,
    #[arg(long, help = options::help("method"), value_enum, default_value = options::default("method"))]
    pub method: MethodArg,
    #[arg(long, help = options::help("k"))]
    pub k: Option<usize>,
    #[arg(long, help = options::help("lambda"), allow_negative_numbers = true)]
    pub lambda: Option<f64>,
    #[arg(long, help = options::help("mu"), allow_negative_numbers = true)]
    pub mu: Option<f64>,
    #[arg(long, help = options::help("iterations"))]
    pub iterations: Option<usize>,
    #[arg(long, help = options::help("sigma"), allow_negative_numbers = true)]
    pub sigma: Option<f64>,
    #[arg(long, help = options::help("threshold"), value_enum)]
    pub threshold: Option<ThresholdArg>,
    #[arg(long, help = options::help("eps-floor"), allow_negative_numbers = true)]
    pub eps_floor: Option<f64>,
    #[arg(long, help = options::help("clusters"), value_enum)]
    pub clusters: Option<OnOff>,
    #[arg(long, help = options::help("passes"))]
    pub passes: Option<usize>,
    #[arg(long, help = options::help("shift"), value_enum)]
    pub shift: Option<ShiftArg>,
    #[arg(long, help = options::help("smoother"), value_enum)]
    pub smoother: Option<SmootherArg>,
    #[arg(long, help = options::help("radius"), allow_negative_numbers = true)]
    pub radius: Option<f64>,
    #[arg(long, help = options::help("min-neighbours"))]
    pub min_neighbours: Option<usize>,
    #[arg(long, help = options::help("ignore-class"), value_delimiter = ',')]
    pub ignore_class: Vec<u8>,
    #[arg(long, help = options::help("scanner"), value_parser = config::parse_scanner, allow_hyphen_values = true)]
    pub scanner: Option<config::Scanner>,
    #[arg(long, help = options::help("include-withheld"))]
    pub include_withheld: bool,
    #[arg(long, help = options::help("mode"), value_enum, default_value = options::default("mode"))]
    pub mode: ModeArg,
    #[arg(long, help = options::help("class"), default_value = options::default("class"))]
    pub class: u8,
    #[arg(long, help = options::help("truth-class"), value_delimiter = ',')]
    pub truth_class: Vec<u8>,
    #[arg(long, help = options::help("threads"), default_value = options::default("threads"))]
    pub threads: usize,
    #[arg(long, help = options::help("memory"), value_parser = config::parse_size)]
    pub memory: Option<u64>,
    #[arg(long, help = options::help("chunk-points"))]
    pub chunk_points: Option<usize>,
    #[arg(long, help = options::help("report"))]
    pub report: Option<PathBuf>,
    #[arg(long, help = options::help("plot"))]
    pub plot: Option<PathBuf>,
    #[arg(long, help = options::help("map"))]
    pub map: Option<PathBuf>,
    #[arg(long, help = options::help("quiet"), short, conflicts_with = "verbose")]
    pub quiet: bool,
    #[arg(long, help = options::help("verbose"), short)]
    pub verbose: bool,
    #[arg(long, help = options::help("allow-precision-loss"))]
    pub allow_precision_loss: bool,
    #[arg(long, help = options::help("las-scale"), value_name = "STEP")]
    pub las_scale: Option<f64>,
    #[arg(long, help = options::help("allow-mixed-crs"))]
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
    pub fn into_config(self) -> Result<config::Valid, pointsieve::Error> {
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
                    FormatArg::E57 => config::Kind::E57,
                }),
            },
            params,
            ignore_classes: self.ignore_class,
            scanner: self.scanner.unwrap_or_default(),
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
        cfg.validate()
    }
}
