//! Robustness: malformed input, hostile header fields, corrupt LAZ, unwritable
//! or full output, and degenerate but valid clouds.
//!
//! Every failing run must: exit with the documented code (2 bad input, 1 runtime failure),
//! name the offending file, never print `panicked`, finish before a deadline (the child is
//! killed and the test fails otherwise), and leave nothing in the output folder (no output,
//! no `*.tmp`, no scratch folder). Runs on malformed input happen under an address-space
//! limit (`ulimit -v`), so an allocation sized from an untrusted header field fails here
//! even on a machine with lots of memory and overcommit.
//!
//! Cases named `fuzz_*` were found by the mutation fuzzer (`fuzz/mutate.rs`, see
//! `fuzz/README.md`); each rebuilds its input from a file in tests/data plus the exact
//! byte edits the fuzzer made. Tests marked `#[ignore = "bug: ..."]` fail today.

mod common;

use common::*;
use pointsieve::Fault;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Deadline of one run of the binary on bad input.
const DEADLINE: Duration = Duration::from_secs(30);
/// Address-space limit of the binary on bad input (KiB): 3 GiB.
const MEM_LIMIT_KB: u64 = 3 << 20;

// ------------------------------------------------------------------ running

/// A fresh temporary folder with a name unique in this process (tests run in parallel
/// and several build the same kind of file).
fn tmp(name: &str) -> TempDir {
    static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    TempDir::new(&format!("{name}-{n}"))
}

struct Res {
    code: Option<i32>,
    signal: Option<i32>,
    stdout: String,
    stderr: String,
    secs: f64,
}

impl Res {
    fn describe(&self) -> String {
        format!(
            "exit {:?}, signal {:?}, {:.2} s\n--- stderr ---\n{}\n--- stdout ---\n{}",
            self.code,
            self.signal,
            self.secs,
            self.stderr.chars().take(4000).collect::<String>(),
            self.stdout.chars().take(1000).collect::<String>()
        )
    }
}

/// Spawns `cmd`, waits at most `deadline` (then kills it and fails the test).
fn wait_deadline(mut cmd: Command, what: &str, deadline: Duration) -> Res {
    cmd.stdin(Stdio::null());
    cmd.stderr(Stdio::piped());
    let t = Instant::now();
    let mut child = cmd.spawn().expect("spawn pointsieve");
    let so = child.stdout.take();
    let mut se = child.stderr.take().unwrap();
    let ho = std::thread::spawn(move || {
        let mut s = Vec::new();
        if let Some(mut so) = so {
            let _ = so.read_to_end(&mut s);
        }
        s
    });
    let he = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = se.read_to_end(&mut s);
        s
    });
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t.elapsed() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            let err = String::from_utf8_lossy(&he.join().unwrap()).to_string();
            panic!(
                "{what}: still running after {deadline:?} (hang), killed\n--- stderr ---\n{err}"
            );
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    #[cfg(unix)]
    let signal = {
        use std::os::unix::process::ExitStatusExt;
        status.signal()
    };
    #[cfg(not(unix))]
    let signal = None;
    Res {
        code: status.code(),
        signal,
        stdout: String::from_utf8_lossy(&ho.join().unwrap()).to_string(),
        stderr: String::from_utf8_lossy(&he.join().unwrap()).to_string(),
        secs: t.elapsed().as_secs_f64(),
    }
}

/// The binary with `args`, run by `sh` after `prelude` (shell commands such as
/// `ulimit -f 64;`) and under the address-space limit.
fn limited(args: &[&str], prelude: &str) -> Command {
    let mut c = Command::new("/bin/sh");
    c.arg("-c")
        .arg(format!(
            "{prelude} ulimit -v {MEM_LIMIT_KB} && exec \"$0\" \"$@\""
        ))
        .arg(env!("CARGO_BIN_EXE_pointsieve"))
        .args(args)
        .stdout(Stdio::piped());
    c
}

fn exec(args: &[&str]) -> Res {
    wait_deadline(limited(args, ""), &format!("pointsieve {args:?}"), DEADLINE)
}

/// Names in `dir` (recursively, relative), e.g. a left-over `.o.las.pointsieve-1.tmp`
/// or `.pointsieve-scratch-1/raw-x.bin`.
fn files_in(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    fn walk(base: &Path, d: &Path, out: &mut Vec<String>) {
        if let Ok(r) = std::fs::read_dir(d) {
            for e in r.flatten() {
                let p = e.path();
                out.push(p.strip_prefix(base).unwrap().display().to_string());
                if p.is_dir() {
                    walk(base, &p, out);
                }
            }
        }
    }
    walk(dir, dir, &mut out);
    out.sort();
    out
}

/// Asserts a clean failure: `code`, a message naming `names`, no panic, no signal,
/// nothing in `outdir`.
fn assert_clean_failure(case: &str, r: &Res, names: &str, code: i32, outdir: &Path) {
    let d = r.describe();
    assert!(
        !r.stderr.contains("panicked"),
        "{case}: panic text on stderr\n{d}"
    );
    assert_eq!(
        r.signal, None,
        "{case}: killed by a signal (abort, out of memory, bus error)\n{d}"
    );
    assert_eq!(r.code, Some(code), "{case}: wrong exit code\n{d}");
    assert!(
        r.stderr.contains(names),
        "{case}: message does not name {names}\n{d}"
    );
    let left = files_in(outdir);
    assert!(
        left.is_empty(),
        "{case}: left behind in the output folder: {left:?}\n{d}"
    );
}

/// `pointsieve denoise INPUT -o EMPTY/o.las` and `pointsieve info INPUT` on bad input:
/// both exit 2 and name the file; nothing is written.
fn expect_bad_input(case: &str, input: &Path) {
    let t = tmp(&format!("rob-out-{case}"));
    let outdir = t.join("out");
    std::fs::create_dir_all(&outdir).unwrap();
    let out = outdir.join("o.las");
    let inp = input.to_str().unwrap();
    let r = exec(&[
        "denoise",
        inp,
        "-o",
        out.to_str().unwrap(),
        "-q",
        "--threads",
        "2",
    ]);
    assert_clean_failure(&format!("{case} (denoise)"), &r, inp, 2, &outdir);
    let r = exec(&["info", inp]);
    assert_clean_failure(&format!("{case} (info)"), &r, inp, 2, &outdir);
}

/// For uncompressed files only (an abort inside a LAZ decoder would kill the test
/// process): the library reader refuses the file with the kind of fault `want` and
/// names it.
fn expect_library_refuses(case: &str, input: &Path, want: Fault) {
    let r = pointsieve::io::las::LasInput::open(input)
        .and_then(|f| f.for_each_block(|_, _| Ok(())).map(|_| f));
    match r {
        Ok(_) => panic!("{case}: the library reads it without error"),
        Err(e) => {
            let m = e.to_string();
            assert!(m.contains(input.to_str().unwrap()), "{case}: {m}");
            assert_eq!(e.fault(), Some(want), "{case}: {m}");
        }
    }
}

/// Both of the above, for an uncompressed file given as bytes.
fn bad_las_bytes(case: &str, bytes: &[u8], want: Fault) {
    let t = tmp(&format!("rob-in-{case}"));
    let p = t.join(&format!("{case}.las"));
    std::fs::write(&p, bytes).unwrap();
    expect_library_refuses(case, &p, want);
    expect_bad_input(case, &p);
}

/// A LAZ variant of a test file, with `edit` applied to its bytes.
fn bad_laz(case: &str, name: &str, edit: impl FnOnce(&mut Vec<u8>)) {
    let t = tmp(&format!("rob-in-{case}"));
    let mut b = std::fs::read(data(name)).unwrap();
    edit(&mut b);
    let p = t.join(&format!("{case}.laz"));
    std::fs::write(&p, &b).unwrap();
    expect_bad_input(case, &p);
}

/// A successful denoise of `input` into an empty folder, within `secs`; returns the
/// kept records.
fn expect_ok(case: &str, input: &Path, extra: &[&str], secs: u64) -> Vec<Vec<u8>> {
    let t = tmp(&format!("rob-ok-{case}"));
    let outdir = t.join("out");
    std::fs::create_dir_all(&outdir).unwrap();
    let out = outdir.join("o.las");
    let mut args = vec![
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "-q",
    ];
    args.extend(extra);
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_pointsieve"));
    cmd.args(&args).stdout(Stdio::piped());
    let r = wait_deadline(cmd, case, Duration::from_secs(secs));
    let d = r.describe();
    assert!(!r.stderr.contains("panicked"), "{case}: panic\n{d}");
    assert_eq!(r.code, Some(0), "{case}: failed\n{d}");
    assert_eq!(
        files_in(&outdir),
        vec!["o.las".to_string()],
        "{case}: output folder\n{d}"
    );
    records(&out).1
}

// ------------------------------------------------------------------ building files

/// Random points in a 20 × 20 m patch (a valid cloud to corrupt).
fn patch(n: usize, seed: u64) -> Vec<[f64; 3]> {
    let mut r = Lcg(seed);
    (0..n)
        .map(|_| [r.next() * 20.0, r.next() * 20.0, r.next() * 0.1])
        .collect()
}

/// Bytes of a valid LAS 1.2 format-1 file from the common helper.
fn valid_las(n: usize) -> Vec<u8> {
    let t = tmp(&format!("rob-valid-{n}"));
    let p = t.join("v.las");
    write_las(&p, &patch(n, 11), None, None);
    std::fs::read(&p).unwrap()
}

/// A LAS file built by hand: LAS 1.`minor` (2 or 4), point format 1 (LAS 1.2) or 6
/// (LAS 1.4), scale 0.001, the given offset, one VLR (user "test") and, for 1.4, one
/// EVLR after the points. Returns the bytes.
fn build_las(minor: u8, offset: [f64; 3], ints: &[[i32; 3]], vlr: &[u8], evlr: &[u8]) -> Vec<u8> {
    let las14 = minor >= 4;
    Crafted {
        offset,
        points: ints.to_vec(),
        vlrs: vec![raw_vlr("test", 1, "a test VLR", vlr, false)],
        evlrs: if las14 {
            vec![raw_vlr("test", 2, "a test EVLR", evlr, true)]
        } else {
            vec![]
        },
        ..Crafted::new(minor, if las14 { 6 } else { 1 })
    }
    .bytes()
}

fn ints_of(pts: &[[f64; 3]], offset: [f64; 3]) -> Vec<[i32; 3]> {
    pts.iter()
        .map(|p| [0, 1, 2].map(|a| ((p[a] - offset[a]) / 0.001).round() as i32))
        .collect()
}

fn las14(n: usize) -> Vec<u8> {
    build_las(
        4,
        [0.0; 3],
        &ints_of(&patch(n, 7), [0.0; 3]),
        b"vlr payload",
        b"evlr payload bytes",
    )
}

fn las12_with_vlr(n: usize) -> Vec<u8> {
    build_las(
        2,
        [0.0; 3],
        &ints_of(&patch(n, 8), [0.0; 3]),
        b"vlr payload",
        b"",
    )
}

/// Where the laszip VLR payload starts, and the chunk table of a LAZ file.
struct LazLayout {
    otp: usize,
    laszip: usize,
    chunk_table: usize,
}

fn laz_layout(b: &[u8]) -> LazLayout {
    let hs = u16_at(b, at::HEADER_SIZE) as usize;
    let otp = u32_at(b, at::OFFSET_TO_POINTS) as usize;
    let mut at = hs;
    let mut laszip = 0;
    for _ in 0..(u32_at(b, 100) as usize) {
        if &b[at + 2..at + 16] == b"laszip encoded" {
            laszip = at + 54;
        }
        at += 54 + (u16_at(b, at + raw::VLR_LENGTH) as usize);
    }
    assert!(laszip > 0, "no laszip VLR");
    LazLayout {
        otp,
        laszip,
        chunk_table: u64_at(b, otp) as usize,
    }
}

/// A LAS 1.4 point-format-6 LAZ (layered compression) with an EVLR, written by the `las`
/// crate from the first 3000 points of autzen_trim.laz: byte for byte the fuzzer's seed
/// `autzen_14_f6_evlr_3000.laz` (fuzz/mutate.rs `write_seed`), so fuzz offsets apply.
fn laz14_bytes(t: &TempDir) -> Vec<u8> {
    let p = t.join("laz14.laz");
    let mut reader = las::Reader::from_path(data("autzen_trim.laz")).unwrap();
    let mut b = las::Builder::from(reader.header().clone());
    b.version = las::Version::new(1, 4);
    b.point_format = las::point::Format::new(6).unwrap();
    b.point_format.is_compressed = true;
    b.vlrs.retain(|v| v.user_id != "laszip encoded");
    b.vlrs.push(las::Vlr {
        user_id: "seed".into(),
        record_id: 1,
        description: "a seed VLR".into(),
        data: b"a VLR payload".to_vec(),
    });
    b.evlrs.clear();
    b.evlrs.push(las::Vlr {
        user_id: "seed".into(),
        record_id: 2,
        description: "a seed EVLR".into(),
        data: b"an EVLR payload of some length".to_vec(),
    });
    let mut w = las::Writer::from_path(&p, b.into_header().unwrap()).unwrap();
    let pts = reader.read_points(3000).unwrap();
    for q in pts.points() {
        let mut q = q.unwrap();
        q.gps_time = Some(q.gps_time.unwrap_or(0.0));
        q.color = None;
        w.write_point(q).unwrap();
    }
    w.close().unwrap();
    drop(w);
    let bytes = std::fs::read(&p).unwrap();
    assert_eq!(
        bytes.len(),
        23312,
        "the LAZ 1.4 seed is no longer the fuzzer's seed"
    );
    bytes
}

/// A tmpfs mounted on a fresh folder (root only), unmounted on drop.
struct Tmpfs(TempDir);

impl Tmpfs {
    fn new(name: &str, opts: &str) -> Option<Tmpfs> {
        let t = tmp(name);
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", opts, "tmpfs", t.0.to_str().unwrap()])
            .stderr(Stdio::null())
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
        if ok { Some(Tmpfs(t)) } else { None }
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0.0).status();
    }
}

// ------------------------------------------------------------------ controls

/// The hand-built files that the cases below corrupt are valid to begin with.
#[test]
fn control_hand_built_files_are_accepted() {
    let t = tmp("rob-control");
    for (name, bytes) in [
        ("v14.las", las14(500)),
        ("v12.las", las12_with_vlr(500)),
        ("w.las", valid_las(500)),
    ] {
        let p = t.join(name);
        std::fs::write(&p, &bytes).unwrap();
        let (f, recs) = records(&p);
        assert_eq!(recs.len(), 500, "{name}");
        if name == "v14.las" {
            assert_eq!(f.evlrs.len(), 1);
        }
        expect_ok(name, &p, &["--threads", "2"], 30);
    }
    for name in ["norway_class7.laz", "autzen_trim.laz"] {
        let b = std::fs::read(data(name)).unwrap();
        let l = laz_layout(&b);
        assert!(l.chunk_table > l.otp && l.chunk_table < b.len(), "{name}");
    }
}

// ------------------------------------------------------------------ bad LAS input

#[test]
fn empty_file() {
    bad_las_bytes("empty", b"", Fault::NotFormat);
}

#[test]
fn garbage_bytes() {
    let mut r = Lcg(3);
    let g: Vec<u8> = (0..4096).map(|_| (r.next() * 256.0) as u8).collect();
    bad_las_bytes("garbage", &g, Fault::NotFormat);
    // Garbage that starts like a LAS file.
    let mut g2 = g.clone();
    put(&mut g2, at::SIGNATURE, b"LASF");
    g2[at::VERSION_MAJOR] = 1;
    g2[at::VERSION_MINOR] = 2;
    // Its random header size is larger than the file: read as a cut-off header.
    bad_las_bytes("garbage-lasf", &g2, Fault::Truncated);
}

#[test]
fn truncated_header() {
    bad_las_bytes("header100", &valid_las(100)[..100], Fault::Truncated);
    bad_las_bytes("header226", &valid_las(100)[..226], Fault::Truncated);
    bad_las_bytes("header14-300", &las14(100)[..300], Fault::Truncated);
}

#[test]
fn truncated_point_data() {
    let b = valid_las(1000);
    // Mid-record, on a record boundary, and right after the header.
    bad_las_bytes(
        "points-mid-record",
        &b[..b.len() - 1000 * 28 / 2 - 5],
        Fault::Truncated,
    );
    bad_las_bytes("points-boundary", &b[..b.len() - 28 * 10], Fault::Truncated);
    let otp = u32_at(&b, at::OFFSET_TO_POINTS) as usize;
    bad_las_bytes("points-none", &b[..otp], Fault::Truncated);
}

#[test]
fn point_count_larger_than_the_file_holds() {
    let b = valid_las(1000);
    for (case, n) in [
        ("count+1", 1001u32),
        ("count-max", u32::MAX),
        ("count-2^31", 1 << 31),
    ] {
        let mut c = b.clone();
        put(&mut c, at::LEGACY_COUNT, &n.to_le_bytes());
        bad_las_bytes(case, &c, Fault::Truncated);
    }
    // LAS 1.4: the 64-bit count.
    let b = las14(1000);
    for (case, n) in [
        ("count64+1", 1001u64),
        ("count64-2^61", 1 << 61),
        ("count64-max", u64::MAX),
    ] {
        let mut c = b.clone();
        put(&mut c, at::COUNT, &n.to_le_bytes());
        bad_las_bytes(case, &c, Fault::Truncated);
    }
}

#[test]
fn wrong_signature() {
    let mut b = valid_las(100);
    put(&mut b, at::SIGNATURE, b"LASX");
    bad_las_bytes("signature", &b, Fault::NotFormat);
    let mut b = valid_las(100);
    put(&mut b, at::SIGNATURE, b"PK\x03\x04");
    bad_las_bytes("signature-zip", &b, Fault::NotFormat);
}

#[test]
fn offset_to_point_data_beyond_the_file() {
    let b = valid_las(100);
    for (case, v, fault) in [
        ("otp-len+1", b.len() as u32 + 1, Fault::Truncated),
        ("otp-max", u32::MAX, Fault::Truncated),
        ("otp-inside-header", 100, Fault::Malformed),
    ] {
        let mut c = b.clone();
        put(&mut c, at::OFFSET_TO_POINTS, &v.to_le_bytes());
        bad_las_bytes(case, &c, fault);
    }
}

#[test]
fn record_length_shorter_than_the_point_format() {
    let b = valid_las(100);
    for (case, v) in [("rl-20-for-format-1", 20u16), ("rl-0", 0), ("rl-27", 27)] {
        let mut c = b.clone();
        put(&mut c, at::RECORD_LEN, &v.to_le_bytes());
        bad_las_bytes(case, &c, Fault::Malformed);
    }
    // An unknown point format.
    let mut c = b.clone();
    c[at::FORMAT] = 11;
    bad_las_bytes("format-11", &c, Fault::Unsupported);
}

#[test]
fn vlr_length_running_past_the_point_data() {
    let b = las12_with_vlr(100);
    let vlr_at = u16_at(&b, at::HEADER_SIZE) as usize;
    for (case, v) in [
        ("vlr-len+1", b"vlr payload".len() as u16 + 1),
        ("vlr-len-max", u16::MAX),
    ] {
        let mut c = b.clone();
        put(&mut c, vlr_at + 20, &v.to_le_bytes());
        bad_las_bytes(case, &c, Fault::Malformed);
    }
    // More VLRs than fit before the points.
    let mut c = b.clone();
    put(&mut c, at::NUM_VLRS, &u32::MAX.to_le_bytes());
    bad_las_bytes("vlr-count-max", &c, Fault::Malformed);
}

#[test]
fn las14_evlr_start_beyond_the_file() {
    let b = las14(200);
    for (case, v) in [
        ("evlr-start-len", b.len() as u64),
        ("evlr-start-len+1000", b.len() as u64 + 1000),
        ("evlr-start-max-60", u64::MAX - 60),
    ] {
        let mut c = b.clone();
        put(&mut c, at::EVLR_START, &v.to_le_bytes());
        bad_las_bytes(case, &c, Fault::Truncated);
    }
    // Many EVLRs announced, one present; and an EVLR length past the end.
    let mut c = b.clone();
    put(&mut c, at::NUM_EVLRS, &u32::MAX.to_le_bytes());
    bad_las_bytes("evlr-count-max", &c, Fault::Truncated);
    let mut c = b.clone();
    let e = u64_at(&b, at::EVLR_START) as usize;
    put(&mut c, e + 20, &(u64::MAX - 10).to_le_bytes());
    bad_las_bytes("evlr-len-max", &c, Fault::Truncated);
    // The EVLR start inside the point data: points and EVLR overlap (found as an EVLR
    // whose length, read from point bytes, runs past the end of the file).
    let mut c = b.clone();
    put(
        &mut c,
        at::EVLR_START,
        &((u32_at(&b, at::OFFSET_TO_POINTS) as usize) as u64 + 30).to_le_bytes(),
    );
    bad_las_bytes("evlr-start-in-points", &c, Fault::Truncated);
}

/// EVLR start u64::MAX: `at + 60` in `LasInput::open` overflows (its EVLR loop,
/// crates/io/src/las/open.rs). Release builds wrap and happen to reject the file; builds with overflow
/// checks (`cargo test` without --release) panic "attempt to add with overflow".
#[test]
fn las14_evlr_start_u64_max() {
    let mut c = las14(200);
    put(&mut c, at::EVLR_START, &u64::MAX.to_le_bytes());
    bad_las_bytes("evlr-start-max", &c, Fault::Truncated);
}

/// fuzz (overflow-checks build): a laszip item size of 0xFFFF (norway_class7.laz
/// `set@618=ffff`, autzen_trim.laz `set@2134=ffff`): the u16 sum in laz
/// `LazVlr::items_size` overflows: uncaught panic, exit 101, in `info` and `denoise`
/// (pointsieve calls it outside its panic guard). Release builds wrap and reject the
/// file by the size mismatch.
#[test]
fn fuzz_laz_item_size_overflow() {
    bad_laz("item-size-ffff", "norway_class7.laz", |b| {
        put(b, 618, &[0xFF, 0xFF])
    });
}

/// Huge but finite coordinates (x scale 1e300: x ≈ 3e307): squared distances overflow to
/// infinity and the k-NN search never finishes (fuzz: autzen LAZ 1.4 `set@131=9c75…`;
/// gdb: stuck in neighbours::Index::within called from Index::knn). Coordinates whose
/// squares overflow should be refused like NaN/inf (exit 2).
#[test]
fn fuzz_huge_scale_factor() {
    // norway_class7.laz as LAS, then as LAZ, with x scale 1e300.
    let t = tmp("rob-in-scale");
    let (src, recs) = records(&data("norway_class7.laz"));
    let las = t.join("norway.las");
    write_records(&las, &src, &recs);
    let mut b = std::fs::read(&las).unwrap();
    put(&mut b, at::SCALE, &1e300f64.to_le_bytes());
    let p = t.join("scale.las");
    std::fs::write(&p, &b).unwrap();
    expect_bad_input("scale-1e300-las", &p);
    bad_laz("scale-1e300-laz", "norway_class7.laz", |b| {
        put(b, 131, &1e300f64.to_le_bytes())
    });
}

/// Valid but extreme scale factors that do not overflow finish normally.
#[test]
fn extreme_but_finite_scale_factors() {
    for (case, sc) in [("scale-1e-300", 1e-300f64), ("scale-1e30", 1e30)] {
        let mut b = valid_las(500);
        put(&mut b, at::SCALE, &sc.to_le_bytes());
        let t = tmp(&format!("rob-in-{case}"));
        let p = t.join(&format!("{case}.las"));
        std::fs::write(&p, &b).unwrap();
        expect_ok(case, &p, &["--threads", "2"], 30);
    }
}

/// `info` on a WKT CRS VLR with a non-ASCII character at the top level of the WKT:
/// `top_level_epsg` slices the string at a byte index inside the character and panics
/// ("start byte index 332 is not a char boundary", src/info.rs, exit 101). Valid UTF-8
/// (a CRS name with an accent) does it as well as a corrupt byte (fuzz: autzen LAS 1.4
/// seed `set@1276=19a635`, the same at byte 1128 of autzen_trim.laz).
#[test]
fn info_on_a_non_ascii_wkt() {
    let t = tmp("rob-wkt");
    let wkt = "PROJCS[\"RGF93 / Lambert-93 réseau géodésique\",GEOGCS[\"RGF93\"],AUTHORITY[\"EPSG\",\"2154\"]]";
    let mut b = build_las(
        2,
        [0.0; 3],
        &ints_of(&patch(100, 3), [0.0; 3]),
        wkt.as_bytes(),
        b"",
    );
    let vlr = u16_at(&b, at::HEADER_SIZE) as usize;
    let mut user = [0u8; 16];
    user[..15].copy_from_slice(b"LASF_Projection");
    put(&mut b, vlr + 2, &user);
    put(&mut b, vlr + 18, &2112u16.to_le_bytes());
    let p = t.join("wkt.las");
    std::fs::write(&p, &b).unwrap();
    let mut corrupt = std::fs::read(data("autzen_trim.laz")).unwrap();
    put(&mut corrupt, 1128, &[0x19, 0xa6, 0x35]);
    let q = t.join("wkt-corrupt.laz");
    std::fs::write(&q, &corrupt).unwrap();
    for f in [&p, &q] {
        let r = exec(&["info", f.to_str().unwrap()]);
        let d = r.describe();
        assert!(!r.stderr.contains("panicked"), "{d}");
        assert_eq!(r.code, Some(0), "{d}");
        assert!(r.stdout.contains("CRS"), "{d}");
    }
}

#[test]
fn directory_as_input() {
    let t = tmp("rob-dir-in");
    let d = t.join("a-folder.las");
    std::fs::create_dir_all(&d).unwrap();
    expect_bad_input("directory", &d);
}

/// Opening a FIFO blocks until a writer appears: a reader must refuse non-regular files
/// before it opens them (and SIGTERM does not end the blocked process either).
#[test]
#[cfg(unix)]
fn fifo_as_input() {
    let t = tmp("rob-fifo");
    let f = t.join("pipe.las");
    let ok = Command::new("mkfifo")
        .arg(&f)
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    if !ok {
        eprintln!("skipped: mkfifo not available");
        return;
    }
    expect_bad_input("fifo", &f);
}

/// Several tiles, one of them bad: the run fails naming the bad tile and writes nothing
/// for any tile.
#[test]
fn one_bad_tile_in_a_batch() {
    let t = tmp("rob-batch");
    let good = t.join("good.las");
    write_las(&good, &patch(2000, 12), None, None);
    let bad = t.join("bad.las");
    let b = valid_las(2000);
    std::fs::write(&bad, &b[..b.len() - 100]).unwrap();
    let outdir = t.join("out");
    std::fs::create_dir_all(&outdir).unwrap();
    let (g, bd, o) = (
        good.to_str().unwrap(),
        bad.to_str().unwrap(),
        outdir.to_str().unwrap(),
    );
    for args in [
        vec!["denoise", g, bd, "-o", o, "-q"],
        vec!["denoise", bd, g, "-o", o, "-q"],
    ] {
        let r = exec(&args);
        assert_clean_failure("batch", &r, bd, 2, &outdir);
    }
}

/// PLY input: non-finite coordinates, missing z, counts the body cannot hold.
#[test]
fn bad_ply_input() {
    let t = tmp("rob-ply");
    let hdr = |fmt: &str, n: u64, props: &[&str]| {
        let mut h = format!("ply\nformat {fmt} 1.0\nelement vertex {n}\n");
        for p in props {
            h += &format!("property {p}\n");
        }
        h + "end_header\n"
    };
    let xyz = ["float x", "float y", "float z"];
    let dxyz = ["double x", "double y", "double z"];
    let mut bin_nan = hdr("binary_little_endian", 2, &dxyz).into_bytes();
    for v in [0.0f64, 0.0, f64::NAN, 1.0, 1.0, 1.0] {
        bin_nan.extend(v.to_le_bytes());
    }
    let mut bin_inf = hdr("binary_little_endian", 2, &dxyz).into_bytes();
    for v in [0.0f64, f64::INFINITY, 0.0, 1.0, 1.0, 1.0] {
        bin_inf.extend(v.to_le_bytes());
    }
    let mut bin_short = hdr("binary_little_endian", 1000, &xyz).into_bytes();
    bin_short.extend(vec![0u8; 12 * 999 + 5]);
    let cases: Vec<(&str, Vec<u8>)> = vec![
        (
            "ascii-nan",
            (hdr("ascii", 3, &xyz) + "0 0 0\n1 0 0\nnan 1 0\n").into_bytes(),
        ),
        (
            "ascii-inf",
            (hdr("ascii", 3, &xyz) + "0 0 0\n1 0 inf\n0 1 0\n").into_bytes(),
        ),
        (
            "ascii-1e39-float",
            (hdr("ascii", 3, &xyz) + "0 0 0\n1e39 0 0\n0 1 0\n").into_bytes(),
        ),
        (
            "ascii-missing-z",
            (hdr("ascii", 3, &["float x", "float y"]) + "0 0\n1 0\n0 1\n").into_bytes(),
        ),
        (
            "ascii-short",
            (hdr("ascii", 5, &xyz) + "0 0 0\n1 0 0\n").into_bytes(),
        ),
        (
            "ascii-garbage-value",
            (hdr("ascii", 2, &xyz) + "0 0 0\n1 zz 0\n").into_bytes(),
        ),
        ("binary-nan", bin_nan),
        ("binary-inf", bin_inf),
        ("binary-short", bin_short),
        (
            "binary-count-huge",
            hdr("binary_little_endian", u64::MAX, &xyz).into_bytes(),
        ),
        (
            "ascii-count-huge",
            hdr("ascii", 4_000_000_000, &xyz).into_bytes(),
        ),
        (
            "list-x",
            hdr("ascii", 1, &["list uchar float x", "float y", "float z"]).into_bytes(),
        ),
        (
            "no-end-header",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n".to_vec(),
        ),
        ("header-only-magic", b"ply\n".to_vec()),
    ];
    for (case, bytes) in cases {
        let p = t.join(&format!("{case}.ply"));
        std::fs::write(&p, &bytes).unwrap();
        let outdir = t.join(&format!("out-{case}"));
        std::fs::create_dir_all(&outdir).unwrap();
        let out = outdir.join("o.las");
        let r = exec(&[
            "denoise",
            p.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "-q",
        ]);
        assert_clean_failure(case, &r, p.to_str().unwrap(), 2, &outdir);
    }
}

// ------------------------------------------------------------------ bad LAZ input

#[test]
fn laz_cut_at_50_and_90_percent() {
    for name in ["norway_class7.laz", "autzen_trim.laz"] {
        for pct in [50, 90] {
            bad_laz(&format!("cut{pct}-{name}"), name, |b| {
                let n = b.len() * pct / 100;
                b.truncate(n);
            });
        }
        // Only the last bytes (the chunk table) missing.
        bad_laz(&format!("cut-table-{name}"), name, |b| {
            let n = b.len() - 3;
            b.truncate(n);
        });
    }
}

#[test]
fn laz_compressed_data_overwritten() {
    for name in ["norway_class7.laz", "autzen_trim.laz"] {
        bad_laz(&format!("data-ff-{name}"), name, |b| {
            let at = b.len() / 3;
            put(b, at, &[0xFF; 16]);
        });
        bad_laz(&format!("data-zero-start-{name}"), name, |b| {
            let l = laz_layout(b);
            put(b, l.otp + 8 + 56, &[0; 16]);
        });
    }
}

/// fuzz: the chunk-table offset (first 8 bytes of the point data) pointing into the
/// compressed data: laz reads a garbage chunk count and `Vec::with_capacity`s it
/// (norway_class7.laz `set@628=7c02000000000000` → "memory allocation of 10758719776
/// bytes failed", SIGABRT, in laz::laszip::chunk_table::ChunkTable::with_capacity).
#[test]
fn fuzz_laz_chunk_table_offset_into_the_data() {
    bad_laz("ct-offset-into-data", "norway_class7.laz", |b| {
        let l = laz_layout(b);
        put(b, l.otp, &(l.otp as u64 + 8).to_le_bytes());
    });
}

/// fuzz: a huge chunk count in the chunk table (norway_class7.laz `set@32356=ff×8`).
#[test]
fn fuzz_laz_chunk_count_huge() {
    for name in ["norway_class7.laz", "autzen_trim.laz"] {
        bad_laz(&format!("ct-count-{name}"), name, |b| {
            let l = laz_layout(b);
            put(b, l.chunk_table + 4, &0xFFFF_FFF0u32.to_le_bytes());
        });
    }
}

/// fuzz: corrupt chunk-table entries make laz resize a buffer to a garbage byte count:
/// "capacity overflow" panics inside the decoder; pointsieve catches them but the panic
/// message and backtrace reach stderr (autzen_trim.laz `set@603345=61c73a6a63000000`,
/// also `set@603341=ff×8`; norway_class7.laz gives the same).
#[test]
fn fuzz_laz_chunk_table_entries_overwritten() {
    bad_laz("ct-entries-autzen", "autzen_trim.laz", |b| {
        let l = laz_layout(b);
        put(b, l.chunk_table + 8, &[0xFF; 8]);
    });
    bad_laz("ct-entries-autzen-fuzz", "autzen_trim.laz", |b| {
        put(b, 603345, &[0x61, 0xc7, 0x3a, 0x6a, 0x63, 0, 0, 0]);
    });
}

/// fuzz: laszip VLR chunk size 2^31 (autzen_trim.laz `set@2104=00000080`): laz sizes
/// its rest buffer as chunk_size × record length: "memory allocation of 73012744032
/// bytes failed", SIGABRT, in ParLasZipDecompressor::decompress_many.
#[test]
fn fuzz_laz_chunk_size_huge() {
    bad_laz("chunk-size-2^31", "autzen_trim.laz", |b| {
        let l = laz_layout(b);
        put(b, l.laszip + 12, &0x8000_0000u32.to_le_bytes());
    });
}

/// fuzz: laszip VLR chunk size u32::MAX − 1 (autzen LAZ 1.4 `set@2319=feffffff`):
/// `Vec::with_capacity(chunk_size)` of 4 GiB in ParLasZipDecompressor::selective.
#[test]
fn fuzz_laz_chunk_size_near_max() {
    bad_laz("chunk-size-max-1", "norway_class7.laz", |b| {
        let l = laz_layout(b);
        put(b, l.laszip + 12, &0xFFFF_FFFEu32.to_le_bytes());
    });
}

/// fuzz: laszip VLR chunk size small but wrong: the chunk table's point counts no longer
/// match the data (autzen LAZ 1.4 `set@2319=2b090000` and `set@2319=02000000`, chunk
/// size 2347 and 2; norway_class7.laz the same at its VLR): a subtraction in laz wraps
/// and the rest buffer is resized to ~2^64: "capacity overflow" panic (caught, printed)
/// in ParLasZipDecompressor::decompress_many.
#[test]
fn fuzz_laz_chunk_size_wrong() {
    for size in [2u32, 2347] {
        bad_laz(&format!("chunk-size-{size}"), "norway_class7.laz", |b| {
            let l = laz_layout(b);
            put(b, l.laszip + 12, &size.to_le_bytes());
        });
    }
}

/// fuzz: LAZ 1.4 (layered chunks): the per-layer byte counts at the start of a chunk
/// overwritten with 0xFF (autzen LAZ 1.4 `set@2399=ff×9`): laz allocates a layer of
/// 4294967295 bytes, SIGABRT, in laz::las::utils::copy_bytes_into_decoder.
/// Fixed by checking every layered chunk's layer sizes against its byte count before
/// decoding (`check_layer_sizes` in src/io/las.rs).
#[test]
fn fuzz_laz14_layer_sizes_overwritten() {
    let t = tmp("rob-laz14");
    let mut b = laz14_bytes(&t);
    let l = laz_layout(&b);
    // Chunk start: the raw first point (30 bytes), a u32 point count, then layer sizes.
    put(&mut b, l.otp + 8 + 4 + 30 + 10, &[0xFF; 9]);
    let p = t.join("laz14-layers.laz");
    std::fs::write(&p, &b).unwrap();
    expect_bad_input("laz14-layer-sizes", &p);
}

/// fuzz: LAZ 1.4 arithmetic-coded data overwritten with 0xFF (autzen LAZ 1.4
/// `set@15271=ff×56`): "index out of bounds" panic (caught, printed) in
/// laz::decoders::ArithmeticDecoder::decode_symbol.
#[test]
fn fuzz_laz14_data_overwritten() {
    let t = tmp("rob-laz14-data");
    let mut b = laz14_bytes(&t);
    put(&mut b, 15271, &[0xFF; 56]);
    let p = t.join("laz14-data.laz");
    std::fs::write(&p, &b).unwrap();
    expect_bad_input("laz14-data", &p);
}

/// The LAZ header's point count is not checked against the chunk table before the
/// per-point arrays are sized from it: norway_class7.laz with count u32::MAX (fuzz
/// `set@107=feffffff`) makes 4 scratch files of 32 GiB (exit 1 "raw-x.bin: Cannot
/// allocate memory" under a memory limit, naming a scratch file, not the input).
#[test]
fn fuzz_laz_point_count_larger_than_the_chunks_hold() {
    for (case, n) in [("laz-count-max", u32::MAX), ("laz-count-2^30", 1 << 30)] {
        bad_laz(case, "norway_class7.laz", |b| {
            put(b, 107, &n.to_le_bytes());
        });
    }
    bad_laz("laz-count+1", "norway_class7.laz", |b| {
        put(b, 107, &5659u32.to_le_bytes());
    });
}

/// LAZ 1.4 with a 64-bit point count of 2^61 or 2^63: `n * 8` overflows in the scratch
/// allocation: "capacity overflow" panic in ScratchVec::heap, exit 101 (fuzz
/// `set@247=0000000000000080`); with other huge counts "internal error: scratch size
/// overflow", exit 1, no file named (`set@247=ffffffffffffffff`), or "raw-x.bin: File
/// too large" (`xor@252=08`).
#[test]
fn fuzz_laz14_point_count_huge() {
    let t = tmp("rob-laz14-count");
    let b = laz14_bytes(&t);
    for (case, n) in [
        ("2^61", 1u64 << 61),
        ("hi", 0xFFFF_FFFF_0000_0000),
        ("fuzz", 0x471c_cdce_a9d4_0a10),
    ] {
        let mut c = b.clone();
        put(&mut c, at::COUNT, &n.to_le_bytes());
        // The huge count alone: with the legacy count intact the two disagree and the
        // legacy one, which the chunk table holds, is used (tests/las_robust.rs).
        put(&mut c, at::LEGACY_COUNT, &0u32.to_le_bytes());
        let p = t.join(&format!("count-{case}.laz"));
        std::fs::write(&p, &c).unwrap();
        expect_bad_input(&format!("laz14-count-{case}"), &p);
    }
}

// ------------------------------------------------------------------ bad output

/// An output folder that cannot be written: chmod 555 (skipped as root, where chmod does
/// not stop writes), or, as root, a read-only tmpfs.
#[test]
#[cfg(unix)]
fn output_folder_not_writable() {
    use std::os::unix::fs::PermissionsExt;
    let t = tmp("rob-ro");
    let input = t.join("in.las");
    write_las(&input, &patch(2000, 5), None, None);
    let ro = t.join("ro");
    std::fs::create_dir_all(&ro).unwrap();
    std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o555)).unwrap();
    let probe = ro.join("probe");
    let writable = std::fs::write(&probe, b"x").is_ok();
    let _ = std::fs::remove_file(&probe);
    let mut dirs: Vec<PathBuf> = Vec::new();
    if writable {
        eprintln!("chmod 555 case skipped: running as root, chmod does not prevent writing");
    } else {
        dirs.push(ro.clone());
    }
    let rofs = if writable {
        Tmpfs::new("rob-rofs", "ro,size=1m")
    } else {
        None
    };
    if let Some(m) = &rofs {
        dirs.push(m.0.0.clone());
    } else if writable {
        eprintln!("read-only tmpfs case skipped: cannot mount");
    }
    for d in &dirs {
        let out = d.join("o.las");
        let r = exec(&[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "-q",
        ]);
        let desc = r.describe();
        assert!(!r.stderr.contains("panicked"), "{desc}");
        assert_eq!(r.signal, None, "{desc}");
        assert!(
            matches!(r.code, Some(1) | Some(2)),
            "{}: {desc}",
            d.display()
        );
        assert!(
            r.stderr.contains(d.to_str().unwrap()),
            "message names the folder: {desc}"
        );
        assert!(files_in(d).is_empty(), "{:?}", files_in(d));
    }
    std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o755)).unwrap();
}

/// Regression: `shard` with a missing `--shared` folder, and `plan` into a folder it
/// cannot write, exited 1 (so a driver retried them) instead of 2, after reading the
/// inputs. The read-only folder: chmod 555, or as root (where chmod does not stop
/// writes) a read-only tmpfs.
#[test]
#[cfg(unix)]
fn sharded_steps_refuse_a_missing_or_read_only_shared_folder() {
    use std::os::unix::fs::PermissionsExt;
    let t = tmp("rob-shared");
    let input = t.join("in.las");
    write_las(&input, &patch(2000, 5), None, None);
    let missing = t.join("no-such-folder");
    for step in [
        vec![
            "shard",
            missing.to_str().unwrap(),
            "--shard",
            "0",
            "--pass",
            "1",
        ],
        vec![
            "merge",
            missing.to_str().unwrap(),
            "--pass",
            "1",
            "--key",
            "end",
        ],
        vec!["write", t.0.to_str().unwrap()],
    ] {
        let r = exec(&step);
        let desc = r.describe();
        assert_eq!(r.code, Some(2), "{desc}");
        assert!(
            r.stderr.contains("no-such-folder") || r.stderr.contains("plan.json"),
            "{desc}"
        );
    }
    let ro = t.join("ro");
    std::fs::create_dir_all(&ro).unwrap();
    std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o555)).unwrap();
    let probe = ro.join("probe");
    let writable = std::fs::write(&probe, b"x").is_ok();
    let _ = std::fs::remove_file(&probe);
    let rofs = if writable {
        Tmpfs::new("rob-shared-rofs", "ro,size=1m")
    } else {
        None
    };
    let dir = match (&rofs, writable) {
        (_, false) => ro.clone(),
        (Some(m), true) => m.0.0.clone(),
        (None, true) => {
            eprintln!("read-only shared folder case skipped: root, and cannot mount");
            return;
        }
    };
    let out = t.join("o.las");
    let r = exec(&[
        "plan",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--method",
        "sor",
        "--shared",
        dir.to_str().unwrap(),
    ]);
    let desc = r.describe();
    assert_eq!(r.code, Some(2), "{desc}");
    assert!(
        r.stderr.contains(dir.to_str().unwrap()) && r.stderr.contains("cannot write"),
        "{desc}"
    );
    assert!(!out.exists());
    std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o755)).unwrap();
}

/// Makes a char device like /dev/full (1, 7) at `path` (root only); false if not possible.
fn mknod_full(path: &Path) -> bool {
    Command::new("mknod")
        .arg(path)
        .args(["c", "1", "7"])
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

fn is_char_device(p: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        std::fs::symlink_metadata(p)
            .map(|m| m.file_type().is_char_device())
            .unwrap_or(false)
    }
    #[cfg(not(unix))]
    false
}

/// `-o /dev/full`: refused (or failing with ENOSPC), never "success", and the device
/// stays a device. As root the tool could rename its temporary file over the device
/// node, so the root run uses a private copy of /dev/full made with mknod.
#[test]
#[cfg(unix)]
fn output_to_dev_full_is_refused() {
    let t = tmp("rob-devfull");
    let input = t.join("in.las");
    write_las(&input, &patch(2000, 6), None, None);
    let dev = t.join("full");
    let target = if mknod_full(&dev) {
        dev
    } else {
        PathBuf::from("/dev/full")
    };
    let r = exec(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        target.to_str().unwrap(),
        "-q",
    ]);
    let d = r.describe();
    assert!(!r.stderr.contains("panicked"), "{d}");
    assert!(matches!(r.code, Some(1) | Some(2)), "{d}");
    assert!(r.stderr.contains(target.to_str().unwrap()), "{d}");
    assert!(is_char_device(&target), "{} was replaced", target.display());
}

/// The same with a `.las` name: an existing device node (or any non-regular file) as the
/// output must not be replaced by a regular file with exit 0.
#[test]
#[cfg(unix)]
fn output_onto_a_device_named_las_is_refused() {
    let t = tmp("rob-devlas");
    let input = t.join("in.las");
    write_las(&input, &patch(2000, 6), None, None);
    let dev = t.join("full.las");
    if !mknod_full(&dev) {
        eprintln!("skipped: mknod needs root");
        return;
    }
    let r = exec(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        dev.to_str().unwrap(),
        "-q",
    ]);
    let d = r.describe();
    assert!(!r.stderr.contains("panicked"), "{d}");
    assert!(matches!(r.code, Some(1) | Some(2)), "{d}");
    assert!(r.stderr.contains(dev.to_str().unwrap()), "{d}");
    assert!(
        is_char_device(&dev),
        "{} was replaced by a regular file",
        dev.display()
    );
}

/// `synth -o <device>` has no extension check at all: as root it replaces the device node
/// (with `-o /dev/full` that would be the real /dev/full).
#[test]
#[cfg(unix)]
fn synth_onto_a_device_is_refused() {
    let t = tmp("rob-devsynth");
    let dev = t.join("full");
    if !mknod_full(&dev) {
        eprintln!("skipped: mknod needs root");
        return;
    }
    let r = exec(&[
        "synth",
        "plane",
        "-o",
        dev.to_str().unwrap(),
        "--points",
        "100",
    ]);
    let d = r.describe();
    assert!(matches!(r.code, Some(1) | Some(2)), "{d}");
    assert!(
        is_char_device(&dev),
        "{} was replaced by a regular file",
        dev.display()
    );
}

/// `info` with stdout on a full device: an error exit, not a panic in println!; with
/// stdout a closed pipe: no panic either.
#[test]
#[cfg(unix)]
fn info_to_a_full_stdout() {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_pointsieve"));
    cmd.arg("info").arg(data("norway_class7.laz")).stdout(
        std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/full")
            .unwrap(),
    );
    let r = wait_deadline(cmd, "info > /dev/full", DEADLINE);
    let d = r.describe();
    assert!(!r.stderr.contains("panicked"), "{d}");
    assert_eq!(r.code, Some(1), "{d}");
    // A pipe whose reader is gone (`info | head -0`): EPIPE, quietly.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_pointsieve"));
    cmd.arg("info")
        .arg(data("norway_class7.laz"))
        .stdout(writer);
    let r = wait_deadline(cmd, "info | closed pipe", DEADLINE);
    let d = r.describe();
    assert!(!r.stderr.contains("panicked"), "{d}");
    assert_eq!(r.signal, None, "{d}");
    assert!(matches!(r.code, Some(0) | Some(1)), "{d}");
}

/// A write failure at the end of the run (the last buffered megabyte, the header patch,
/// the sync): the temporary output must be removed. Simulated portably with a file-size
/// limit (`ulimit -f`, SIGXFSZ ignored so write() fails with EFBIG): the output of 2000
/// points fits in the writer's buffer, so the error comes from `finish`, after the
/// writer gave up its file handle, and `.o.las.pointsieve-PID.tmp` stays behind.
#[test]
#[cfg(unix)]
fn write_failure_at_finish_leaves_nothing() {
    let t = tmp("rob-efbig");
    let input = t.join("in.las");
    write_las(&input, &patch(4000, 9), None, None);
    let outdir = t.join("out");
    std::fs::create_dir_all(&outdir).unwrap();
    let out = outdir.join("o.las");
    let cmd = limited(
        &[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "-q",
        ],
        "trap '' XFSZ; ulimit -f 32 &&",
    );
    let r = wait_deadline(cmd, "denoise with ulimit -f", DEADLINE);
    assert_clean_failure("file size limit", &r, "o.las", 1, &outdir);
}

/// A write failure in the middle of a large output is cleaned up (this works today).
#[test]
#[cfg(unix)]
fn write_failure_mid_output_leaves_nothing() {
    let t = tmp("rob-efbig-mid");
    let input = t.join("in.las");
    write_las(&input, &patch(60_000, 9), None, None);
    let outdir = t.join("out");
    std::fs::create_dir_all(&outdir).unwrap();
    let out = outdir.join("o.las");
    let cmd = limited(
        &[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "-q",
            "--method",
            "sor",
        ],
        "trap '' XFSZ; ulimit -f 1200 &&",
    );
    let r = wait_deadline(cmd, "denoise with ulimit -f", DEADLINE);
    assert_clean_failure("file size limit mid-output", &r, "o.las", 1, &outdir);
}

/// A real full disk (root: a small tmpfs as the output folder) when the output is small
/// enough to sit in the writer's buffer until `finish`.
#[test]
#[cfg(unix)]
fn disk_full_at_finish_leaves_nothing() {
    let Some(fs) = Tmpfs::new("rob-full-small", "size=64k") else {
        eprintln!("skipped: cannot mount a tmpfs (needs root)");
        return;
    };
    let t = tmp("rob-full-small-in");
    let input = t.join("in.las");
    write_las(&input, &patch(20_000, 9), None, None);
    let out = fs.0.join("o.las");
    let r = exec(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "-q",
        "--method",
        "sor",
    ]);
    assert_clean_failure("disk full at finish", &r, "o.las", 1, &fs.0.0);
}

/// A full disk while the per-point scratch arrays (memory-mapped sparse files in the
/// output folder, used when they exceed --memory / 8) are written: SIGBUS (exit 135),
/// the scratch folder stays behind. Scratch files must be allocated for real
/// (fallocate or writing zeros) so the failure is an error.
#[test]
#[cfg(unix)]
fn disk_full_under_scratch_files_is_an_error() {
    let Some(fs) = Tmpfs::new("rob-full-scratch", "size=4m") else {
        eprintln!("skipped: cannot mount a tmpfs (needs root)");
        return;
    };
    let t = tmp("rob-full-scratch-in");
    let input = t.join("in.las");
    ok(&[
        "synth",
        "plane",
        "-o",
        input.to_str().unwrap(),
        "--points",
        "300000",
    ]);
    let out = fs.0.join("o.las");
    let r = exec(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "-q",
        "--memory",
        "16MiB",
    ]);
    assert_clean_failure(
        "disk full under scratch",
        &r,
        fs.0.0.to_str().unwrap(),
        1,
        &fs.0.0,
    );
}

// ------------------------------------------------------------------ degenerate valid clouds

/// Kept GPS times (the record index) of a denoise.
fn kept_times(recs: &[Vec<u8>]) -> Vec<u64> {
    let mut v: Vec<u64> = recs
        .iter()
        .map(|r| f64::from_le_bytes(r[20..28].try_into().unwrap()) as u64)
        .collect();
    v.sort();
    v
}

/// The same cloud at UTM coordinates (x ≈ 500 000, y ≈ 5 000 000, scale 0.001) and at
/// the origin keeps the same points: arithmetic must be f64 about a local origin.
#[test]
fn utm_offsets_keep_the_same_points_as_at_the_origin() {
    let t = tmp("rob-utm");
    let mut r = Lcg(21);
    let mut pts = Vec::new();
    for _ in 0..6000 {
        let (x, y) = (r.next() * 30.0, r.next() * 30.0);
        pts.push([x, y, 0.2 * (x * 0.3).sin() + 0.01 * r.next()]);
    }
    for _ in 0..60 {
        pts.push([r.next() * 30.0, r.next() * 30.0, 0.3 + r.next() * 2.0]);
    }
    let local = ints_of(&pts, [0.0; 3]);
    let shift = [1_000_000, 2_000_000, 0];
    let utm: Vec<[i32; 3]> = local
        .iter()
        .map(|p| [0, 1, 2].map(|a| p[a] + shift[a]))
        .collect();
    let a = t.join("origin.las");
    let b = t.join("utm.las");
    std::fs::write(&a, build_las(2, [0.0; 3], &local, b"", b"")).unwrap();
    // Offset + 1e3·shift·scale: absolute x = 500 000 + local x, y = 5 000 000 + local y.
    std::fs::write(
        &b,
        build_las(2, [499_000.0, 4_998_000.0, 0.0], &utm, b"", b""),
    )
    .unwrap();
    let (fb, _) = records(&b);
    assert!(fb.header.bounds.0[0] > 499_999.0 && fb.header.bounds.0[1] > 4_999_999.0);
    for m in [vec!["--method", "shift"], vec!["--method", "sor"]] {
        let ka = kept_times(&expect_ok("utm-origin", &a, &m, 60));
        let kb = kept_times(&expect_ok("utm-utm", &b, &m, 60));
        assert!(
            ka.len() < pts.len() && ka.len() > pts.len() / 2,
            "{m:?}: kept {}",
            ka.len()
        );
        assert!(
            ka == kb,
            "{m:?}: origin keeps {} points, UTM keeps {}",
            ka.len(),
            kb.len()
        );
    }
}

/// Degenerate but valid clouds finish with exit 0 in seconds.
#[test]
fn degenerate_clouds_exit_0_in_seconds() {
    let t = tmp("rob-degenerate");
    let mut r = Lcg(4);
    let mut dup10 = Vec::new();
    for _ in 0..400 {
        let p = [r.next() * 10.0, r.next() * 10.0, r.next() * 0.1];
        dup10.extend(std::iter::repeat_n(p, 10));
    }
    let line: Vec<[f64; 3]> = (0..2000)
        .map(|i| [i as f64 * 0.01, i as f64 * 0.02, i as f64 * 0.005])
        .collect();
    let plane: Vec<[f64; 3]> = (0..3000)
        .map(|_| [r.next() * 10.0, r.next() * 10.0, 0.0])
        .collect();
    let cases: Vec<(&str, Vec<[f64; 3]>)> = vec![
        ("zero-points", vec![]),
        ("one-point", vec![[1.0, 2.0, 3.0]]),
        ("fewer-than-k", patch(7, 1)),
        ("exactly-k+1", patch(11, 1)),
        ("all-identical", vec![[3.0, 4.0, 5.0]; 5000]),
        ("duplicated-10x", dup10),
        ("collinear", line),
        ("coplanar", plane.clone()),
    ];
    for (name, pts) in &cases {
        let p = t.join(&format!("{name}.las"));
        write_las(&p, pts, None, None);
        let start = Instant::now();
        let kept = expect_ok(name, &p, &["--threads", "2"], 30);
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "{name}: {:?}",
            start.elapsed()
        );
        assert!(kept.len() <= pts.len());
        if *name != "collinear" && *name != "coplanar" && *name != "duplicated-10x" {
            assert_eq!(
                kept.len(),
                pts.len(),
                "{name}: nothing can be judged, nothing removed"
            );
        }
    }
    // At UTM offsets (1e6 m): coplanar and all-identical.
    let off = [1_000_000.0, 1_000_000.0, 100.0];
    for (name, pts) in [
        ("utm-coplanar", plane),
        ("utm-identical", vec![[5.0, 5.0, 0.0]; 3000]),
    ] {
        let ints = ints_of(&pts, [0.0; 3]);
        let p = t.join(&format!("{name}.las"));
        std::fs::write(&p, build_las(2, off, &ints, b"", b"")).unwrap();
        let kept = expect_ok(name, &p, &["--threads", "2"], 30);
        if name == "utm-identical" {
            assert_eq!(kept.len(), pts.len());
        }
    }
}
