//! A std-only mutation fuzzer for the files pointsieve reads besides point clouds: `.vpc`
//! virtual point clouds and the shared folder of a sharded run (`plan.json`, the state,
//! partial, merged and end files). Like `mutate`, every run is a child process of the
//! binary under an address-space limit and a deadline, so a panic, a signal, an
//! out-of-memory kill or a hang is observed rather than suffered.
//!
//! ```text
//! files run [options]
//!     --seconds S   total run time (default 60)
//!     --jobs J      worker threads (default 2)
//!     --rng N       random seed (default: time)
//!     --bin PATH    pointsieve binary (default: next to this program)
//!     --out DIR     work folder and findings (default /tmp/pointsieve-files-fuzz)
//!     --mem-mb M    address-space limit of a child, MiB (default 4096)
//!     --timeout S   deadline of a child, seconds (default 20)
//! ```
//!
//! **`.vpc` mutants** (a STAC collection over two generated tiles, with relative and
//! absolute hrefs): JSON-aware edits (a number, string, key or bracket replaced by an
//! extreme or wrong-typed value, an href pointed at the `.vpc` itself, a folder, a
//! missing or remote file, a tile repeated), byte flips, deletions and truncations. Each
//! mutant goes through `pointsieve info M.vpc` and `pointsieve denoise M.vpc -o EMPTY/`.
//!
//! **Shared-folder mutants**: a sharded SOR run of a generated cloud is driven step by
//! step (`plan`, `shard`, `merge`, `write`, the exit-3 rounds as `pointsieve-dask` drives
//! them); before one randomly chosen step, one file of the shared folder is mutated (bit
//! flips, bytes set, truncation, bytes appended, for JSON also the edits above).
//!
//! A mutant is a **finding** when a child dies by a signal or passes the deadline, prints
//! `panicked`, exits with a code other than 0, 1, 2 (and 3 for `shard`), fails without
//! naming a file, leaves files in the output folder after a failure, or, for the shared
//! folder, when the run ends with exit 0 and an output whose bytes differ from
//! `denoise`'s on the same input (a damaged file taken silently). Findings are saved
//! with the mutated file and the commands.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Options of `files run`.
#[derive(Clone)]
struct Opts {
    seconds: u64,
    jobs: usize,
    rng: u64,
    bin: PathBuf,
    out: PathBuf,
    mem_mb: u64,
    timeout: u64,
}

/// xorshift64*: deterministic from `--rng`, no dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn pick<'a, T>(&mut self, v: &'a [T]) -> &'a T {
        &v[self.below(v.len())]
    }
}

/// What one child did.
struct Ran {
    code: Option<i32>,
    signal: Option<i32>,
    timed_out: bool,
    stderr: String,
    stdout: String,
}

impl Ran {
    /// Why this run is a finding, if it is one. `ok_codes`: the exit codes the command
    /// may give.
    fn problem(&self, ok_codes: &[i32]) -> Option<String> {
        if self.timed_out {
            return Some("deadline passed (hang?)".into());
        }
        if let Some(s) = self.signal {
            return Some(format!("killed by signal {s}"));
        }
        if self.stderr.contains("panicked") {
            return Some("panicked".into());
        }
        match self.code {
            Some(c) if ok_codes.contains(&c) => None,
            c => Some(format!("unexpected exit {c:?}")),
        }
    }
}

/// Runs `bin args` under the address-space limit and the deadline.
fn run(o: &Opts, dir: &Path, args: &[String]) -> Ran {
    use std::os::unix::process::ExitStatusExt;
    let mut cmd = Command::new("sh");
    cmd.arg("-c")
        .arg(format!(
            "ulimit -v {} && exec \"$0\" \"$@\"",
            o.mem_mb * 1024
        ))
        .arg(&o.bin)
        .args(args)
        .current_dir(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = match cmd.spawn() {
        Ok(c) => c,
        Err(e) => panic!("cannot start {}: {e}", o.bin.display()),
    };
    // Read both pipes while waiting: a child that fills a pipe must not look hung.
    let drain = |p: Option<Box<dyn std::io::Read + Send>>| {
        std::thread::spawn(move || {
            let mut v = Vec::new();
            if let Some(mut p) = p {
                let _ = p.read_to_end(&mut v);
            }
            String::from_utf8_lossy(&v).into_owned()
        })
    };
    let out = drain(child.stdout.take().map(|p| Box::new(p) as _));
    let err = drain(child.stderr.take().map(|p| Box::new(p) as _));
    let deadline = Instant::now() + Duration::from_secs(o.timeout);
    let mut timed_out = false;
    let status = loop {
        match child.try_wait() {
            Ok(Some(st)) => break st,
            Ok(None) if Instant::now() > deadline => {
                let _ = child.kill();
                timed_out = true;
                break child.wait().expect("child status");
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(5)),
            Err(e) => panic!("waiting for a child: {e}"),
        }
    };
    Ran {
        code: status.code(),
        signal: status.signal(),
        timed_out,
        stdout: out.join().unwrap_or_default(),
        stderr: err.join().unwrap_or_default(),
    }
}

fn s(v: &str) -> String {
    v.to_string()
}

/// The shared inputs every mutant reads: two tiles, a `.vpc` over them, the reference
/// outputs of `denoise`.
struct Seeds {
    dir: PathBuf,
    vpc: Vec<u8>,
    /// `denoise t0.las` (SOR, as the sharded runs run it).
    reference: Vec<u8>,
    /// The most steps a driven run took (the damaged step is chosen below it).
    steps: AtomicU64,
}

const SOR: [&str; 5] = ["--method", "sor", "--threads", "1", "-q"];

fn make_seeds(o: &Opts) -> Seeds {
    let dir = o.out.join("seeds");
    std::fs::create_dir_all(&dir).expect("seed folder");
    for (name, kind, n, seed) in [
        ("t0.las", "scene", "3000", "1"),
        ("t1.las", "cylinder", "1500", "2"),
    ] {
        let r = run(
            o,
            &dir,
            &[
                s("synth"),
                s(kind),
                s("-o"),
                s(name),
                s("--points"),
                s(n),
                s("--seed"),
                s(seed),
            ],
        );
        assert_eq!(r.code, Some(0), "synth failed: {}", r.stderr);
    }
    let vpc = vpc_text(&dir.join("t1.las"));
    let mut args = vec![s("denoise"), s("t0.las"), s("-o"), s("ref.las")];
    args.extend(SOR.iter().map(|a| s(a)));
    let r = run(o, &dir, &args);
    assert_eq!(r.code, Some(0), "reference denoise failed: {}", r.stderr);
    let reference = std::fs::read(dir.join("ref.las")).expect("reference output");
    Seeds {
        dir,
        vpc: vpc.into_bytes(),
        reference,
        steps: AtomicU64::new(0),
    }
}

/// A `.vpc` as `pdal_wrench build_vpc` writes it: one relative and one absolute href.
fn vpc_text(abs_tile: &Path) -> String {
    let feature = |id: &str, href: &str, count: u64| {
        format!(
            r#"    {{
      "type": "Feature", "stac_version": "1.0.0", "id": "{id}",
      "geometry": {{"type": "Polygon", "coordinates": [[[0,0],[1,0],[1,1],[0,1],[0,0]]]}},
      "bbox": [0, 0, 0, 1, 1, 1],
      "properties": {{"datetime": "2023-01-01T00:00:00Z", "pc:count": {count}, "proj:epsg": 32632}},
      "links": [],
      "assets": {{"data": {{"href": "{href}", "roles": ["data"]}}}}
    }}"#
        )
    };
    format!(
        "{{\n  \"type\": \"FeatureCollection\",\n  \"features\": [\n{},\n{}\n  ]\n}}\n",
        feature("t0", "./t0.las", 3000),
        feature("t1", &abs_tile.display().to_string(), 1500)
    )
}

/// Replacement values for JSON edits: extremes, wrong types, hostile paths.
const VALUES: &[&str] = &[
    "0",
    "-1",
    "1e308",
    "-1e308",
    "18446744073709551615",
    "18446744073709551616",
    "9007199254740993",
    "0.5",
    "NaN",
    "null",
    "true",
    "[]",
    "{}",
    "\"\"",
    "\"x\"",
    "\"/\"",
    "\".\"",
    "\"..\"",
    "\"./t0.las\"",
    "\"t1.las\"",
    "\"./m.vpc\"",
    "\"missing.las\"",
    "\"https://example.com/t.laz\"",
    "\"file:///etc/passwd\"",
    "\"t0.las\\u0000x\"",
    "\"FeatureCollection\"",
    "\"Feature\"",
    "\"data\"",
    "\"sor-scores\"",
    "[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[",
];

/// Spans of the JSON tokens of `t`: strings, numbers and literals (a scanner, not a
/// parser: mutants need not be JSON).
fn tokens(t: &[u8]) -> Vec<(usize, usize)> {
    let mut v = Vec::new();
    let mut i = 0;
    while i < t.len() {
        let start = i;
        match t[i] {
            b'"' => {
                i += 1;
                while i < t.len() && t[i] != b'"' {
                    i += if t[i] == b'\\' { 2 } else { 1 };
                }
                i = (i + 1).min(t.len());
                v.push((start, i));
            }
            b'-' | b'0'..=b'9' | b't' | b'f' | b'n' => {
                while i < t.len() && !b",]} \n\t\r:".contains(&t[i]) {
                    i += 1;
                }
                v.push((start, i));
            }
            b'[' | b']' | b'{' | b'}' | b',' | b':' => {
                i += 1;
                v.push((start, i));
            }
            _ => i += 1,
        }
    }
    v
}

/// One JSON-aware edit: a token replaced, deleted or doubled, or a region repeated.
fn json_edit(t: &mut Vec<u8>, r: &mut Rng, ops: &mut Vec<String>) {
    let toks = tokens(t);
    if toks.is_empty() {
        return byte_edit(t, r, ops);
    }
    let (a, b) = *r.pick(&toks);
    match r.below(4) {
        0 | 1 => {
            let v = *r.pick(VALUES);
            ops.push(format!("replace {a}..{b} with {v}"));
            t.splice(a..b, v.bytes());
        }
        2 => {
            ops.push(format!("delete {a}..{b}"));
            t.drain(a..b);
        }
        _ => {
            let (c, d) = *r.pick(&toks);
            let (lo, hi) = (a.min(c), b.max(d));
            let copy = t[lo..hi].to_vec();
            ops.push(format!("repeat {lo}..{hi}"));
            t.splice(hi..hi, copy);
        }
    }
}

/// One byte-level edit: flip, set, truncate, append, delete.
fn byte_edit(t: &mut Vec<u8>, r: &mut Rng, ops: &mut Vec<String>) {
    if t.is_empty() {
        ops.push("append 8 bytes".into());
        t.extend_from_slice(&[0xFF; 8]);
        return;
    }
    let at = r.below(t.len());
    match r.below(6) {
        0 | 1 => {
            let bit = r.below(8);
            ops.push(format!("flip bit {bit} of byte {at}"));
            t[at] ^= 1 << bit;
        }
        2 => {
            let v = *r.pick(&[0u8, 1, 0x7F, 0x80, 0xFF]);
            let n = 1 + r.below(8).min(t.len() - at - 1);
            ops.push(format!("set {n} bytes at {at} to {v:#x}"));
            t[at..at + n].fill(v);
        }
        3 => {
            ops.push(format!("truncate to {at}"));
            t.truncate(at);
        }
        4 => {
            let n = 1 + r.below(64);
            ops.push(format!("append {n} bytes"));
            t.extend((0..n).map(|i| (i * 37) as u8));
        }
        _ => {
            let n = 1 + r.below(16).min(t.len() - at - 1);
            ops.push(format!("delete {n} bytes at {at}"));
            t.drain(at..at + n);
        }
    }
}

/// 1–3 edits of `orig`, JSON-aware for JSON files.
fn mutate(orig: &[u8], json: bool, r: &mut Rng, ops: &mut Vec<String>) -> Vec<u8> {
    let mut t = orig.to_vec();
    for _ in 0..1 + r.below(3) {
        if json && r.below(4) != 0 {
            json_edit(&mut t, r, ops);
        } else {
            byte_edit(&mut t, r, ops);
        }
    }
    t
}

/// Files in `dir`, recursively, sorted (the choice of a mutated file is reproducible).
fn files_in(dir: &Path) -> Vec<PathBuf> {
    let mut v = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                v.push(p);
            }
        }
    }
    v.sort();
    v
}

/// A finding: why, the commands, the mutation; saved under `out/findings/`.
struct Finding {
    signature: String,
    detail: String,
}

/// Fuzzes one `.vpc` mutant; `Some` when it is a finding.
fn vpc_case(o: &Opts, seeds: &Seeds, id: u64, r: &mut Rng) -> (String, Option<Finding>) {
    let mut ops = Vec::new();
    let text = mutate(&seeds.vpc, true, r, &mut ops);
    // Its own folder: `./t0.las` (a link to the seed) resolves, `./m.vpc` is itself,
    // `t1.las` is missing there.
    let w = o.out.join(format!("work/vpc{id}"));
    let out = w.join("out");
    std::fs::create_dir_all(&out).expect("output folder");
    std::fs::hard_link(seeds.dir.join("t0.las"), w.join("t0.las"))
        .or_else(|_| std::fs::copy(seeds.dir.join("t0.las"), w.join("t0.las")).map(|_| ()))
        .expect("tile");
    std::fs::write(w.join("m.vpc"), &text).expect("write mutant");
    let info = run(o, &w, &[s("info"), s("m.vpc")]);
    let mut args = vec![s("denoise"), s("m.vpc"), s("-o"), s("out")];
    args.extend(SOR.iter().map(|a| s(a)));
    let den = run(o, &w, &args);
    let mut why = None;
    for (what, ran) in [("info", &info), ("denoise", &den)] {
        if let Some(p) = ran
            .problem(&[0, 1, 2])
            .or_else(|| unnamed(ran, &["m.vpc", ".las", "out"]))
        {
            why = Some(format!("vpc {what}: {p}"));
            break;
        }
    }
    let left = files_in(&out);
    if why.is_none() && den.code != Some(0) && !left.is_empty() {
        why = Some(format!(
            "vpc denoise failed and left {} file(s)",
            left.len()
        ));
    }
    let finding = why.map(|w| Finding {
        detail: format!(
            "{w}\nops: {ops:?}\nmutant: {}\ninfo stderr: {}\ndenoise stderr: {}\n",
            String::from_utf8_lossy(&text),
            info.stderr.trim(),
            den.stderr.trim()
        ),
        signature: w,
    });
    let _ = std::fs::remove_dir_all(&w);
    let outcome = format!(
        "vpc: info exit {:?}, denoise exit {:?}",
        info.code, den.code
    );
    (outcome, finding)
}

/// A failed run whose message names none of `names` (the file at fault must be named).
fn unnamed(ran: &Ran, names: &[&str]) -> Option<String> {
    let failed = matches!(ran.code, Some(1) | Some(2));
    (failed && !names.iter().any(|n| ran.stderr.contains(n)))
        .then(|| format!("error names no file: {}", ran.stderr.trim()))
}

/// The sharded run's steps as `pointsieve-dask` drives them, with `damage` called once,
/// before step number `at`. Returns the last run (the failing one, or `write`'s) and a
/// log of the steps.
struct Drive<'a> {
    o: &'a Opts,
    dir: &'a Path,
    shared: String,
    step: usize,
    at: usize,
    damage: &'a mut dyn FnMut() -> String,
    log: Vec<String>,
}

impl Drive<'_> {
    /// Runs one step (damaging the folder first if this is the chosen step).
    fn step(&mut self, args: Vec<String>) -> Ran {
        if self.step == self.at {
            let d = (self.damage)();
            self.log.push(d);
        }
        self.step += 1;
        let ran = run(self.o, self.dir, &args);
        self.log
            .push(format!("{} -> {:?}", args.join(" "), ran.code));
        ran
    }

    /// One pass: the rounds of shard steps and merges, then `merge --key end`. Returns
    /// the failing run, or the end's (its stdout says whether another pass runs).
    fn pass(&mut self, nshards: usize, pass: usize) -> Result<Ran, Ran> {
        let mut todo: Vec<usize> = (0..nshards).collect();
        for _round in 0..64 {
            let mut need: Option<String> = None;
            let mut again = Vec::new();
            for &i in &todo {
                let args = vec![
                    s("shard"),
                    self.shared.clone(),
                    s("--shard"),
                    i.to_string(),
                    s("--pass"),
                    pass.to_string(),
                ];
                let ran = self.step(args);
                match ran.code {
                    Some(0) => {}
                    Some(3) => {
                        need = ran.stderr.trim().rsplit(" key ").next().map(str::to_string);
                        again.push(i);
                    }
                    _ => return Err(ran),
                }
            }
            let Some(key) = need else { break };
            let merge = self.merge(pass, &key);
            if merge.code != Some(0) {
                return Err(merge);
            }
            todo = again;
        }
        let end = self.merge(pass, "end");
        if end.code != Some(0) {
            return Err(end);
        }
        Ok(end)
    }

    fn merge(&mut self, pass: usize, key: &str) -> Ran {
        let args = vec![
            s("merge"),
            self.shared.clone(),
            s("--pass"),
            pass.to_string(),
            s("--key"),
            s(key),
        ];
        self.step(args)
    }
}

/// The number after `"key":` in a JSON line (plan's and end's summaries).
fn field<'a>(json: &'a str, key: &str) -> Option<&'a str> {
    let at = json.find(&format!("\"{key}\":"))? + key.len() + 3;
    let rest = json[at..].trim_start();
    let end = rest.find([',', '}']).unwrap_or(rest.len());
    Some(rest[..end].trim())
}

/// Fuzzes one shared-folder mutant; `Some` when it is a finding.
/// `at`: the step before which a file is damaged (1: after the plan); past the run's
/// last step, the run is undamaged and must give `denoise`'s bytes.
fn shard_case(
    o: &Opts,
    seeds: &Seeds,
    id: u64,
    at: usize,
    r: &mut Rng,
) -> (String, Option<Finding>) {
    let w = o.out.join(format!("work/shard{id}"));
    let shared = w.join("s");
    std::fs::create_dir_all(&shared).expect("shared folder");
    std::fs::copy(seeds.dir.join("t0.las"), w.join("t0.las")).expect("copy input");
    let mut seed_rng = Rng(r.next() | 1);
    let shared_c = shared.clone();
    let mut damage = move || -> String {
        let files: Vec<PathBuf> = files_in(&shared_c)
            .into_iter()
            .filter(|p| !p.to_string_lossy().contains(".lock"))
            .collect();
        if files.is_empty() {
            return "no file to damage".into();
        }
        let f = seed_rng.pick(&files).clone();
        let orig = std::fs::read(&f).unwrap_or_default();
        let json = f.extension().is_some_and(|e| e == "json");
        let mut ops = Vec::new();
        let text = mutate(&orig, json, &mut seed_rng, &mut ops);
        let _ = std::fs::write(&f, &text);
        format!("damaged {}: {ops:?}", f.display())
    };
    let mut d = Drive {
        o,
        dir: &w,
        shared: s("s"),
        step: 0,
        at,
        damage: &mut damage,
        log: Vec::new(),
    };
    let mut plan = vec![s("plan"), s("t0.las"), s("-o"), s("out.las"), s("--shared")];
    plan.extend([s("s"), s("--shard-points"), s("800")]);
    plan.extend(SOR.iter().map(|a| s(a)));
    let ran = d.step(plan);
    let result = match ran.code {
        Some(0) => drive_passes(&mut d, &ran.stdout),
        _ => Err(ran),
    };
    let why = judge(&result, &w, seeds);
    let damaged = d.step > at;
    seeds.steps.fetch_max(d.step as u64, Ordering::Relaxed);
    let outcome = match (&result, damaged) {
        (Ok(_), false) => "shard: undamaged run, bytes of denoise".to_string(),
        (Ok(_), true) => {
            if std::env::var_os("FILES_FUZZ_LOG").is_some() {
                eprintln!("damaged, exit 0, same bytes:\n  {}", d.log.join("\n  "));
            }
            "shard: damaged, exit 0, bytes of denoise".to_string()
        }
        (Err(ran), _) => format!("shard: damaged, refused with exit {:?}", ran.code),
    };
    let finding = why.map(|why| Finding {
        detail: format!("{why}\nsteps:\n  {}\n", d.log.join("\n  ")),
        signature: why,
    });
    let _ = std::fs::remove_dir_all(&w);
    (outcome, finding)
}

/// The passes and the write of a planned run; `Err` with the run that failed.
fn drive_passes(d: &mut Drive, plan_out: &str) -> Result<Ran, Ran> {
    let nshards: usize = field(plan_out, "shards")
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    for pass in 1..=64 {
        let end = d.pass(nshards, pass)?;
        if field(&end.stdout, "next") != Some("true") {
            break;
        }
    }
    let ran = d.step(vec![s("write"), d.shared.clone()]);
    match ran.code {
        Some(0) => Ok(ran),
        _ => Err(ran),
    }
}

/// Why a driven run is a finding: a bad child, an unnamed error, or exit 0 with bytes
/// that differ from `denoise`'s.
fn judge(result: &Result<Ran, Ran>, w: &Path, seeds: &Seeds) -> Option<String> {
    match result {
        Err(ran) => ran
            .problem(&[0, 1, 2, 3])
            .or_else(|| unnamed(ran, &["/", ".las", ".json", ".bin"]))
            .map(|p| format!("shard step: {p}")),
        Ok(ran) => {
            if let Some(p) = ran.problem(&[0]) {
                return Some(format!("shard write: {p}"));
            }
            let got = std::fs::read(w.join("out.las")).unwrap_or_default();
            (got != seeds.reference).then(|| {
                "sharded run exit 0 with bytes unlike denoise's (damage taken silently)".into()
            })
        }
    }
}

fn parse_opts(args: &[String]) -> Opts {
    let me = std::env::current_exe().expect("own path");
    let mut o = Opts {
        seconds: 60,
        jobs: 2,
        rng: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(1, |d| d.as_nanos() as u64),
        bin: me.with_file_name("pointsieve"),
        out: PathBuf::from("/tmp/pointsieve-files-fuzz"),
        mem_mb: 4096,
        timeout: 20,
    };
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut v = || {
            it.next()
                .unwrap_or_else(|| usage(&format!("{a} needs a value")))
                .clone()
        };
        let num = |v: String| {
            v.parse::<u64>()
                .unwrap_or_else(|_| usage(&format!("{a}: not a number")))
        };
        match a.as_str() {
            "--seconds" => o.seconds = num(v()),
            "--jobs" => o.jobs = num(v()).max(1) as usize,
            "--rng" => o.rng = num(v()) | 1,
            "--bin" => o.bin = PathBuf::from(v()),
            "--out" => o.out = PathBuf::from(v()),
            "--mem-mb" => o.mem_mb = num(v()),
            "--timeout" => o.timeout = num(v()),
            _ => usage(&format!("unknown option {a}")),
        }
    }
    o.bin = std::fs::canonicalize(&o.bin)
        .unwrap_or_else(|e| usage(&format!("{}: {e}", o.bin.display())));
    o
}

fn usage(m: &str) -> ! {
    eprintln!(
        "files: {m}\nusage: files run [--seconds S] [--jobs J] [--rng N] [--bin PATH] [--out DIR] [--mem-mb M] [--timeout S]"
    );
    std::process::exit(2)
}

/// Runs workers until the time is up; findings deduplicated by signature.
fn fuzz(o: Opts) {
    let _ = std::fs::remove_dir_all(o.out.join("work"));
    let seeds = Arc::new(make_seeds(&o));
    // One undamaged run first: it checks the driver (its bytes must be denoise's) and
    // counts the steps a damage may come before.
    let (outcome, f) = shard_case(&o, &seeds, u64::MAX, usize::MAX, &mut Rng(1));
    assert!(
        f.is_none() && outcome.contains("undamaged"),
        "undamaged run: {outcome}"
    );
    let found: Arc<Mutex<BTreeMap<String, (u64, String)>>> = Arc::default();
    let cases = Arc::new(AtomicU64::new(0));
    let tally: Arc<Mutex<BTreeMap<String, u64>>> = Arc::default();
    let end = Instant::now() + Duration::from_secs(o.seconds);
    let workers: Vec<_> = (0..o.jobs)
        .map(|j| {
            let (o, seeds, found) = (o.clone(), seeds.clone(), found.clone());
            let (cases, tally) = (cases.clone(), tally.clone());
            std::thread::spawn(move || {
                let mut r = Rng(o.rng.wrapping_add(0x9E37_79B9_7F4A_7C15 * (j as u64 + 1)) | 1);
                while Instant::now() < end {
                    let id = cases.fetch_add(1, Ordering::Relaxed);
                    let (outcome, f) = if r.below(2) == 0 {
                        vpc_case(&o, &seeds, id, &mut r)
                    } else {
                        let steps = seeds.steps.load(Ordering::Relaxed) as usize;
                        let at = 1 + r.below(steps + 1);
                        shard_case(&o, &seeds, id, at, &mut r)
                    };
                    *tally.lock().expect("tally").entry(outcome).or_insert(0) += 1;
                    if let Some(f) = f {
                        let mut m = found.lock().expect("findings");
                        let e = m.entry(f.signature.clone()).or_insert((0, f.detail));
                        e.0 += 1;
                    }
                }
            })
        })
        .collect();
    for w in workers {
        w.join().expect("worker");
    }
    for (outcome, n) in tally.lock().expect("tally").iter() {
        println!("{n:6}  {outcome}");
    }
    report(
        &o,
        cases.load(Ordering::Relaxed),
        &found.lock().expect("findings"),
    );
}

/// Prints the summary and saves each finding.
fn report(o: &Opts, cases: u64, found: &BTreeMap<String, (u64, String)>) {
    let dir = o.out.join("findings");
    std::fs::create_dir_all(&dir).expect("findings folder");
    for (i, (sig, (n, detail))) in found.iter().enumerate() {
        println!("finding {i}: {sig} ({n} mutants)");
        let _ = std::fs::write(dir.join(format!("finding-{i}.txt")), detail);
    }
    println!(
        "{cases} mutants (rng {}), {} distinct findings; saved in {}",
        o.rng,
        found.len(),
        dir.display()
    );
    if !found.is_empty() {
        std::process::exit(1);
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("run") => fuzz(parse_opts(&args[1..])),
        _ => usage("give `run`"),
    }
}
