//! `pointsieve._native`: the Python bindings of the pointsieve library. The keyword
//! options are the CLI's flags (underscores for dashes) mapped onto the same
//! `MethodOptions`/`Config` the CLI builds, so defaults, ranges, refusals and their
//! messages are the CLI's. The public wrappers are in `pointsieve/__init__.py`.

use numpy::{PyArray1, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pointsieve::config::{self, Config, MethodName, MethodOptions, Mode, ShiftKind, Smoother};
use pointsieve::memory::{PointsRun, denoise_points};
use pointsieve::options;
use pointsieve::{Cancel, Error, Fault, RunContext};
use pyo3::create_exception;
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};
use std::path::PathBuf;
use std::time::Duration;

/// The `pointsieve` binary's own code (its commands and clap options), compiled into
/// the module so that `python -m pointsieve.cli ARGS` is the binary: a Dask worker needs
/// only the package. Its `main` is unused here.
#[allow(dead_code)]
#[path = "../../src/main.rs"]
mod app;

create_exception!(
    _native,
    PointsieveError,
    PyValueError,
    "A pointsieve error: bad options or input, or a failed run; the message is the CLI's. \
     Its `fault` is the kind of fault of a bad input file ('unreadable', 'not_format', \
     'truncated', 'unsupported', 'malformed'), None for other errors."
);

fn err(e: Error) -> PyErr {
    let fault = e.fault().map(fault_name);
    let pe = config_err(e.to_string());
    if let Some(f) = fault {
        Python::attach(|py| {
            // A fresh exception object: setting an attribute on it cannot fail.
            let _ = pe.value(py).setattr("fault", f);
        });
    }
    pe
}

/// The Python spelling of a kind of fault.
fn fault_name(f: Fault) -> &'static str {
    match f {
        Fault::Unreadable => "unreadable",
        Fault::NotFormat => "not_format",
        Fault::Truncated => "truncated",
        Fault::Unsupported => "unsupported",
        _ => "malformed",
    }
}

fn config_err(msg: String) -> PyErr {
    PointsieveError::new_err(keywords(&msg))
}

/// A message of the shared configuration code with each CLI flag spelled as the Python
/// keyword that sets it (`--allow-mixed-crs` → `allow_mixed_crs=True`, `--k` → `k`,
/// `--lambda` → `lambda_`), so that a Python user is told what to type.
fn keywords(msg: &str) -> String {
    let mut out = String::with_capacity(msg.len());
    let mut rest = msg;
    while let Some(i) = rest.find("--") {
        let name_len = rest[i + 2..]
            .find(|c: char| !(c.is_ascii_lowercase() || c == '-'))
            .unwrap_or(rest.len() - i - 2);
        let name = rest[i + 2..i + 2 + name_len].trim_end_matches('-');
        let starts_word = i == 0 || !rest[..i].ends_with(|c: char| c.is_alphanumeric());
        if name.is_empty() || !starts_word {
            out.push_str(&rest[..i + 2]);
            rest = &rest[i + 2..];
            continue;
        }
        out.push_str(&rest[..i]);
        let opt = options::OPTIONS.iter().find(|o| o.name == name);
        out.push_str(&opt.map_or_else(|| name.replace('-', "_"), |o| o.keyword()));
        rest = &rest[i + 2 + name.len()..];
        // A switch named in prose ("or --allow-mixed-crs to merge") is set with =True.
        if opt.is_some_and(|o| o.value.is_none()) && !rest.starts_with(':') {
            out.push_str("=True");
        }
    }
    out.push_str(rest);
    out
}

/// Which function's keywords: the option table's `points` or `files` front.
#[derive(Clone, Copy)]
enum Function {
    /// `denoise` (coordinates in memory).
    Denoise,
    /// `denoise_files`.
    DenoiseFiles,
}

impl Function {
    fn name(self) -> &'static str {
        match self {
            Function::Denoise => "denoise",
            Function::DenoiseFiles => "denoise_files",
        }
    }

    /// Whether the table gives this function the option.
    fn takes(self, o: &options::Opt) -> bool {
        match self {
            Function::Denoise => o.fronts.points,
            Function::DenoiseFiles => o.fronts.files,
        }
    }

    /// The options of the table this function takes, by their keyword.
    fn keywords(self) -> Vec<String> {
        options::OPTIONS
            .iter()
            .filter(|o| self.takes(o))
            .map(|o| o.keyword())
            .collect()
    }
}

/// The keyword options, taken one by one (each an option of the table that the function
/// takes); what is left at the end is refused.
struct Options<'py> {
    dict: Option<Bound<'py, PyDict>>,
    function: Function,
    /// The keywords looked at, aliases included.
    used: Vec<String>,
    /// The options of the table read.
    read: Vec<String>,
}

impl<'py> Options<'py> {
    fn new(dict: Option<&Bound<'py, PyDict>>, function: Function) -> Options<'py> {
        Options {
            dict: dict.cloned(),
            function,
            used: Vec::new(),
            read: Vec::new(),
        }
    }

    /// The value of the option `name` of the table (given as its keyword, or its alias
    /// such as `lambda` for `lambda_`); `None` as a value is "not given".
    fn get(&mut self, name: &str) -> PyResult<Option<Bound<'py, PyAny>>> {
        let opt = options::get(name);
        debug_assert!(
            self.function.takes(opt),
            "{name} is not a keyword of {} in the option table",
            self.function.name()
        );
        self.read.push(name.to_string());
        let keys = opt.keywords();
        let Some(d) = &self.dict else {
            return Ok(None);
        };
        let mut found = None;
        for k in &keys {
            self.used.push(k.clone());
            if let Some(v) = d.get_item(k)? {
                if found.is_some() {
                    return Err(PyTypeError::new_err(format!(
                        "{} given twice (as {})",
                        keys[0],
                        keys.join(" and ")
                    )));
                }
                found = Some(v);
            }
        }
        Ok(found.filter(|v| !v.is_none()))
    }

    /// The CLI's flag for an option of the table.
    fn flag(name: &str) -> String {
        options::get(name).flag()
    }

    /// clap's value name for an option of the table (`--eps-floor <EPS_FLOOR>`).
    fn metavar(name: &str) -> String {
        name.replace('-', "_").to_ascii_uppercase()
    }

    /// clap's wording for a value it cannot parse.
    fn invalid(name: &str, v: &Bound<'py, PyAny>, why: &str) -> PyErr {
        let shown = v
            .str()
            .map(|s| s.to_string())
            .unwrap_or_else(|_| "?".into());
        config_err(format!(
            "invalid value '{shown}' for '{} <{}>': {why}",
            Self::flag(name),
            Self::metavar(name)
        ))
    }

    fn usize(&mut self, name: &str) -> PyResult<Option<usize>> {
        let Some(v) = self.get(name)? else {
            return Ok(None);
        };
        if v.is_instance_of::<pyo3::types::PyBool>() {
            return Err(Self::invalid(name, &v, "not an integer"));
        }
        match v.extract::<i128>() {
            Ok(i) => usize::try_from(i)
                .map(Some)
                .map_err(|_| Self::invalid(name, &v, "not a non-negative integer")),
            Err(_) => Err(Self::invalid(name, &v, "not an integer")),
        }
    }

    fn f64(&mut self, name: &str) -> PyResult<Option<f64>> {
        let Some(v) = self.get(name)? else {
            return Ok(None);
        };
        if v.is_instance_of::<pyo3::types::PyBool>() || v.is_instance_of::<PyString>() {
            return Err(Self::invalid(name, &v, "not a number"));
        }
        v.extract::<f64>()
            .map(Some)
            .map_err(|_| Self::invalid(name, &v, "not a number"))
    }

    fn bool(&mut self, name: &str) -> PyResult<Option<bool>> {
        let Some(v) = self.get(name)? else {
            return Ok(None);
        };
        v.extract::<bool>()
            .map(Some)
            .map_err(|_| Self::invalid(name, &v, "not True or False"))
    }

    /// One of the CLI's value names (`threshold="paper"`), as clap refuses others.
    fn choice<T: Copy>(&mut self, name: &str, values: &[(&str, T)]) -> PyResult<Option<T>> {
        let Some(v) = self.get(name)? else {
            return Ok(None);
        };
        let s: Option<String> = v.extract().ok();
        match s.and_then(|s| values.iter().find(|(n, _)| *n == s).map(|(_, t)| *t)) {
            Some(t) => Ok(Some(t)),
            None => {
                let names: Vec<&str> = values.iter().map(|(n, _)| *n).collect();
                let shown = v.str().map(|s| s.to_string()).unwrap_or_default();
                Err(config_err(format!(
                    "invalid value '{shown}' for '{} <{}>' [possible values: {}]",
                    Self::flag(name),
                    Self::metavar(name),
                    names.join(", ")
                )))
            }
        }
    }

    fn path(&mut self, name: &str) -> PyResult<Option<PathBuf>> {
        let Some(v) = self.get(name)? else {
            return Ok(None);
        };
        v.extract::<PathBuf>()
            .map(Some)
            .map_err(|_| Self::invalid(name, &v, "not a path"))
    }

    /// A scan position: the CLI's `"X,Y,Z"`, `"poses"` or `"off"`, or three numbers.
    fn scanner(&mut self, name: &str) -> PyResult<Option<config::Scanner>> {
        let Some(v) = self.get(name)? else {
            return Ok(None);
        };
        let text = match v.extract::<String>() {
            Ok(s) => s,
            Err(_) => match v.extract::<[f64; 3]>() {
                Ok([x, y, z]) => format!("{x},{y},{z}"),
                Err(_) => return Err(Self::invalid(name, &v, "not X,Y,Z, poses or off")),
            },
        };
        config::parse_scanner(&text)
            .map(Some)
            .map_err(|why| Self::invalid(name, &v, &why))
    }

    /// A class list: `[2, 7]` or the CLI's `"2,7"`.
    fn classes(&mut self, name: &str) -> PyResult<Vec<u8>> {
        let Some(v) = self.get(name)? else {
            return Ok(Vec::new());
        };
        let bad = |v: &Bound<'py, PyAny>| Self::invalid(name, v, "not a list of classes 0-255");
        if let Ok(s) = v.extract::<String>() {
            return s
                .split(',')
                .map(|c| c.trim().parse::<u8>())
                .collect::<Result<_, _>>()
                .map_err(|_| bad(&v));
        }
        if let Ok(c) = v.extract::<u8>() {
            return Ok(vec![c]);
        }
        v.extract::<Vec<u8>>().map_err(|_| bad(&v))
    }

    /// `memory`: bytes, or a size such as "512MiB".
    fn memory(&mut self) -> PyResult<Option<u64>> {
        let Some(v) = self.get("memory")? else {
            return Ok(None);
        };
        if let Ok(s) = v.extract::<String>() {
            return config::parse_size(&s)
                .map(Some)
                .map_err(|e| Self::invalid("memory", &v, &e));
        }
        if v.is_instance_of::<pyo3::types::PyBool>() {
            return Err(Self::invalid("memory", &v, "not a size"));
        }
        v.extract::<u64>()
            .map(Some)
            .map_err(|_| Self::invalid("memory", &v, "not a size"))
    }

    /// The detector's options: `MethodOptions::params` does the rest, as for the CLI.
    fn method(&mut self) -> PyResult<MethodOptions> {
        Ok(MethodOptions {
            method: self
                .choice(
                    "method",
                    &[
                        ("shift", MethodName::Shift),
                        ("sor", MethodName::Sor),
                        ("radius", MethodName::Radius),
                    ],
                )?
                .unwrap_or_default(),
            k: self.usize("k")?,
            lambda: self.f64("lambda")?,
            mu: self.f64("mu")?,
            iterations: self.usize("iterations")?,
            sigma: self.f64("sigma")?,
            threshold: self.choice(
                "threshold",
                &[
                    ("adaptive", config::Threshold::Adaptive),
                    ("paper", config::Threshold::Paper),
                ],
            )?,
            eps_floor: self.f64("eps-floor")?,
            clusters: match self.get("clusters")? {
                None => None,
                Some(v) if v.is_instance_of::<pyo3::types::PyBool>() => Some(v.extract()?),
                Some(v) => match v.extract::<String>().ok().as_deref() {
                    Some("on") => Some(true),
                    Some("off") => Some(false),
                    _ => {
                        return Err(config_err(format!(
                            "invalid value '{}' for '--clusters <CLUSTERS>' [possible values: on, off]",
                            v.str()?
                        )));
                    }
                },
            },
            passes: self.usize("passes")?,
            shift: self.choice(
                "shift",
                &[("normal", ShiftKind::Normal), ("full", ShiftKind::Full)],
            )?,
            smoother: self.choice(
                "smoother",
                &[
                    ("taubin", Smoother::Taubin),
                    ("laplacian", Smoother::Laplacian),
                ],
            )?,
            radius: self.f64("radius")?,
            min_neighbours: self.usize("min-neighbours")?,
        })
    }

    /// Refuses any keyword not taken, as Python does for an unknown keyword.
    fn finish(self) -> PyResult<()> {
        let function = self.function.name();
        debug_assert!(
            options::OPTIONS
                .iter()
                .filter(|o| self.function.takes(o))
                .all(|o| self.read.iter().any(|r| r == o.name)),
            "{function} does not read every option the table gives it"
        );
        let Some(d) = &self.dict else {
            return Ok(());
        };
        for k in d.keys() {
            let k: String = k.extract()?;
            if !self.used.contains(&k) {
                return Err(PyTypeError::new_err(format!(
                    "{function}() got an unexpected keyword argument '{k}'"
                )));
            }
        }
        Ok(())
    }
}

/// Runs `work` on its own thread without the GIL; meanwhile this thread checks for
/// signals every 50 ms, and a Ctrl-C cancels the run (it stops at its next chunk or
/// block) and is raised once the run has stopped.
fn run_detached<T: Send>(
    py: Python<'_>,
    cancel: &Cancel,
    work: impl FnOnce() -> pointsieve::Result<T> + Send,
) -> PyResult<T> {
    let mut signal: Option<PyErr> = None;
    let r = py.detach(|| {
        std::thread::scope(|s| {
            // The worker's end is signalled (its sender dropped) so that a short run
            // returns at once rather than at the next poll.
            let (tx, rx) = std::sync::mpsc::channel::<()>();
            let h = s.spawn(move || {
                let r = work();
                drop(tx);
                r
            });
            while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) =
                rx.recv_timeout(Duration::from_millis(50))
            {
                if signal.is_none()
                    && let Err(e) = Python::attach(|py| py.check_signals())
                {
                    signal = Some(e);
                    cancel.request();
                }
            }
            h.join()
        })
    });
    match (r, signal) {
        (_, Some(e)) => Err(e),
        (Ok(r), None) => r.map_err(err),
        (Err(p), None) => std::panic::resume_unwind(p),
    }
}

/// Denoises `xyz` (C-contiguous float64, N x 3): returns the removed mask and the
/// run's warnings.
#[pyfunction]
#[pyo3(signature = (xyz, ignore=None, **options))]
fn denoise<'py>(
    py: Python<'py>,
    xyz: PyReadonlyArray2<'py, f64>,
    ignore: Option<PyReadonlyArray1<'py, bool>>,
    options: Option<&Bound<'py, PyDict>>,
) -> PyResult<(Bound<'py, PyArray1<bool>>, Vec<String>)> {
    let mut o = Options::new(options, Function::Denoise);
    let method = o.method()?;
    let threads = o.usize("threads")?;
    let memory = o.memory()?;
    let chunk_points = o.usize("chunk-points")?;
    let quantum = o.f64("quantum")?;
    let scratch = o.path("scratch")?;
    o.finish()?;
    let mut how = PointsRun::new(method.params().map_err(err)?);
    how.threads = threads.unwrap_or(0);
    how.memory = memory.unwrap_or(config::DEFAULT_MEMORY);
    how.chunk_points = chunk_points;
    how.quantum = quantum;
    if let Some(s) = scratch {
        how.scratch_parent = s;
    }
    how.validate().map_err(err)?;

    if xyz.shape()[1] != 3 {
        return Err(config_err(format!(
            "xyz: must be an N x 3 array, got shape {:?}",
            xyz.shape()
        )));
    }
    let flat = xyz
        .as_slice()
        .map_err(|_| config_err("xyz: must be C-contiguous".into()))?;
    let (rows, _) = flat.as_chunks::<3>();
    let ignore_slice = match &ignore {
        Some(a) => Some(
            a.as_slice()
                .map_err(|_| config_err("ignore: must be contiguous".into()))?,
        ),
        None => None,
    };
    let cx = RunContext::quiet();
    let cancel = cx.cancel.clone();
    let res = run_detached(py, &cancel, || {
        denoise_points(rows, ignore_slice, &how, &cx)
    })?;
    let mask: Vec<bool> = res
        .state
        .iter()
        .map(|s| s.removed_pass().is_some())
        .collect();
    Ok((PyArray1::from_vec(py, mask), res.warnings))
}

/// Runs the CLI's `denoise` on files: returns the JSON report (as `--report` writes it).
#[pyfunction]
#[pyo3(signature = (inputs, output, **options))]
fn denoise_files<'py>(
    py: Python<'py>,
    inputs: Vec<PathBuf>,
    output: PathBuf,
    options: Option<&Bound<'py, PyDict>>,
) -> PyResult<String> {
    let mut o = Options::new(options, Function::DenoiseFiles);
    let params = o.method()?.params().map_err(err)?;
    let mut cfg = Config::new(inputs, output, params);
    if let Some(m) = o.choice(
        "mode",
        &[
            ("remove", Mode::Remove),
            ("classify", Mode::Classify),
            ("withheld", Mode::Withheld),
            ("score", Mode::Score),
            ("smooth", Mode::Smooth),
        ],
    )? {
        cfg.output.mode = m;
    }
    if let Some(c) = o.usize("class")? {
        cfg.output.class = u8::try_from(c).map_err(|_| {
            config_err(format!(
                "invalid value '{c}' for '--class <CLASS>': {c} is not in 0..=255"
            ))
        })?;
    }
    cfg.output.allow_precision_loss = o.bool("allow-precision-loss")?.unwrap_or(false);
    cfg.output.las_scale = o.f64("las-scale")?;
    cfg.ignore_classes = o.classes("ignore-class")?;
    cfg.include_withheld = o.bool("include-withheld")?.unwrap_or(false);
    cfg.truth_classes = o.classes("truth-class")?;
    if let Some(s) = o.scanner("scanner")? {
        cfg.scanner = s;
    }
    cfg.threads = o.usize("threads")?.unwrap_or(0);
    cfg.memory = o.memory()?.unwrap_or(config::DEFAULT_MEMORY);
    cfg.chunk_points = o.usize("chunk-points")?;
    cfg.report = o.path("report")?;
    cfg.plot = o.path("plot")?;
    cfg.map = o.path("map")?;
    cfg.output.format = o.choice(
        "format",
        &[
            ("las", config::Kind::Las),
            ("laz", config::Kind::Laz),
            ("copc", config::Kind::Copc),
            ("ply", config::Kind::Ply),
            ("e57", config::Kind::E57),
        ],
    )?;
    cfg.quiet = o.bool("quiet")?.unwrap_or(false);
    cfg.verbose = o.bool("verbose")?.unwrap_or(false);
    cfg.allow_mixed_crs = o.bool("allow-mixed-crs")?.unwrap_or(false);
    o.finish()?;
    let cfg = cfg.validate().map_err(err)?;

    let log = StepLog(std::time::Instant::now());
    let mut cx = RunContext::quiet();
    if cfg.verbose {
        cx.progress = &log;
    }
    let cancel = cx.cancel.clone();
    let report = run_detached(py, &cancel, || pointsieve::run(&cfg, &cx))?;
    Ok(serde_json::to_string(&report).expect("report serialises"))
}

/// `verbose=True`: the CLI's `--verbose` lines on stderr, with the seconds since the start.
struct StepLog(std::time::Instant);

impl pointsieve::Progress for StepLog {
    fn stage(&self, _: &str, _: u64) {}
    fn inc(&self, _: u64) {}
    fn finish(&self) {}
    fn log(&self, line: &str) {
        eprintln!(
            "pointsieve: [{:9.1} s] {line}",
            self.0.elapsed().as_secs_f64()
        );
    }
}

#[cfg(test)]
mod tests {
    use super::keywords;

    #[test]
    fn flags_become_keywords() {
        assert_eq!(
            keywords("a.las and b.las differ: or --allow-mixed-crs to merge anyway"),
            "a.las and b.las differ: or allow_mixed_crs=True to merge anyway"
        );
        assert_eq!(
            keywords("--k: must be in 1..=1000, got 0"),
            "k: must be in 1..=1000, got 0"
        );
        assert_eq!(
            keywords("--lambda applies to --method shift"),
            "lambda_ applies to method shift"
        );
        assert_eq!(
            keywords("invalid value 'x' for '--class <CLASS>'"),
            "invalid value 'x' for 'class_ <CLASS>'"
        );
        assert_eq!(keywords("a--b -- c"), "a--b -- c");
    }
}

/// Runs the `pointsieve` command line on `argv` (the program name first) in this
/// process and returns its exit code, as the binary would exit. It installs the binary's
/// Ctrl-C/SIGTERM handler, so it is for a process of its own (`python -m pointsieve.cli`).
#[pyfunction]
fn run(py: Python<'_>, argv: Vec<std::ffi::OsString>) -> u8 {
    let code = py.detach(|| app::main_with(argv));
    // A Rust program's stdout is flushed when its `main` returns; this library's is
    // not (Python exits, not Rust's runtime), so a last line without a newline would
    // be lost.
    use std::io::Write;
    let _ = std::io::stdout().flush();
    code
}

/// The native part of the `pointsieve` package.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let error = m.py().get_type::<PointsieveError>();
    // Errors that are not about an input file have no kind of fault.
    error.setattr("fault", m.py().None())?;
    m.add("PointsieveError", error)?;
    m.add("DEFAULT_MEMORY", config::DEFAULT_MEMORY)?;
    // The keywords of each function, from the option table (the tests check the
    // functions take exactly these).
    let keywords = PyDict::new(m.py());
    for f in [Function::Denoise, Function::DenoiseFiles] {
        keywords.set_item(f.name(), f.keywords())?;
    }
    m.add("KEYWORDS", keywords)?;
    m.add_function(wrap_pyfunction!(denoise, m)?)?;
    m.add_function(wrap_pyfunction!(denoise_files, m)?)?;
    m.add_function(wrap_pyfunction!(run, m)?)?;
    Ok(())
}
