//! COPC output (`-o OUT.copc.laz`): read back by independent readers (laspy's
//! CopcReader and copc-lib, through tests/copc_check.py), compared with the remove-mode
//! LAS output of the same run; deterministic bytes; the modes; the refusals.

mod common;
use common::*;
use pointsieve::io::las::Format;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// A SOR run (fast), asserting success.
fn sor(input: &[&Path], out: &Path, extra: &[&str]) {
    denoised(input, out, &[&["-q", "--method", "sor"], extra].concat());
}

fn python() -> Option<String> {
    common::python("laspy and copclib")
}

fn run_python(python: &str, args: &[&Path]) -> Value {
    serde_json::from_slice(&run_script(python, "copc_check.py", args)).unwrap()
}

/// Denoises `input` to COPC and to LAS (remove mode) and checks the COPC file with the
/// independent readers against the LAS file. Returns the facts.
fn check_against_las(t: &TempDir, python: &str, input: &Path, name: &str) -> Value {
    let copc = t.join(&format!("{name}.copc.laz"));
    let las = t.join(&format!("{name}.las"));
    sor(&[input], &copc, &[]);
    sor(&[input], &las, &[]);
    let (_, recs) = records(&las);
    let v = run_python(python, &[&copc, &las]);
    let n = recs.len() as u64;
    assert!(n > 0);
    assert_eq!(v["points"], n, "{v}");
    assert_eq!(v["query_all"], n, "{v}");
    assert_eq!(v["version"], "1.4", "{v}");
    for fact in [
        "same_points",
        "bounds_are_data",
        "bounds_match_ref",
        "nodes_inside",
        "box_same",
        "plain_same",
        "wkt_bit",
    ] {
        assert_eq!(v[fact], true, "{fact}: {v}");
    }
    assert_eq!(v["node_points_sum"], n, "{v}");
    assert!(v["largest_node"].as_u64().unwrap() <= 65_536, "{v}");
    assert!(v["box_expected"].as_u64().unwrap() > 0, "{v}");
    assert!(v["box_expected"].as_u64().unwrap() < n, "{v}");
    match &v["copclib"] {
        Value::Null => assert!(
            std::env::var("POINTSIEVE_REQUIRE_LASPY").is_err(),
            "copc-lib's reader is missing: pip install copclib into the POINTSIEVE_PYTHON venv (.ci/run does)"
        ),
        c => {
            assert_eq!(c["points"], n, "{v}");
            assert_eq!(c["read"], n, "{v}");
            assert_eq!(c["valid_bounds"], true, "{v}");
            assert_eq!(c["same_points"], true, "{v}");
        }
    }
    v
}

#[test]
fn real_file_reads_back_in_laspy_and_copclib() {
    let Some(py) = python() else { return };
    let t = TempDir::new("copc-autzen");
    let v = check_against_las(&t, &py, &data("autzen_trim.laz"), "autzen");
    // LAS 1.2 point format 3 → COPC 7, with the input's WKT CRS kept.
    assert_eq!(v["format"], 7, "{v}");
    assert_eq!(v["wkt_vlr"], true, "{v}");
    // More than one node: a root sample and children.
    assert!(v["levels"].as_u64().unwrap() >= 2, "{v}");
    let root = v["root_points"].as_u64().unwrap();
    assert!((15_000..18_000).contains(&root), "{v}");
}

#[test]
fn synthetic_scene_builds_a_deeper_tree() {
    let Some(py) = python() else { return };
    let t = TempDir::new("copc-scene");
    let scene = synth(&t, "scene", 300_000, 4);
    let v = check_against_las(&t, &py, &scene, "scene");
    // Point format 1 → 6; the synthetic scene has no CRS, and neither has its COPC file.
    assert_eq!(v["format"], 6, "{v}");
    assert_eq!(v["wkt_vlr"], false, "{v}");
    assert!(v["levels"].as_u64().unwrap() >= 3, "{v}");
}

#[test]
fn copc_bytes_do_not_depend_on_runs_threads_or_chunks() {
    let t = TempDir::new("copc-determinism");
    let scene = synth(&t, "scene", 150_000, 9);
    let out = t.join("a.copc.laz");
    let mut seen: Option<Vec<u8>> = None;
    for extra in [
        &["--threads", "1"][..],
        &["--threads", "2"][..],
        &["--threads", "2", "--chunk-points", "5000"][..],
        &["--threads", "1"][..],
    ] {
        sor(&[&scene], &out, extra);
        let b = std::fs::read(&out).unwrap();
        match &seen {
            None => seen = Some(b),
            Some(s) => assert!(*s == b, "COPC bytes differ with {extra:?}"),
        }
    }
    // The same points as the LAS output, read by pointsieve's own LAZ reader.
    let las = t.join("a.las");
    sor(&[&scene], &las, &[]);
    let key = |f: Format, r: &[u8], gps_at: usize| {
        (
            f.xyz(r),
            f.class(r),
            [r[12], r[13]],
            r[gps_at..gps_at + 8].to_vec(),
        )
    };
    let (ci, crecs) = records(&out);
    let (li, lrecs) = records(&las);
    assert_eq!(ci.header.format, Format(6));
    assert_eq!(ci.header.version, (1, 4));
    assert_eq!(li.header.format, Format(1));
    let mut a: Vec<_> = crecs.iter().map(|r| key(Format(6), r, 22)).collect();
    let mut b: Vec<_> = lrecs.iter().map(|r| key(Format(1), r, 20)).collect();
    a.sort();
    b.sort();
    assert_eq!(a.len(), b.len());
    assert!(a == b, "COPC and LAS outputs hold different points");
    // The records are reordered (by octree node), not copied in input order.
    assert_ne!(a.len(), 0);
}

#[test]
fn modes_write_their_fields_into_copc() {
    let t = TempDir::new("copc-modes");
    let scene = synth(&t, "scene", 20_000, 2);
    let las = t.join("kept.las");
    sor(&[&scene], &las, &[]);
    let removed = 20_000 - records(&las).1.len();
    assert!(removed > 0);
    // --class 200 fits COPC's point formats even from a format 1 input.
    let classify = t.join("classify.copc.laz");
    sor(
        &[&scene],
        &classify,
        &["--mode", "classify", "--class", "200"],
    );
    let (_, recs) = records(&classify);
    assert_eq!(recs.len(), 20_000);
    assert_eq!(
        recs.iter().filter(|r| Format(6).class(r) == 200).count(),
        removed
    );
    let withheld = t.join("withheld.copc.laz");
    sor(&[&scene], &withheld, &["--mode", "withheld"]);
    let (_, recs) = records(&withheld);
    assert_eq!(
        recs.iter().filter(|r| Format(6).withheld(r)).count(),
        removed
    );
    let score = t.join("score.copc.laz");
    sor(&[&scene], &score, &["--mode", "score"]);
    let (si, recs) = records(&score);
    assert_eq!(si.header.record_len, 30 + 5);
    assert_eq!(recs.iter().filter(|r| r[34] > 0).count(), removed);
    if let Some(py) = python() {
        let script = "import sys, laspy, numpy as np\nc = laspy.CopcReader.open(sys.argv[1])\np = c.query()\nprint(len(p), int(np.sum(p.sieve_pass > 0)), float(np.max(p.sieve_shift)))";
        let o = std::process::Command::new(&py)
            .args(["-c", script])
            .arg(&score)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let s = String::from_utf8_lossy(&o.stdout);
        let v: Vec<&str> = s.split_whitespace().collect();
        assert_eq!(v[0], "20000");
        assert_eq!(v[1].parse::<usize>().unwrap(), removed);
        assert!(v[2].parse::<f64>().unwrap() > 0.0);
    }
}

#[test]
fn copc_suffix_is_case_insensitive_and_copc_tiles_stay_copc() {
    let t = TempDir::new("copc-names");
    let a = synth(&t, "scene", 8_000, 1);
    let b = synth(&t, "scene", 8_000, 2);
    let (ca, cb) = (t.join("a.copc.laz"), t.join("B.COPC.LAZ"));
    sor(&[&a], &ca, &[]);
    sor(&[&b], &cb, &[]);
    let is_copc = |p: &Path| {
        let bytes = std::fs::read(p).unwrap();
        bytes[24..26] == [1, 4] && &bytes[377..381] == b"copc"
    };
    assert!(is_copc(&ca) && is_copc(&cb));
    // Several COPC inputs with -o DIR: each output keeps its input's name and format.
    let dir = t.join("out");
    std::fs::create_dir(&dir).unwrap();
    sor(&[&ca, &cb], &dir, &[]);
    assert!(is_copc(&dir.join("a.copc.laz")) && is_copc(&dir.join("B.COPC.LAZ")));
}

/// `src` with a GeoTIFF key directory (EPSG:32610) and no WKT.
fn with_geotiff(src: &Path, dst: &Path) {
    let b = std::fs::read(src).unwrap();
    let otp = u32::from_le_bytes(b[96..100].try_into().unwrap()) as usize;
    let nv = u32::from_le_bytes(b[100..104].try_into().unwrap());
    let keys: Vec<u16> = vec![1, 1, 0, 1, 3072, 0, 1, 32610];
    let payload: Vec<u8> = keys.iter().flat_map(|k| k.to_le_bytes()).collect();
    let mut vlr = vec![0u8; 54];
    vlr[2..2 + 15].copy_from_slice(b"LASF_Projection");
    vlr[18..20].copy_from_slice(&34735u16.to_le_bytes());
    vlr[20..22].copy_from_slice(&(payload.len() as u16).to_le_bytes());
    vlr.extend_from_slice(&payload);
    let mut out = b[..otp].to_vec();
    out.extend_from_slice(&vlr);
    out.extend_from_slice(&b[otp..]);
    out[96..100].copy_from_slice(&((otp + vlr.len()) as u32).to_le_bytes());
    out[100..104].copy_from_slice(&(nv + 1).to_le_bytes());
    std::fs::write(dst, out).unwrap();
}

#[test]
fn geotiff_only_crs_is_refused_before_any_work() {
    let t = TempDir::new("copc-geotiff");
    let base = synth(&t, "scene", 5_000, 3);
    let geo = t.join("geo.las");
    with_geotiff(&base, &geo);
    let out = t.join("geo.copc.laz");
    let report = t.join("r.json");
    let o = run(&[
        "denoise",
        geo.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--report",
        report.to_str().unwrap(),
        "--method",
        "sor",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("geo.las") && e.contains("GeoTIFF") && e.contains("WKT"),
        "{e}"
    );
    // Refused after reading the headers, before the first pass.
    assert!(!e.contains("pass 1"), "{e}");
    assert!(!out.exists() && !report.exists());
    let left: Vec<_> = std::fs::read_dir(&t.0)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    // The same input to LAZ keeps its GeoTIFF keys and works.
    sor(&[&geo], &t.join("geo.laz"), &[]);
}

#[test]
fn format_copc_names_each_tile_after_its_input() {
    let t = TempDir::new("copc-format");
    let a = synth(&t, "scene", 6_000, 1);
    let b_las = synth(&t, "scene", 6_000, 2);
    let b = t.join("b.laz");
    sor(&[&b_las], &b, &["--passes", "1", "--sigma", "100"]);
    let plain = t.join("plain");
    let copc = t.join("copc");
    std::fs::create_dir(&plain).unwrap();
    std::fs::create_dir(&copc).unwrap();
    sor(&[&a, &b], &plain, &[]);
    sor(&[&a, &b], &copc, &["--format", "copc"]);
    let a_name = a.file_stem().unwrap().to_str().unwrap();
    for (las, cp) in [
        (
            plain.join(format!("{a_name}.las")),
            copc.join(format!("{a_name}.copc.laz")),
        ),
        (plain.join("b.laz"), copc.join("b.copc.laz")),
    ] {
        let (ci, crecs) = records(&cp);
        assert_eq!(ci.header.version, (1, 4), "{}", cp.display());
        assert!(ci.vlrs[0].is_copc());
        assert_eq!(crecs.len(), records(&las).1.len(), "{}", cp.display());
    }
    // --format with one output file or stdout: refused before any work.
    for o in [t.join("x.laz"), PathBuf::from("-")] {
        let r = run(&[
            "denoise",
            a.to_str().unwrap(),
            "-o",
            o.to_str().unwrap(),
            "--format",
            "copc",
        ]);
        assert_eq!(r.status.code(), Some(2));
        let e = String::from_utf8_lossy(&r.stderr);
        assert!(e.contains("--format copc") && !e.contains("pass 1"), "{e}");
        assert!(r.stdout.is_empty());
    }
    assert!(!t.join("x.laz").exists());
}

/// A LAS 1.`minor` file of point format `fmt` with `extra` extra bytes: a noisy plane,
/// every other byte random (GPS times, flags, scan angles, colour, waveform packets).
fn every_field_file(path: &Path, minor: u8, fmt: u8, extra: u16) {
    use pointsieve::io::las::{FORMAT_SIZES, LasWriter, new_header};
    let size = raw::header_size_for(minor);
    let mut h = new_header(0, [0.001; 3], [1000.0, 2000.0, 0.0]);
    h.raw.resize(size, 0);
    h.raw[at::VERSION_MINOR] = minor;
    put(&mut h.raw, at::HEADER_SIZE, &(size as u16).to_le_bytes());
    put(
        &mut h.raw,
        at::OFFSET_TO_POINTS,
        &(size as u32).to_le_bytes(),
    );
    h.raw[at::FORMAT] = fmt;
    let rl = FORMAT_SIZES[fmt as usize] + extra;
    put(&mut h.raw, at::RECORD_LEN, &rl.to_le_bytes());
    h.version = (1, minor);
    h.format = Format(fmt);
    h.record_len = rl;
    h.offset_to_points = size as u32;
    let f = h.format;
    let mut w =
        LasWriter::with_header(path, &h, &[], &[], false, &pointsieve::io::Temps::new()).unwrap();
    let mut r = Lcg(fmt as u64 * 7 + 3);
    for i in 0..3000 {
        let mut rec: Vec<u8> = (0..rl).map(|_| (r.next() * 256.0) as u8).collect();
        let (x, y) = (r.next() * 30.0, r.next() * 30.0);
        let z = if i % 100 == 7 {
            5.0 + r.next() * 10.0
        } else {
            0.01 * r.next()
        };
        f.set_xyz(&mut rec, [x, y, z].map(|v| (v / 0.001) as i32));
        if f.extended() {
            rec[14] = 0x11 + (rec[14] & 0x10); // return 1 of 1 or 2
            rec[15] &= !0x04; // not withheld
        } else {
            rec[14] = 0x09 | (rec[14] & 0xC0) | (rec[14] & 0x08) << 1; // scan flags random
            rec[15] &= !0x80;
        }
        w.write(&rec).unwrap();
    }
    w.finish().unwrap().commit().unwrap();
}

#[test]
fn every_point_format_converts_to_copc() {
    use pointsieve::io::las::FORMAT_SIZES;
    let py = python();
    let t = TempDir::new("copc-formats");
    for fmt in 0..=10u8 {
        let minor = match fmt {
            0..=3 => 2,
            4 | 5 => 3,
            _ => 4,
        };
        let extra = if fmt % 2 == 0 { 3 } else { 0 };
        let input = t.join(&format!("f{fmt}.las"));
        every_field_file(&input, minor, fmt, extra);
        let las = t.join(&format!("f{fmt}-out.las"));
        let copc = t.join(&format!("f{fmt}-out.copc.laz"));
        sor(&[&input], &las, &[]);
        sor(&[&input], &copc, &[]);
        let (ci, crecs) = records(&copc);
        let (_, lrecs) = records(&las);
        let want = match fmt {
            0 | 1 | 4 | 6 | 9 => 6,
            2 | 3 | 5 | 7 => 7,
            _ => 8,
        };
        assert_eq!(ci.header.format, Format(want), "format {fmt}");
        assert_eq!(
            ci.header.record_len,
            FORMAT_SIZES[want as usize] + extra,
            "format {fmt}"
        );
        // Extra bytes follow the COPC fields, with the points they belong to.
        let eb = |r: &[u8], f: u8| {
            let at = FORMAT_SIZES[f as usize] as usize;
            (Format(f).xyz(r), r[at..at + extra as usize].to_vec())
        };
        let mut a: Vec<_> = crecs.iter().map(|r| eb(r, want)).collect();
        let mut b: Vec<_> = lrecs.iter().map(|r| eb(r, fmt)).collect();
        a.sort();
        b.sort();
        assert!(a == b, "format {fmt}: extra bytes moved or lost");
        if let Some(py) = &py {
            let v = run_python(py, &[&copc, &las]);
            for fact in ["same_points", "plain_same", "nodes_inside", "box_same"] {
                assert_eq!(v[fact], true, "format {fmt}, {fact}: {v}");
            }
            if let Value::Object(c) = &v["copclib"] {
                assert_eq!(c["same_points"], true, "format {fmt}: {v}");
            }
        }
    }
}

/// SIGINT while the COPC file is written (its temporary record file exists): exit 1,
/// and neither the output nor a temporary file is left.
#[test]
fn interrupt_while_writing_copc_leaves_nothing() {
    let t = TempDir::new("copc-sigint");
    let input = synth(&t, "scene", 600_000, 6);
    let outdir = t.join("out");
    std::fs::create_dir(&outdir).unwrap();
    let out = outdir.join("o.copc.laz");
    let mut child = bin()
        .args([
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--method",
            "sor",
            "--threads",
            "1",
        ])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let spill = |d: &Path| {
        std::fs::read_dir(d)
            .unwrap()
            .filter_map(|e| e.ok())
            .any(|e| {
                e.file_name()
                    .to_string_lossy()
                    .starts_with(".o.copc.laz.points.")
            })
    };
    let start = std::time::Instant::now();
    while !spill(&outdir) {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before its COPC writer started"
        );
        assert!(start.elapsed().as_secs() < 120, "no COPC writer started");
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    let _ = std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status();
    let status = child.wait().unwrap();
    assert_interrupted_cleanly(&mut child, status, &outdir, "SIGINT while writing COPC");
}
