//! The `pointsieve` binary: parse, call the library, report, exit with a code. The
//! Python module compiles this file too (`pointsieve._native.run`), so that a Dask worker
//! runs the steps of a sharded run without a separate binary.

mod cli;
mod synth;

use clap::Parser;
use cli::{Cli, Command};
use std::process::ExitCode;

/// Progress bars on stderr (hidden when stderr is not a terminal, or with --quiet), and
/// with --verbose a line per step with the seconds since the start.
struct Bars {
    bar: indicatif::ProgressBar,
    /// The start of the run, when steps are logged.
    log: Option<std::time::Instant>,
}

impl Bars {
    fn new(quiet: bool, verbose: bool) -> Bars {
        use std::io::IsTerminal;
        let bar = if quiet || !std::io::stderr().is_terminal() {
            indicatif::ProgressBar::hidden()
        } else {
            indicatif::ProgressBar::new(0)
        };
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{msg:>10} [{bar:40}] {pos}/{len} ({eta} left)",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        Bars {
            bar,
            log: verbose.then(std::time::Instant::now),
        }
    }
}

impl pointsieve::Progress for Bars {
    fn stage(&self, name: &str, total: u64) {
        self.bar.reset();
        self.bar.set_length(total);
        self.bar.set_message(name.to_string());
    }
    fn inc(&self, n: u64) {
        self.bar.inc(n);
    }
    fn finish(&self) {
        self.bar.finish_and_clear();
    }
    fn log(&self, line: &str) {
        if let Some(t0) = self.log {
            let t = t0.elapsed().as_secs_f64();
            // Above the bar when there is one; a plain line otherwise.
            self.bar
                .suspend(|| eprintln!("pointsieve: [{t:9.1} s] {line}"));
        }
    }
}

fn main() -> ExitCode {
    ExitCode::from(main_with(std::env::args_os().collect()))
}

/// The binary on `argv` (the program name first): its exit code. Installs the panic
/// hook and the Ctrl-C/SIGTERM handler, so it is for a process of its own (the binary,
/// or `python -m pointsieve.cli`).
pub fn main_with(argv: Vec<std::ffi::OsString>) -> u8 {
    // The LAZ decoder panics on some corrupt data; those panics are caught and reported
    // as "corrupt LAZ data" errors, so their default message would only add noise.
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let in_laz = info
            .location()
            .is_some_and(|l| l.file().contains("/laz-") || l.file().contains("\\laz-"));
        if !in_laz {
            default_hook(info);
        }
    }));
    // The run's context: the signal handler holds clones of its token and registry.
    // First Ctrl-C / SIGTERM: stop at the next block or chunk and clean up. Second: now.
    let cancel = pointsieve::Cancel::new();
    let temps = pointsieve::io::Temps::new();
    {
        let (cancel, temps) = (cancel.clone(), temps.clone());
        let _ = ctrlc::set_handler(move || {
            if cancel.is_requested() {
                temps.remove_all();
                std::process::exit(1);
            }
            cancel.request();
        });
    }
    let cli = match Cli::try_parse_from(&argv) {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return code;
        }
    };
    match run(cli, &argv, cancel, temps) {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("pointsieve: error: {e}");
            exit_code(&e)
        }
    }
}

/// The exit status of a failed command: 2 for bad usage or bad input (nothing was
/// done), 3 for a shard step that needs a merge first (a driver merges, then reruns
/// it), 1 for every other failure.
fn exit_code(e: &pointsieve::Error) -> u8 {
    use pointsieve::Error;
    match e {
        Error::Config(_) | Error::BadInput { .. } => 2,
        _ if pointsieve::shard::NeedsMerge::of(e).is_some() => 3,
        Error::Io { .. }
        | Error::Interrupted
        | Error::Internal(_)
        | Error::Shard(_)
        | Error::Stopped(_) => 1,
    }
}

/// The plan of a sharded run and its configuration, re-parsed from the recorded
/// arguments with paths made absolute.
fn load_plan(
    shared: &std::path::Path,
) -> Result<(pointsieve::shard::ShardPlan, pointsieve::config::Valid), pointsieve::Error> {
    let plan = pointsieve::shard::load(shared)?;
    let argv = std::iter::once("pointsieve-plan".to_string()).chain(plan.args.iter().cloned());
    let re = cli::Replan::try_parse_from(argv).map_err(|e| {
        pointsieve::Error::Config(format!("plan.json: arguments do not parse: {e}"))
    })?;
    let mut cfg = re.plan.denoise.into_config()?.into_inner();
    pointsieve::shard::fix_paths(&mut cfg, &plan);
    Ok((plan, cfg.validate()?))
}

/// Runs `f` in a thread pool of the configuration's size (as `denoise` does).
fn in_pool<T: Send>(
    cfg: &pointsieve::Config,
    f: impl FnOnce() -> Result<T, pointsieve::Error> + Send,
) -> Result<T, pointsieve::Error> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(cfg.threads)
        .build()
        .map_err(|e| pointsieve::Error::Internal(format!("thread pool: {e}")))?;
    pool.install(f)
}

/// `pointsieve denoise`: the run, then its warnings, notes, passes and summary.
fn denoise(
    args: cli::DenoiseArgs,
    cancel: pointsieve::Cancel,
    temps: pointsieve::io::Temps,
) -> Result<(), pointsieve::Error> {
    let cfg = args.into_config()?;
    let bars = Bars::new(cfg.quiet, cfg.verbose);
    let cx = pointsieve::RunContext {
        cancel,
        temps,
        progress: &bars,
    };
    // The report and the plot are written by the run, with its outputs.
    let report = pointsieve::run(&cfg, &cx)?;
    for w in &report.warnings {
        eprintln!("pointsieve: warning: {w}");
    }
    let unlabelled = report
        .truth
        .as_ref()
        .and_then(|t| t.nothing_labelled(&cfg.truth_classes));
    if let Some(w) = &unlabelled {
        eprintln!("pointsieve: warning: {w}");
    }
    if !cfg.quiet {
        for n in &report.notes {
            eprintln!("pointsieve: {n}");
        }
    }
    if !cfg.quiet {
        for p in &report.passes {
            eprintln!("{}", report.stage_line(p));
        }
        if let Some(t) = report.truth.as_ref().filter(|_| unlabelled.is_none()) {
            eprintln!(
                "truth: {} labelled; precision {:.3}, recall {:.3}, F1 {:.3}",
                t.labelled, t.overall.precision, t.overall.recall, t.overall.f1
            );
        }
        eprintln!("{}", report.summary());
        for line in report.written_lines(&cfg) {
            eprintln!("{line}");
        }
    }
    Ok(())
}

/// `pointsieve synth`: a generated cloud as LAS 1.2.
fn synth(a: cli::SynthArgs) -> Result<(), pointsieve::Error> {
    let kind = synth::SynthKind::parse(&a.kind).ok_or_else(|| {
        pointsieve::Error::Config(format!(
            "unknown synth kind {:?}: use plane, cylinder, sphere or scene",
            a.kind
        ))
    })?;
    // It writes LAS 1.2 only: another extension would name LAS bytes wrongly.
    let is_las = a
        .output
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("las"));
    if !is_las {
        return Err(pointsieve::Error::Config(format!(
            "{}: synth writes LAS 1.2 only: give an output ending in .las",
            a.output.display()
        )));
    }
    let n = synth::write_synth_las(kind, a.points, a.seed, &a.output, 50_000_000)?;
    eprintln!(
        "wrote {n} points to {} (noise has class 7)",
        a.output.display()
    );
    Ok(())
}

fn run(
    cli: Cli,
    argv: &[std::ffi::OsString],
    cancel: pointsieve::Cancel,
    temps: pointsieve::io::Temps,
) -> Result<(), pointsieve::Error> {
    match cli.command {
        Command::Denoise(args) => denoise(*args, cancel, temps),
        Command::Synth(a) => synth(a),
        Command::Plan(a) => plan(*a, argv, cancel, temps),
        Command::Shard(a) => shard(a, cancel, temps),
        Command::Merge(a) => merge(a, temps),
        Command::Write(a) => write(a, cancel, temps),
        Command::Info(a) => info(a),
    }
}

/// `plan`: checks a denoise, cuts the cloud into shards, and prints one JSON line for
/// drivers.
fn plan(
    a: cli::PlanArgs,
    argv: &[std::ffi::OsString],
    cancel: pointsieve::Cancel,
    temps: pointsieve::io::Temps,
) -> Result<(), pointsieve::Error> {
    // Recorded as given (after `plan`), re-parsed by every step; `--resume` is
    // how this plan is made, not part of the run.
    let resume = a.resume;
    let mut args = Vec::new();
    for x in argv.iter().skip(2) {
        let x = x.to_str().ok_or_else(|| {
            pointsieve::Error::Config(format!(
                "{}: a sharded run records its arguments as text (UTF-8)",
                x.to_string_lossy()
            ))
        })?;
        if !(resume && x == "--resume") {
            args.push(x.to_string());
        }
    }
    let shared = a.shared.clone();
    let size = match (a.shard_points, a.shards) {
        (_, Some(n)) => pointsieve::shard::ShardSize::Count(n),
        (p, None) => pointsieve::shard::ShardSize::Points(p),
    };
    let cfg = a.denoise.into_config()?;
    let cx = silent(cancel, temps);
    let s = pointsieve::shard::plan(&cfg, &shared, size, args, resume, &cx)?;
    // One line for drivers: the run id and the shard count.
    json_line(serde_json::json!({
        "run": s.plan.run,
        "shards": s.plan.shards.len(),
        "points": s.plan.participating,
        "passes": s.plan.passes,
        "inputs": s.plan.inputs.len(),
        "seconds": millis(s.seconds),
    }));
    Ok(())
}

/// Prints one JSON object on one line of stdout: what a driver of sharded steps reads.
fn json_line(v: serde_json::Value) {
    println!("{v}");
}

/// Seconds to the millisecond, as the driver lines give them.
fn millis(s: f64) -> f64 {
    (s * 1000.0).round() / 1000.0
}

/// The context of a sharded step: no progress shown (drivers read its JSON line).
fn silent(
    cancel: pointsieve::Cancel,
    temps: pointsieve::io::Temps,
) -> pointsieve::RunContext<'static> {
    pointsieve::RunContext {
        cancel,
        temps,
        progress: &pointsieve::NoProgress,
    }
}

/// `shard`: one pass of one shard, and one JSON line of its counts for drivers.
fn shard(
    a: cli::ShardArgs,
    cancel: pointsieve::Cancel,
    temps: pointsieve::io::Temps,
) -> Result<(), pointsieve::Error> {
    let (plan, cfg) = load_plan(&a.shared)?;
    let cx = silent(cancel, temps);
    let follow = if a.follow {
        if !(a.wait_timeout > 0.0 && a.wait_timeout.is_finite()) {
            return Err(pointsieve::Error::Config(format!(
                "--wait-timeout {}: give a number of seconds above 0",
                a.wait_timeout
            )));
        }
        Some(pointsieve::shard::Follow {
            timeout: std::time::Duration::from_secs_f64(a.wait_timeout),
        })
    } else {
        None
    };
    let s = in_pool(&cfg, || {
        pointsieve::shard::step(&cfg, &a.shared, &plan, a.shard, a.pass, follow, &cx)
    })?;
    json_line(serde_json::json!({
        "shard": a.shard,
        "pass": a.pass,
        "passes": s.passes,
        "core": s.core,
        "loaded": s.loaded,
        "held": s.held,
        "balls": s.balls,
        "read": s.read,
        "attempts": s.attempts,
        "kept": s.kept,
        "halo": s.halo,
        "removed": s.removed,
        "reductions": s.reductions,
        "waited": millis(s.waited),
        "merged": millis(s.merged),
        "merges": s.merges,
        "seconds": millis(s.seconds),
    }));
    Ok(())
}

/// `merge`: merges a reduction of a pass (or ends the pass), and one JSON line for drivers.
fn merge(a: cli::MergeArgs, temps: pointsieve::io::Temps) -> Result<(), pointsieve::Error> {
    let (plan, cfg) = load_plan(&a.shared)?;
    let s = pointsieve::shard::merge(&cfg, &a.shared, &plan, a.pass, &a.key, &temps)?;
    json_line(match &s.end {
        Some(e) => serde_json::json!({
            "pass": e.pass,
            "removed": e.removed,
            "alive": e.alive,
            "next": e.next,
            "seconds": millis(s.seconds),
        }),
        None => serde_json::json!({
            "pass": a.pass,
            "key": a.key,
            "n": s.n,
            "seconds": millis(s.seconds),
        }),
    });
    Ok(())
}

/// `write`: the outputs of a sharded run (all, or one input's).
fn write(
    a: cli::WriteArgs,
    cancel: pointsieve::Cancel,
    temps: pointsieve::io::Temps,
) -> Result<(), pointsieve::Error> {
    let (plan, cfg) = load_plan(&a.shared)?;
    let cx = silent(cancel, temps);
    let done = pointsieve::shard::write(&cfg, &a.shared, &plan, a.input, &cx)?;
    for (p, n) in &done.outputs {
        eprintln!("wrote {n} points to {}", p.display());
    }
    // The truth line (or the warning of nothing labelled) as `denoise` prints it.
    if let Some(t) = &done.truth {
        match t.nothing_labelled(&cfg.truth_classes) {
            Some(w) => eprintln!("pointsieve: warning: {w}"),
            None if !cfg.quiet => eprintln!(
                "truth: {} labelled; precision {:.3}, recall {:.3}, F1 {:.3}",
                t.labelled, t.overall.precision, t.overall.recall, t.overall.f1
            ),
            None => {}
        }
    }
    Ok(())
}

/// `info`: describes each input on stdout.
fn info(a: cli::InfoArgs) -> Result<(), pointsieve::Error> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    for p in &a.inputs {
        let text = pointsieve::info::describe(p, cli::DEFAULT_MEMORY, 10)?;
        match out.write_all(text.as_bytes()).and_then(|_| out.flush()) {
            Ok(()) => {}
            // A closed pipe (`info | head`) is not an error.
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => return Ok(()),
            Err(e) => return Err(pointsieve::Error::io("<stdout>", e)),
        }
    }
    Ok(())
}
