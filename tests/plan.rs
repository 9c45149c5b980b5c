//! The output plan (src/plan.rs): every path a run will write is checked against every
//! input and against each other before the first point is read (issue 12).
//!
//! Each refusal must exit 2 with a message naming the problem, and must come before any
//! work: the runs below ask for 10,000 λ/μ iterations, so a refusal that came only after
//! the passes would take seconds (`the_slow_arguments_really_are_slow` measures it);
//! and the watched folders are byte-identical afterwards (no output, no
//! `.NAME.pointsieve-PID.tmp`, no `.pointsieve-scratch-PID/`, inputs untouched). (The
//! binary prints pass lines only after a successful run, so stderr cannot show whether
//! passes ran; the time limit does.)
//!
//! The last two tests cover the commit step: a run whose later output (or report) fails
//! at write time leaves none of its outputs behind.

mod common;

use common::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Makes the work of a run slow (20,000 smoothing steps over a 30-NN graph, about 3 s of one core) without making
/// a refusal any slower.
const SLOW: &[&str] = &["--iterations", "10000", "--k", "30"];

/// A refusal must come within this (the slow work takes far longer).
const PROMPT: Duration = Duration::from_secs(1);

/// A tilted plane of `n` points with a few far outliers.
fn cloud(n: usize, seed: u64) -> Vec<[f64; 3]> {
    let mut r = Lcg(seed);
    (0..n)
        .map(|i| {
            let (x, y) = (r.next() * 50.0, r.next() * 50.0);
            let z = if i % 97 == 0 {
                5.0 + r.next() * 5.0
            } else {
                0.1 * x + 0.01 * r.next()
            };
            [x, y, z]
        })
        .collect()
}

fn las(path: &Path, seed: u64) -> PathBuf {
    write_las(path, &cloud(4000, seed), None, None);
    path.to_path_buf()
}

/// One entry of a folder snapshot.
#[derive(Debug, PartialEq)]
enum Entry {
    File(Vec<u8>),
    Dir,
    Link(PathBuf),
    Other,
}

/// Everything under `dir` (not following links): names, kinds, bytes, link targets.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Entry> {
    fn walk(base: &Path, d: &Path, out: &mut BTreeMap<PathBuf, Entry>) {
        let Ok(rd) = std::fs::read_dir(d) else { return };
        for e in rd.flatten() {
            let p = e.path();
            let rel = p.strip_prefix(base).unwrap().to_path_buf();
            let m = std::fs::symlink_metadata(&p).unwrap();
            let entry = if m.file_type().is_symlink() {
                Entry::Link(std::fs::read_link(&p).unwrap())
            } else if m.is_dir() {
                walk(base, &p, out);
                Entry::Dir
            } else if m.is_file() {
                Entry::File(std::fs::read(&p).unwrap())
            } else {
                Entry::Other
            };
            out.insert(rel, entry);
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}

/// Names of scratch folders and temporary outputs under `dir`.
fn leftovers(dir: &Path) -> Vec<String> {
    snapshot(dir)
        .keys()
        .map(|p| p.to_string_lossy().into_owned())
        .filter(|n| {
            let base = n.rsplit('/').next().unwrap_or(n);
            base.starts_with(".pointsieve-scratch-")
                || (base.starts_with('.')
                    && base.contains(".pointsieve-")
                    && base.ends_with(".tmp"))
        })
        .collect()
}

/// Runs `denoise ARGS --iterations 10000` and asserts a prompt refusal: exit 2, the
/// message contains `needle`, it comes within [`PROMPT`], and `watch` is byte-identical
/// afterwards.
fn refused_promptly(case: &str, args: &[&str], needle: &str, watch: &Path) {
    let before = snapshot(watch);
    let mut all = vec!["denoise"];
    all.extend_from_slice(args);
    all.extend_from_slice(SLOW);
    let t = Instant::now();
    let o = run(&all);
    let secs = t.elapsed();
    eprintln!("{case}: {all:?}");
    refused(&o, &[needle]);
    assert!(secs < PROMPT, "{case}: refused only after {secs:?}");
    assert_eq!(
        leftovers(watch),
        Vec::<String>::new(),
        "{case}: left behind"
    );
    let after = snapshot(watch);
    assert!(
        before == after,
        "{case}: the folder changed: before {:?}, after {:?}",
        before.keys().collect::<Vec<_>>(),
        after.keys().collect::<Vec<_>>()
    );
}

/// The control: the same input with the slow arguments and nothing wrong takes far
/// longer than [`PROMPT`], so the refusals' time limit means "before the work".
#[test]
fn the_slow_arguments_really_are_slow() {
    let t = TempDir::new("plan-slow");
    let a = las(&t.join("a.las"), 1);
    let out = t.join("o.las");
    let mut args = vec!["denoise", s(&a), "-o", s(&out), "--passes", "1"];
    args.extend_from_slice(SLOW);
    let t0 = Instant::now();
    ok(&args);
    let secs = t0.elapsed();
    assert!(
        secs > 2 * PROMPT,
        "the slow run took only {secs:?}: the refusal tests' time limit proves nothing"
    );
}

/// `--report` naming an input (as given, spelled differently, through a hard link)
/// overwrote that input with the JSON report, exit 0.
#[test]
fn report_naming_an_input_is_refused() {
    let t = TempDir::new("plan-report-input");
    std::fs::create_dir_all(t.join("sub")).unwrap();
    let a = las(&t.join("a.las"), 1);
    let out = t.join("o.las");
    let respelled = t.join("sub/../a.las");
    let link = t.join("a-link.json");
    std::fs::hard_link(&a, &link).unwrap();
    for (case, report) in [
        ("as given", a.clone()),
        ("respelled", respelled),
        ("hard link", link),
    ] {
        refused_promptly(
            case,
            &[s(&a), "-o", s(&out), "--report", s(&report)],
            "refusing to overwrite the input",
            &t.0,
        );
    }
}

/// `--plot` naming an input overwrote it with the SVG, exit 0.
#[test]
fn plot_naming_an_input_is_refused() {
    let t = TempDir::new("plan-plot-input");
    let a = las(&t.join("a.las"), 1);
    let b = las(&t.join("b.las"), 2);
    let out = t.join("out");
    std::fs::create_dir_all(&out).unwrap();
    let link = t.join("b-link.svg");
    std::fs::hard_link(&b, &link).unwrap();
    for (case, plot) in [
        ("first input", &a),
        ("second input", &b),
        ("hard link", &link),
    ] {
        refused_promptly(
            case,
            &[s(&a), s(&b), "-o", s(&out), "--plot", s(plot)],
            "refusing to overwrite the input",
            &t.0,
        );
    }
}

/// The report and the plot on one path (or the report on the output): one would
/// silently replace the other.
#[test]
fn report_plot_and_output_on_one_path_are_refused() {
    let t = TempDir::new("plan-same-target");
    std::fs::create_dir_all(t.join("d")).unwrap();
    let a = las(&t.join("a.las"), 1);
    let out = t.join("o.las");
    let r = t.join("d/r.json");
    let r2 = t.join("d/./r.json");
    refused_promptly(
        "report == plot",
        &[s(&a), "-o", s(&out), "--report", s(&r), "--plot", s(&r)],
        "would overwrite",
        &t.0,
    );
    refused_promptly(
        "report == plot, respelled",
        &[s(&a), "-o", s(&out), "--report", s(&r), "--plot", s(&r2)],
        "would overwrite",
        &t.0,
    );
    refused_promptly(
        "report == output",
        &[s(&a), "-o", s(&out), "--report", s(&out)],
        "would overwrite the output",
        &t.0,
    );
}

/// An output that is a hard link to an input: the input's name would be replaced.
#[test]
fn output_that_is_a_hard_link_to_an_input_is_refused() {
    let t = TempDir::new("plan-out-link");
    let a = las(&t.join("a.las"), 1);
    let out = t.join("o.las");
    std::fs::hard_link(&a, &out).unwrap();
    refused_promptly(
        "hard link",
        &[s(&a), "-o", s(&out)],
        "refusing to overwrite the input",
        &t.0,
    );
    // Several inputs and -o the folder of one of them: its output is the input.
    let d = t.join("d");
    std::fs::create_dir_all(&d).unwrap();
    let b = las(&d.join("b.las"), 2);
    refused_promptly(
        "-o the folder of an input",
        &[s(&a), s(&b), "-o", s(&d)],
        "refusing to overwrite the input",
        &t.0,
    );
}

/// Two inputs with the same file name from different folders, with -o DIR: one output
/// silently replaced the other, exit 0.
#[test]
fn two_inputs_with_one_file_name_are_refused() {
    let t = TempDir::new("plan-same-name");
    for d in ["d1", "d2", "out"] {
        std::fs::create_dir_all(t.join(d)).unwrap();
    }
    let a = las(&t.join("d1/tile.las"), 1);
    let b = las(&t.join("d2/tile.las"), 2);
    let out = t.join("out");
    refused_promptly(
        "same name",
        &[s(&a), s(&b), "-o", s(&out)],
        "distinct file names",
        &t.0,
    );
}

/// The same input twice (as given, through a hard link, a symbolic link, another
/// spelling) would double every point.
#[test]
fn the_same_input_twice_is_refused() {
    let t = TempDir::new("plan-twice");
    std::fs::create_dir_all(t.join("out")).unwrap();
    let a = las(&t.join("a.las"), 1);
    let hard = t.join("hard.las");
    std::fs::hard_link(&a, &hard).unwrap();
    let soft = t.join("soft.las");
    std::os::unix::fs::symlink(&a, &soft).unwrap();
    let respelled = t.join("out/../a.las");
    let out = t.join("out");
    for (case, second) in [
        ("twice", &a),
        ("hard link", &hard),
        ("symbolic link", &soft),
        ("respelled", &respelled),
    ] {
        refused_promptly(
            case,
            &[s(&a), s(second), "-o", s(&out)],
            "are the same file",
            &t.0,
        );
    }
}

/// `--mode withheld` with PLY output (PLY has no withheld flag) was refused only after
/// all passes.
#[test]
fn withheld_mode_with_ply_output_is_refused() {
    let t = TempDir::new("plan-withheld-ply");
    let a = las(&t.join("a.las"), 1);
    let out = t.join("o.ply");
    refused_promptly(
        "withheld to ply",
        &[s(&a), "-o", s(&out), "--mode", "withheld"],
        "--mode withheld needs LAS/LAZ output",
        &t.0,
    );
}

/// An output path that is a symbolic link (to a file that is no input) or a dangling
/// link was refused only after all passes; the link and its target stay as they were.
#[test]
fn output_that_is_a_symbolic_link_is_refused() {
    let t = TempDir::new("plan-out-symlink");
    let a = las(&t.join("a.las"), 1);
    let target = las(&t.join("other.las"), 2);
    let link = t.join("o.las");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    refused_promptly("link", &[s(&a), "-o", s(&link)], "is a symbolic link", &t.0);
    let dangling = t.join("dangling.las");
    std::os::unix::fs::symlink(t.join("nowhere.las"), &dangling).unwrap();
    refused_promptly(
        "dangling link",
        &[s(&a), "-o", s(&dangling)],
        "is a symbolic link",
        &t.0,
    );
    assert!(!t.join("nowhere.las").exists());
}

/// `-o missing.las/` (a folder that does not exist, or a file name with a slash) was
/// refused only after all passes.
#[test]
fn output_with_a_trailing_slash_is_refused() {
    let t = TempDir::new("plan-out-slash");
    let a = las(&t.join("a.las"), 1);
    let out = format!("{}/", t.join("missing.las").display());
    refused_promptly(
        "trailing slash",
        &[s(&a), "-o", &out],
        "names a folder, not a file",
        &t.0,
    );
}

/// A missing folder for `--report` or `--plot` (including a "folder" that is a regular
/// file) was found only after all passes.
#[test]
fn missing_folder_for_report_or_plot_is_refused() {
    let t = TempDir::new("plan-missing-dir");
    let a = las(&t.join("a.las"), 1);
    let out = t.join("o.las");
    let file = t.join("notes.txt");
    std::fs::write(&file, b"a file, not a folder").unwrap();
    for flag in ["--report", "--plot"] {
        for (case, p) in [
            ("missing", t.join("nodir/r.out")),
            ("parent is a file", file.join("r.out")),
        ] {
            refused_promptly(
                &format!("{flag} {case}"),
                &[s(&a), "-o", s(&out), flag, s(&p)],
                "does not exist",
                &t.0,
            );
        }
    }
}

fn running_as_root() -> bool {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() == 0 }
}

/// An unwritable folder for `--report` or `--plot` was found only after all passes.
///
/// `/proc` really refuses new files for every user, root included: `access(W_OK)`
/// says yes to root there (its permission bits are bypassed), but creating a file
/// fails, so the plan must probe by creating one. A `chmod 555` folder is tested too
/// when not running as root (root writes into it regardless, so the case would prove
/// nothing there).
#[test]
fn unwritable_folder_for_report_or_plot_is_refused() {
    use std::os::unix::fs::PermissionsExt;
    let t = TempDir::new("plan-unwritable");
    let a = las(&t.join("a.las"), 1);
    let out = t.join("o.las");
    let mut dirs = vec![PathBuf::from("/proc")];
    let ro = t.join("ro");
    std::fs::create_dir_all(&ro).unwrap();
    std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o555)).unwrap();
    if running_as_root() {
        eprintln!("chmod 555 case skipped: running as root, chmod does not stop root");
    } else {
        dirs.push(ro.clone());
    }
    for d in &dirs {
        for flag in ["--report", "--plot"] {
            let p = d.join(format!("pointsieve-plan-test-{}.out", std::process::id()));
            refused_promptly(
                &format!("{flag} in {}", d.display()),
                &[s(&a), "-o", s(&out), flag, s(&p)],
                "is not writable",
                &t.0,
            );
            assert!(!p.exists());
        }
    }
    std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o755)).unwrap();
}

/// Runs `denoise ARGS` from a shell that first makes `dir/.NAME.pointsieve-PID.tmp` a
/// folder (PID is the shell's, which `exec` hands to pointsieve), so that staging
/// `dir/NAME` fails at write time, after the plan and the passes.
fn run_with_blocked_temp(dir: &Path, name: &str, args: &[&str]) -> std::process::Output {
    std::process::Command::new("/bin/sh")
        .arg("-c")
        .arg(r#"d="$1"; n="$2"; shift 2; mkdir "$d/.$n.pointsieve-$$.tmp" && exec "$@""#)
        .arg("sh")
        .arg(dir)
        .arg(name)
        .arg(env!("CARGO_BIN_EXE_pointsieve"))
        .arg("denoise")
        .args(args)
        .output()
        .expect("run sh")
}

/// Files under `dir` that are not folders.
fn files(dir: &Path) -> Vec<PathBuf> {
    snapshot(dir)
        .into_iter()
        .filter(|(_, e)| *e != Entry::Dir)
        .map(|(p, _)| p)
        .collect()
}

/// Two inputs: the first output is written, the second cannot be staged. The first
/// must not appear: outputs are renamed into place only after all of them succeeded.
#[test]
fn a_later_output_failure_leaves_no_earlier_output() {
    let t = TempDir::new("plan-later-output");
    for d in ["in", "out"] {
        std::fs::create_dir_all(t.join(d)).unwrap();
    }
    let a = las(&t.join("in/a.las"), 1);
    let b = las(&t.join("in/b.las"), 2);
    let out = t.join("out");
    let before = snapshot(&t.join("in"));
    let o = run_with_blocked_temp(&out, "b.las", &[s(&a), s(&b), "-o", s(&out), "-q"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("b.las"), "names the output: {err}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(files(&out), Vec::<PathBuf>::new(), "outputs left: {err}");
    assert_eq!(leftovers(&out).len(), 1, "only the blocking folder is left");
    assert!(before == snapshot(&t.join("in")), "inputs changed");
}

/// The outputs are written, then the report cannot be staged: no output appears.
#[test]
fn a_report_failure_leaves_no_output() {
    let t = TempDir::new("plan-later-report");
    for d in ["in", "out", "rep"] {
        std::fs::create_dir_all(t.join(d)).unwrap();
    }
    let a = las(&t.join("in/a.las"), 1);
    let b = las(&t.join("in/b.las"), 2);
    let out = t.join("out");
    let report = t.join("rep/r.json");
    let plot = t.join("out/p.svg");
    let o = run_with_blocked_temp(
        &t.join("rep"),
        "r.json",
        &[
            s(&a),
            s(&b),
            "-o",
            s(&out),
            "--plot",
            s(&plot),
            "--report",
            s(&report),
            "-q",
        ],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("r.json"), "names the report: {err}");
    assert_eq!(files(&out), Vec::<PathBuf>::new(), "outputs left: {err}");
    assert_eq!(leftovers(&out), Vec::<String>::new());
    assert_eq!(files(&t.join("rep")), Vec::<PathBuf>::new());
}

/// `--map` (issue 17) follows the rules of `--report` and `--plot`, and its extension
/// (.png or .svg) is checked before any work.
#[test]
fn bad_map_targets_are_refused() {
    let t = TempDir::new("plan-map");
    std::fs::create_dir_all(t.join("d")).unwrap();
    let a = las(&t.join("a.las"), 1);
    let out = t.join("o.las");
    let svg = t.join("d/m.svg");
    for (case, map, needle) in [
        (
            "no extension",
            t.join("d/map"),
            "--map must end in .png or .svg",
        ),
        (
            "jpeg",
            t.join("d/map.jpg"),
            "--map must end in .png or .svg",
        ),
        ("the input", a.clone(), "--map must end in .png or .svg"),
        ("missing folder", t.join("nowhere/m.png"), "does not exist"),
        ("a folder", t.join("d/"), "--map"),
    ] {
        refused_promptly(
            case,
            &[s(&a), "-o", s(&out), "--map", s(&map)],
            needle,
            &t.0,
        );
    }
    refused_promptly(
        "map == plot",
        &[s(&a), "-o", s(&out), "--plot", s(&svg), "--map", s(&svg)],
        "would overwrite",
        &t.0,
    );
    // An input whose name ends in .png is still an input.
    let png_input = t.join("d/in.png");
    std::fs::copy(&a, &png_input).unwrap();
    refused_promptly(
        "an input named .png",
        &[s(&png_input), "-o", s(&out), "--map", s(&png_input)],
        "refusing to overwrite the input",
        &t.0,
    );
}

/// Regression: with `-o DIR` a non-UTF-8 input name was written lossily (U+FFFD for the
/// byte), a file the user never named.
#[test]
fn non_utf8_input_names_are_kept_in_an_output_folder() {
    use std::os::unix::ffi::OsStrExt;
    let t = TempDir::new("non-utf8");
    let a = synth(&t, "plane", 1500, 1);
    let odd = t.0.join(std::ffi::OsStr::from_bytes(b"tile\xFF.las"));
    std::fs::rename(&a, &odd).unwrap();
    let b = synth(&t, "plane", 1500, 2);
    let out = t.join("out");
    std::fs::create_dir_all(&out).unwrap();
    let o = bin()
        .arg("denoise")
        .arg(&odd)
        .arg(&b)
        .args(["-o", out.to_str().unwrap(), "--method", "sor", "-q"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        out.join(std::ffi::OsStr::from_bytes(b"tile\xFF.las"))
            .exists()
    );
}
