//! The output plan: every path a run will write (outputs, report, plot, scratch
//! folder), resolved and checked against every input and against each other before
//! the first point is read. A run that cannot write what it was asked to write fails
//! here, with exit code 2 and nothing written.

use crate::config::{Config, Mode};
use crate::stdin;
use crate::vpc::Vpc;
use pointsieve_core::{Error, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Output formats, from the extension.
pub use pointsieve_io::output::Kind;

/// One input of the run, after `.vpc` files were expanded into their tiles.
#[derive(Debug, Clone, PartialEq)]
pub struct Input {
    /// The file, or `-` for standard input.
    pub path: PathBuf,
    /// The `.vpc` it is a tile of (an index into [`OutputPlan::vpcs`]).
    pub vpc: Option<usize>,
}

impl Input {
    /// True for standard input.
    pub fn is_stdin(&self) -> bool {
        crate::stdin::is_stdin(&self.path)
    }
}

/// A `.vpc` among the inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct VpcPlan {
    /// The parsed file.
    pub vpc: Vpc,
    /// Where its tiles start in [`OutputPlan::inputs`] (they are consecutive).
    pub first: usize,
    /// With `-o DIR`: the `.vpc` written over the outputs (`DIR/` + its file name).
    pub output: Option<PathBuf>,
}

/// Where everything of a run goes.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputPlan {
    /// The inputs in order, `.vpc` files replaced by their tiles.
    pub inputs: Vec<Input>,
    /// The `.vpc` files among the inputs.
    pub vpcs: Vec<VpcPlan>,
    /// One output per input, in input order (for `-o -`, the staging file).
    pub outputs: Vec<PathBuf>,
    /// `-o -`: the one output is copied to stdout after the run.
    pub to_stdout: bool,
    /// The JSON report.
    pub report: Option<PathBuf>,
    /// The SVG plot.
    pub plot: Option<PathBuf>,
    /// The removal map (`.png` or `.svg`, checked).
    pub map: Option<PathBuf>,
    /// The folder the scratch folder is created in.
    pub scratch_parent: PathBuf,
}

/// The folder a path's file goes in (`.` for a bare name).
pub fn parent_of(p: &Path) -> PathBuf {
    match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// What identifies an existing file: device and inode on Unix (hard and symbolic links
/// name the same file), the canonical path elsewhere; `None` if it does not exist.
#[cfg(unix)]
type FileKey = (u64, u64);
#[cfg(not(unix))]
type FileKey = PathBuf;

fn file_key(p: &Path) -> Option<FileKey> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        std::fs::metadata(p).ok().map(|m| (m.dev(), m.ino()))
    }
    #[cfg(not(unix))]
    {
        p.canonicalize().ok()
    }
}

/// The path a written file will have, for comparing planned paths with each other (the
/// file may not exist yet): its folder resolved, its name kept.
fn resolved(p: &Path) -> PathBuf {
    let dir = parent_of(p);
    let dir = dir.canonicalize().unwrap_or(dir);
    match p.file_name() {
        Some(n) => dir.join(n),
        None => dir,
    }
}

fn refuse(msg: String) -> Error {
    Error::Config(msg)
}

/// Checks one path the run will create or replace: `what` names it in messages
/// ("output", "--report", "--plot", "--map").
fn check_target(p: &Path, what: &str) -> Result<()> {
    let s = p.as_os_str().to_string_lossy();
    if s.ends_with('/') || p.file_name().is_none() {
        return Err(refuse(format!(
            "{}: {what} names a folder, not a file",
            p.display()
        )));
    }
    if let Ok(m) = std::fs::symlink_metadata(p) {
        if m.file_type().is_symlink() {
            return Err(refuse(format!(
                "{}: {what} is a symbolic link; refusing to replace it (name the file it points to)",
                p.display()
            )));
        }
        if !m.is_file() {
            return Err(refuse(format!(
                "{}: {what} exists and is not a regular file; refusing to replace it",
                p.display()
            )));
        }
    }
    let dir = parent_of(p);
    match std::fs::metadata(&dir) {
        Ok(m) if m.is_dir() => {}
        _ => {
            return Err(refuse(format!(
                "{}: the folder of {what} {} does not exist",
                dir.display(),
                p.display()
            )));
        }
    }
    if !writable(&dir) {
        return Err(refuse(format!(
            "{}: the folder of {what} {} is not writable",
            dir.display(),
            p.display()
        )));
    }
    Ok(())
}

/// True if files can be created in `dir`. `access()` alone is not enough: for root it
/// ignores the permission bits, yet some folders refuse new files to everyone (`/proc`,
/// `/sys`), and a report refused there came only after all passes. So a probe file is
/// created and removed at once.
fn writable(dir: &Path) -> bool {
    use std::os::unix::ffi::OsStrExt;
    let Ok(c) = std::ffi::CString::new(dir.as_os_str().as_bytes()) else {
        return false;
    };
    // SAFETY: access() only reads the NUL-terminated path it is given.
    if unsafe { libc::access(c.as_ptr(), libc::W_OK | libc::X_OK) } != 0 {
        return false;
    }
    let probe = dir.join(pointsieve_io::names::temp_name("probe"));
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
    {
        Ok(f) => {
            drop(f);
            let _ = std::fs::remove_file(&probe);
            true
        }
        // A file of that name exists, so files can be created here.
        Err(e) => e.kind() == std::io::ErrorKind::AlreadyExists,
    }
}

impl OutputPlan {
    /// Resolves and checks every path of `cfg` (no point is read; only file metadata).
    pub fn make(cfg: &Config) -> Result<OutputPlan> {
        let (inputs, mut vpcs) = expand(&cfg.inputs)?;
        refuse_repeated(&inputs)?;
        let out = &cfg.output.path;
        let to_stdout = out.as_os_str() == "-";
        if to_stdout && std::io::IsTerminal::is_terminal(&std::io::stdout()) {
            // As gzip and zstd refuse: binary LAS would garble the terminal.
            return Err(Error::Config(
                "-o -: standard output is a terminal; redirect it to a file (> out.las) or a pipe"
                    .into(),
            ));
        }
        let single = to_stdout || (inputs.len() == 1 && !out.is_dir());
        if single {
            check_format_flag(cfg.output.format, out, to_stdout)?;
        }
        let outputs = if single || inputs.len() == 1 && inputs[0].is_stdin() {
            single_output(out, &inputs, vpcs.is_empty(), to_stdout)?
        } else {
            folder_outputs(out, &inputs, &mut vpcs, cfg.output.format)?
        };
        for p in &outputs {
            check_output(p, cfg.output.mode, to_stdout)?;
        }
        plan_side_files(cfg, &outputs, &vpcs)?;
        refuse_overwriting_inputs(cfg, &inputs, &vpcs, &outputs)?;
        let scratch_parent = parent_of(&outputs[0]);
        Ok(OutputPlan {
            inputs,
            vpcs,
            outputs,
            to_stdout,
            report: cfg.report.clone(),
            plot: cfg.plot.clone(),
            map: cfg.map.clone(),
            scratch_parent,
        })
    }
}

/// The same file given twice (or a hard link to it) would double every point. Keyed once
/// per input: a .vpc of thousands of tiles is not compared pairwise.
fn refuse_repeated(inputs: &[Input]) -> Result<()> {
    let mut seen: HashMap<FileKey, &Path> = HashMap::new();
    for a in inputs.iter().filter(|i| !i.is_stdin()) {
        if let Some(k) = file_key(&a.path) {
            if let Some(b) = seen.get(&k) {
                return Err(refuse(format!(
                    "{} and {} are the same file: give each input once",
                    b.display(),
                    a.path.display()
                )));
            }
            seen.insert(k, &a.path);
        }
    }
    Ok(())
}

/// `--format` names the format of the outputs in `-o DIR`: with one output named by
/// `-o FILE` (or `-o -`, LAS), it must agree with that name.
fn check_format_flag(format: Option<Kind>, out: &Path, to_stdout: bool) -> Result<()> {
    let Some(k) = format else {
        return Ok(());
    };
    let given = if to_stdout {
        Some(Kind::Las)
    } else {
        Kind::of(out)
    };
    if given == Some(k) {
        return Ok(());
    }
    let what = if to_stdout {
        "-o - writes LAS to stdout".to_string()
    } else {
        format!("{}: its extension names its format", out.display())
    };
    Err(refuse(format!(
        "--format {} names the format of the outputs in -o DIR; {what}",
        k.name()
    )))
}

/// The one output of `-o FILE` or `-o -` (staged in a temporary file: the header is
/// patched at the end, then copied out).
fn single_output(
    out: &Path,
    inputs: &[Input],
    no_vpc: bool,
    to_stdout: bool,
) -> Result<Vec<PathBuf>> {
    if to_stdout {
        if inputs.len() != 1 {
            return Err(refuse(format!(
                "-o - (stdout) takes exactly one input, got {}{}",
                inputs.len(),
                if no_vpc {
                    ""
                } else {
                    " (tiles of the .vpc counted)"
                }
            )));
        }
        let name = format!("pointsieve-stdout-{}.las", std::process::id());
        return Ok(vec![std::env::temp_dir().join(name)]);
    }
    if !out.is_dir() {
        return Ok(vec![out.to_path_buf()]);
    }
    Err(refuse(format!(
        "{}: standard input (-) has no file name to write under in a folder: give -o FILE or -o -",
        out.display()
    )))
}

/// The outputs of `-o DIR`: each input's file name in the folder (its stem with the
/// format's ending under `--format`), distinct; each `.vpc`'s written copy beside them.
fn folder_outputs(
    out: &Path,
    inputs: &[Input],
    vpcs: &mut [VpcPlan],
    format: Option<Kind>,
) -> Result<Vec<PathBuf>> {
    if !out.is_dir() {
        return Err(refuse(format!(
            "{}: with several inputs{}, -o must be an existing folder",
            out.display(),
            if vpcs.is_empty() {
                ""
            } else {
                " (a .vpc's tiles)"
            }
        )));
    }
    let paths: Vec<PathBuf> = inputs
        .iter()
        .map(|i| out.join(output_name(i, format)))
        .collect();
    let mut first: HashMap<&PathBuf, usize> = HashMap::new();
    for (i, p) in paths.iter().enumerate() {
        if let Some(&j) = first.get(p) {
            return Err(refuse(format!(
                "{} and {} would both be written to {}: inputs in one run need distinct file names",
                shown(&inputs[j]),
                shown(&inputs[i]),
                p.display()
            )));
        }
        first.insert(p, i);
    }
    for v in vpcs {
        v.output = Some(out.join(v.vpc.path.file_name().unwrap_or_default()));
    }
    Ok(paths)
}

/// An input's output file name in `-o DIR`, as the file system has it (a non-UTF-8 name
/// stays itself); with `--format`, the input's stem with the format's ending.
fn output_name(i: &Input, format: Option<Kind>) -> std::ffi::OsString {
    let name: std::ffi::OsString = if i.is_stdin() {
        STDIN_OUTPUT.into()
    } else {
        i.path.file_name().unwrap_or_default().to_os_string()
    };
    let Some(k) = format else {
        return name;
    };
    let mut stem: std::ffi::OsString = match name.to_str() {
        Some(s) => Kind::stem(s).into(),
        None => Path::new(&name).file_stem().unwrap_or_default().into(),
    };
    stem.push(k.suffix());
    stem
}

/// One output: a known format that can hold the mode, in a folder that can take it.
fn check_output(p: &Path, mode: Mode, to_stdout: bool) -> Result<()> {
    let kind = Kind::of(p).ok_or_else(|| {
        refuse(format!(
            "{}: output must end in .las, .laz, .copc.laz, .ply or .e57",
            p.display()
        ))
    })?;
    if kind == Kind::Ply && mode == Mode::Withheld {
        return Err(refuse(format!(
            "{}: --mode withheld needs LAS/LAZ output (PLY has no withheld flag)",
            p.display()
        )));
    }
    if kind == Kind::E57 && !matches!(mode, Mode::Remove | Mode::Classify) {
        return Err(refuse(format!(
            "{}: --mode {} needs LAS/LAZ/PLY output (E57 output takes remove, or \
             classify through the scans' invalid state)",
            p.display(),
            mode.name()
        )));
    }
    if to_stdout {
        // `-o -` is staged in the temporary folder: say that folder, not a file the user
        // never gave.
        let tmp = parent_of(p);
        if !tmp.is_dir() {
            return Err(refuse(format!(
                "-o -: the temporary folder {} (TMPDIR) does not exist; standard output is staged there",
                tmp.display()
            )));
        }
    }
    check_target(p, "output")
}

/// The written `.vpc` files, the report, the plot and the map: each writable, and none
/// the same path as an output or another of them.
fn plan_side_files(cfg: &Config, outputs: &[PathBuf], vpcs: &[VpcPlan]) -> Result<()> {
    let mut planned: Vec<(PathBuf, String)> = outputs
        .iter()
        .map(|p| (resolved(p), format!("the output {}", p.display())))
        .collect();
    for p in vpcs.iter().filter_map(|v| v.output.as_ref()) {
        check_target(p, "the written .vpc")?;
        let r = resolved(p);
        if let Some((_, other)) = planned.iter().find(|(q, _)| *q == r) {
            return Err(refuse(format!(
                "{}: the .vpc over the outputs would overwrite {other}",
                p.display()
            )));
        }
        planned.push((r, format!("the written .vpc {}", p.display())));
    }
    if let Some(p) = &cfg.map
        && crate::map::Format::of(p).is_none()
    {
        return Err(refuse(format!(
            "{}: --map must end in .png or .svg",
            p.display()
        )));
    }
    for (p, what) in [
        (&cfg.report, "--report"),
        (&cfg.plot, "--plot"),
        (&cfg.map, "--map"),
    ] {
        let Some(p) = p else { continue };
        check_target(p, what)?;
        let r = resolved(p);
        if let Some((_, other)) = planned.iter().find(|(q, _)| *q == r) {
            return Err(refuse(format!(
                "{}: {what} would overwrite {other}",
                p.display()
            )));
        }
        planned.push((r, format!("{what} {}", p.display())));
    }
    Ok(())
}

/// Nothing the run writes may be an input (by inode: hard links count). The inputs on
/// disk (the files and tiles, and the .vpc files themselves) are keyed and resolved once,
/// the first of each kept (the one a message names).
fn refuse_overwriting_inputs(
    cfg: &Config,
    inputs: &[Input],
    vpcs: &[VpcPlan],
    outputs: &[PathBuf],
) -> Result<()> {
    let mut by_key: HashMap<FileKey, &Path> = HashMap::new();
    let mut by_resolved: HashMap<PathBuf, &Path> = HashMap::new();
    let on_disk = inputs
        .iter()
        .filter(|i| !i.is_stdin())
        .map(|i| i.path.as_path())
        .chain(vpcs.iter().map(|v| v.vpc.path.as_path()));
    for i in on_disk {
        if let Some(k) = file_key(i) {
            by_key.entry(k).or_insert(i);
        }
        by_resolved.entry(resolved(i)).or_insert(i);
    }
    let written = cfg
        .report
        .iter()
        .map(|p| (p, "--report"))
        .chain(cfg.plot.iter().map(|p| (p, "--plot")))
        .chain(cfg.map.iter().map(|p| (p, "--map")))
        .chain(outputs.iter().map(|p| (p, "output")))
        .chain(
            vpcs.iter()
                .filter_map(|v| v.output.as_ref())
                .map(|p| (p, "the written .vpc")),
        );
    for (p, what) in written {
        let hit = file_key(p)
            .and_then(|k| by_key.get(&k))
            .or_else(|| by_resolved.get(&resolved(p)));
        if let Some(i) = hit {
            return Err(refuse(format!(
                "{}: refusing to overwrite the input {} ({what})",
                p.display(),
                i.display()
            )));
        }
    }
    Ok(())
}

/// The output's file name for standard input among several inputs with `-o DIR`.
pub const STDIN_OUTPUT: &str = "stdin.las";

/// An input as messages name it.
fn shown(i: &Input) -> String {
    if i.is_stdin() {
        stdin::NAME.into()
    } else {
        i.path.display().to_string()
    }
}

/// Replaces each `.vpc` among `given` by its tiles (each checked to exist, so a missing
/// tile fails before any work) and checks that standard input appears at most once.
fn expand(given: &[PathBuf]) -> Result<(Vec<Input>, Vec<VpcPlan>)> {
    let mut inputs = Vec::new();
    let mut vpcs: Vec<VpcPlan> = Vec::new();
    let mut dashes = 0;
    for g in given {
        if stdin::is_stdin(g) {
            dashes += 1;
            if dashes > 1 {
                return Err(refuse("- (standard input) may be given only once".into()));
            }
            if stdin::is_terminal() {
                return Err(refuse(
                    "- reads LAS or LAZ from standard input, but standard input is a terminal (pipe a file in)".into(),
                ));
            }
            inputs.push(Input {
                path: g.clone(),
                vpc: None,
            });
        } else if crate::vpc::is_vpc(g) {
            let vpc = Vpc::read(g)?;
            for t in &vpc.tiles {
                match std::fs::metadata(&t.path) {
                    Ok(m) if m.is_file() => {}
                    Ok(_) => {
                        return Err(Error::bad(
                            &t.path,
                            format!("tile {} of {} is not a regular file", t.href, g.display()),
                        ));
                    }
                    Err(e) => {
                        return Err(Error::bad(
                            &t.path,
                            format!("tile {} of {} cannot be opened: {e}", t.href, g.display()),
                        ));
                    }
                }
            }
            let idx = vpcs.len();
            let first = inputs.len();
            inputs.extend(vpc.tiles.iter().map(|t| Input {
                path: t.path.clone(),
                vpc: Some(idx),
            }));
            vpcs.push(VpcPlan {
                vpc,
                first,
                output: None,
            });
        } else {
            inputs.push(Input {
                path: g.clone(),
                vpc: None,
            });
        }
    }
    Ok((inputs, vpcs))
}
