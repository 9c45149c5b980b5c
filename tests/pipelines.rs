//! Pipelines (issue 17): standard input (`-`) and virtual point clouds (`.vpc`).

mod common;

use common::*;
use serde_json::Value;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Output, Stdio};

/// Runs the binary with `stdin` piped in (written from another thread, so a large
/// input cannot dead-lock against a full stdout pipe).
fn run_piped(args: &[&str], stdin: Vec<u8>, cwd: Option<&Path>) -> Output {
    let mut c = bin();
    c.args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    if let Some(d) = cwd {
        c.current_dir(d);
    }
    let mut child = c.spawn().expect("spawn pointsieve");
    let mut w = child.stdin.take().unwrap();
    let feeder = std::thread::spawn(move || {
        // The run may refuse before reading: a broken pipe is then expected.
        let _ = w.write_all(&stdin);
    });
    let o = child.wait_with_output().unwrap();
    feeder.join().unwrap();
    o
}

fn ok_piped(args: &[&str], stdin: Vec<u8>) -> Output {
    let o = run_piped(args, stdin, None);
    assert!(
        o.status.success(),
        "pointsieve {args:?} < pipe failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// Entries of a folder (hidden ones included), sorted.
fn listing(d: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// The result of reading a pipe equals the result of reading the same file, byte for
/// byte: to a file and to stdout (`-o -`), for LAS and for LAZ, for each method.
#[test]
fn stdin_equals_file_for_las_and_laz() {
    let t = TempDir::new("pipe-eq");
    let las = synth(&t, "scene", 12_000, 3);
    let laz = data("autzen_trim.laz");
    for (input, methods) in [
        (&las, &[&[][..], &["--method", "sor"][..]][..]),
        (
            &laz,
            &[&["--method", "sor"][..], &["--method", "radius"][..]][..],
        ),
    ] {
        let bytes = std::fs::read(input).unwrap();
        for m in methods {
            for ext in ["las", "laz"] {
                let from_file = t.join(&format!("file.{ext}"));
                let from_pipe = t.join(&format!("pipe.{ext}"));
                ok(&[&["denoise", s(input), "-o", s(&from_file), "-q"][..], m].concat());
                ok_piped(
                    &[&["denoise", "-", "-o", s(&from_pipe), "-q"][..], m].concat(),
                    bytes.clone(),
                );
                let (a, b) = (
                    std::fs::read(&from_file).unwrap(),
                    std::fs::read(&from_pipe).unwrap(),
                );
                assert!(
                    a == b,
                    "{} {m:?} .{ext}: the pipe's output differs",
                    input.display()
                );
            }
            // In the middle of a pipe: stdin to stdout.
            let from_file = t.join("file.las");
            ok(&[&["denoise", s(input), "-o", s(&from_file), "-q"][..], m].concat());
            let o = ok_piped(
                &[&["denoise", "-", "-o", "-", "-q"][..], m].concat(),
                bytes.clone(),
            );
            assert!(
                o.stdout == std::fs::read(&from_file).unwrap(),
                "{} {m:?}: - -o - differs from the file run",
                input.display()
            );
        }
    }
    // Nothing is left in the output folder: no spool, no scratch folder.
    let left: Vec<String> = listing(&t.0)
        .into_iter()
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

/// `-` among tiles is one tile of the cloud; its output in `-o DIR` is `stdin.las`, with
/// the same bytes as that tile's output when the tile is given as a file.
#[test]
fn stdin_as_one_tile_among_files() {
    let t = TempDir::new("pipe-tiles");
    let tiles = four_tiles(&t, "tiles");
    let (direct, mixed) = (t.join("direct"), t.join("mixed"));
    std::fs::create_dir_all(&direct).unwrap();
    std::fs::create_dir_all(&mixed).unwrap();
    let mut args: Vec<&str> = vec!["denoise"];
    args.extend(tiles.iter().map(|p| s(p)));
    args.extend(["-o", s(&direct), "-q"]);
    ok(&args);
    let mut args: Vec<&str> = vec!["denoise", s(&tiles[0]), "-"];
    args.extend(tiles[2..].iter().map(|p| s(p)));
    args.extend(["-o", s(&mixed), "-q"]);
    ok_piped(&args, std::fs::read(&tiles[1]).unwrap());
    assert_eq!(
        listing(&mixed),
        ["stdin.las", "tile0.las", "tile2.las", "tile3.las"]
    );
    for (a, b) in [
        ("tile0.las", "tile0.las"),
        ("tile1.las", "stdin.las"),
        ("tile2.las", "tile2.las"),
        ("tile3.las", "tile3.las"),
    ] {
        assert!(
            std::fs::read(direct.join(a)).unwrap() == std::fs::read(mixed.join(b)).unwrap(),
            "{a} vs {b}"
        );
    }
}

/// What `-` refuses, each with exit 2 and a message naming standard input, and nothing
/// written.
#[test]
fn stdin_refusals_and_errors_name_stdin() {
    let t = TempDir::new("pipe-err");
    let las = synth(&t, "plane", 2_000, 1);
    let bytes = std::fs::read(&las).unwrap();
    let out = t.join("out");
    std::fs::create_dir_all(&out).unwrap();
    let o_file = t.join("o.las");
    let cases: Vec<(Vec<&str>, Vec<u8>, &str)> = vec![
        (
            vec!["denoise", "-", "-", "-o", s(&out)],
            bytes.clone(),
            "only once",
        ),
        (
            vec!["denoise", "-", "-o", s(&out)],
            bytes.clone(),
            "-o FILE or -o -",
        ),
        (
            vec!["denoise", "-", s(&las), "-o", "-"],
            bytes.clone(),
            "exactly one input",
        ),
        (
            vec!["denoise", "-", "-o", s(&o_file)],
            Vec::new(),
            "<stdin>: standard input is empty",
        ),
        (
            vec!["denoise", "-", "-o", s(&o_file)],
            b"hello".to_vec(),
            "<stdin>: not a LAS/LAZ file",
        ),
        (
            vec!["denoise", "-", "-o", s(&o_file)],
            bytes[..1000].to_vec(),
            "<stdin>: header says",
        ),
    ];
    for (args, input, want) in cases {
        let o = run_piped(&args, input, None);
        let e = refused(&o, &[want]);
        assert!(!e.contains("spool"), "{args:?} names the spool file: {e}");
        assert!(
            listing(&out).is_empty() && !o_file.exists(),
            "{args:?} wrote something"
        );
        let hidden: Vec<String> = listing(&t.0)
            .into_iter()
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(hidden.is_empty(), "{args:?} left {hidden:?}");
    }
}

/// Four tiles of a scene, split by x, in `t/dir/tile{0..3}.las`.
fn four_tiles(t: &TempDir, dir: &str) -> Vec<PathBuf> {
    let scene = synth(t, "scene", 16_000, 5);
    let (src, recs) = records(&scene);
    let f = src.header.format;
    let mut xs: Vec<i32> = recs.iter().map(|r| f.xyz(r)[0]).collect();
    xs.sort();
    let q = |k: usize| xs[xs.len() * k / 4];
    let d = t.join(dir);
    std::fs::create_dir_all(&d).unwrap();
    (0..4)
        .map(|tile| {
            let sel: Vec<Vec<u8>> = recs
                .iter()
                .filter(|r| (1..4).filter(|&k| f.xyz(r)[0] >= q(k)).count() == tile)
                .cloned()
                .collect();
            let p = d.join(format!("tile{tile}.las"));
            write_records(&p, &src, &sel);
            p
        })
        .collect()
}

/// A `.vpc` over four tiles is the four tiles: same output bytes; the `.vpc` written
/// beside the outputs lists them with their counts and reads back as an input.
#[test]
fn vpc_equals_its_tiles_and_writes_a_vpc_over_the_outputs() {
    let t = TempDir::new("vpc-eq");
    let tiles = four_tiles(&t, "tiles");
    let hrefs: Vec<String> = (0..4).map(|i| format!("./tile{i}.las")).collect();
    let counts: Vec<u64> = tiles.iter().map(|p| count(p)).collect();
    let vpc = t.join("tiles/all.vpc");
    write_vpc(&vpc, &hrefs, &counts);
    let (direct, via) = (t.join("direct"), t.join("via"));
    std::fs::create_dir_all(&direct).unwrap();
    std::fs::create_dir_all(&via).unwrap();
    let mut args: Vec<&str> = vec!["denoise"];
    args.extend(tiles.iter().map(|p| s(p)));
    args.extend(["-o", s(&direct), "-q", "--chunk-points", "3000"]);
    ok(&args);
    ok(&[
        "denoise",
        s(&vpc),
        "-o",
        s(&via),
        "-q",
        "--chunk-points",
        "3000",
    ]);
    assert_eq!(
        listing(&via),
        [
            "all.vpc",
            "tile0.las",
            "tile1.las",
            "tile2.las",
            "tile3.las"
        ]
    );
    for i in 0..4 {
        let n = format!("tile{i}.las");
        assert!(
            std::fs::read(direct.join(&n)).unwrap() == std::fs::read(via.join(&n)).unwrap(),
            "{n} differs"
        );
    }
    // The written .vpc: same structure, hrefs to the outputs, counts of the outputs.
    let written: Value =
        serde_json::from_slice(&std::fs::read(via.join("all.vpc")).unwrap()).unwrap();
    let feats = written["features"].as_array().unwrap();
    assert_eq!(feats.len(), 4);
    let mut removed = 0;
    for (i, f) in feats.iter().enumerate() {
        let href = f["assets"]["data"]["href"].as_str().unwrap();
        assert_eq!(href, format!("./tile{i}.las"));
        let n = count(&via.join(format!("tile{i}.las")));
        assert_eq!(f["properties"]["pc:count"].as_u64(), Some(n), "tile {i}");
        removed += counts[i] - n;
        assert_eq!(f["id"], format!("tile{i}"), "other fields are kept");
        assert_eq!(f["stac_version"], "1.0.0");
        assert!(
            f["assets"]["data"].get("file:size").is_none(),
            "the input's size is dropped"
        );
    }
    assert!(
        removed > 0,
        "the run removed nothing: the counts test nothing"
    );
    // It reads back as an input: the same as its tiles given directly.
    let (again_vpc, again_direct) = (t.join("again-vpc"), t.join("again-direct"));
    std::fs::create_dir_all(&again_vpc).unwrap();
    std::fs::create_dir_all(&again_direct).unwrap();
    ok(&[
        "denoise",
        s(&via.join("all.vpc")),
        "-o",
        s(&again_vpc),
        "-q",
        "--method",
        "sor",
    ]);
    let mut args: Vec<&str> = vec!["denoise"];
    let outs: Vec<PathBuf> = (0..4).map(|i| via.join(format!("tile{i}.las"))).collect();
    args.extend(outs.iter().map(|p| s(p)));
    args.extend(["-o", s(&again_direct), "-q", "--method", "sor"]);
    ok(&args);
    for i in 0..4 {
        let n = format!("tile{i}.las");
        assert!(
            std::fs::read(again_vpc.join(&n)).unwrap()
                == std::fs::read(again_direct.join(&n)).unwrap()
        );
    }
    // `info` lists the tiles and the totals.
    let o = ok(&["info", s(&via.join("all.vpc"))]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("virtual point cloud: 4 tile(s)"), "{text}");
    let total: u64 = (0..4)
        .map(|i| count(&via.join(format!("tile{i}.las"))))
        .sum();
    assert!(
        text.contains(&format!(
            "points: {total} in 4 readable tile(s) (the .vpc lists {total})"
        )),
        "{text}"
    );
    for i in 0..4 {
        assert!(
            text.contains(&format!("tile {}: ./tile{i}.las", i + 1)),
            "{text}"
        );
    }
}

/// Relative hrefs resolve against the `.vpc`'s folder, not the working directory:
/// `./x`, `x`, `../dir/x` and absolute paths; a single-tile `.vpc` with `-o FILE`
/// writes that file and no `.vpc`.
#[test]
fn vpc_relative_paths_resolve_against_its_folder() {
    let t = TempDir::new("vpc-rel");
    let tiles = four_tiles(&t, "data/tiles");
    std::fs::create_dir_all(t.join("data/lists")).unwrap();
    let hrefs = vec![
        "../tiles/tile0.las".to_string(),
        "./sub/tile1.las".to_string(),
        "sub/tile2.las".to_string(),
        s(&tiles[3]).to_string(),
    ];
    let sub = t.join("data/lists/sub");
    std::fs::create_dir_all(&sub).unwrap();
    std::fs::copy(&tiles[1], sub.join("tile1.las")).unwrap();
    std::fs::copy(&tiles[2], sub.join("tile2.las")).unwrap();
    let vpc = t.join("data/lists/mixed.vpc");
    write_vpc(&vpc, &hrefs, &[0, 0, 0, 0]);
    let (direct, via) = (t.join("direct"), t.join("via"));
    std::fs::create_dir_all(&direct).unwrap();
    std::fs::create_dir_all(&via).unwrap();
    let mut args: Vec<&str> = vec!["denoise"];
    args.extend(tiles.iter().map(|p| s(p)));
    args.extend(["-o", s(&direct), "-q", "--method", "sor"]);
    ok(&args);
    // Run from an unrelated working directory, with relative paths to the .vpc and -o.
    let o = run_piped(
        &[
            "denoise",
            "data/lists/mixed.vpc",
            "-o",
            "via",
            "-q",
            "--method",
            "sor",
        ],
        Vec::new(),
        Some(&t.0),
    );
    assert!(o.status.success(), "{}", stderr(&o));
    for i in 0..4 {
        let n = format!("tile{i}.las");
        assert!(
            std::fs::read(direct.join(&n)).unwrap() == std::fs::read(via.join(&n)).unwrap(),
            "{n}"
        );
    }
    assert!(via.join("mixed.vpc").exists());
    // One tile, -o FILE: that file only.
    let one = t.join("data/lists/one.vpc");
    write_vpc(&one, &["../tiles/tile0.las".to_string()], &[1]);
    let out = t.join("one.las");
    ok(&["denoise", s(&one), "-o", s(&out), "-q", "--method", "sor"]);
    assert!(std::fs::read(&out).unwrap() == std::fs::read(direct.join("tile0.las")).unwrap());
    assert!(!t.join("one.vpc").exists());
}

/// A missing tile stops the run before any work (exit 2, the message names the tile),
/// and so do a malformed `.vpc` and a remote tile; nothing is written.
#[test]
fn vpc_missing_tile_and_bad_files_are_refused_before_any_work() {
    let t = TempDir::new("vpc-missing");
    let tiles = four_tiles(&t, "tiles");
    let out = t.join("out");
    std::fs::create_dir_all(&out).unwrap();
    let bad = t.join("tiles/bad.vpc");
    let cases: Vec<(String, &str)> = vec![
        (
            serde_json::to_string(&vpc_json(
                &["./tile0.las".into(), "./gone.laz".into()],
                &[1, 1],
            ))
            .unwrap(),
            "tile ./gone.laz of",
        ),
        (
            serde_json::to_string(&vpc_json(&["https://example.com/t.laz".into()], &[1])).unwrap(),
            "remote tile https://example.com/t.laz",
        ),
        (
            "{\"type\": \"Feature\"}".into(),
            "not a virtual point cloud",
        ),
        ("not json".into(), "invalid JSON"),
        (
            "{\"type\":\"FeatureCollection\",\"features\":[]}".into(),
            "lists no tiles",
        ),
    ];
    for (text, want) in cases {
        std::fs::write(&bad, &text).unwrap();
        let o = run(&["denoise", s(&bad), "-o", s(&out), "-q"]);
        refused(&o, &[want]);
        assert!(
            listing(&out).is_empty(),
            "{want}: wrote {:?}",
            listing(&out)
        );
    }
    // The missing tile's message names its resolved path.
    std::fs::write(
        &bad,
        serde_json::to_string(&vpc_json(&["./gone.laz".into()], &[1])).unwrap(),
    )
    .unwrap();
    let e = stderr(&run(&["denoise", s(&bad), "-o", s(&out), "-q"]));
    assert!(e.contains(s(&t.join("tiles/gone.laz"))), "{e}");
    // A tile also given directly is the same file twice.
    let good = t.join("tiles/good.vpc");
    write_vpc(
        &good,
        &["./tile0.las".into(), "./tile1.las".into()],
        &[1, 1],
    );
    let o = run(&["denoise", s(&good), s(&tiles[1]), "-o", s(&out), "-q"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("are the same file"), "{}", stderr(&o));
    // -o into the .vpc's own folder would overwrite its tiles (and the .vpc).
    let o = run(&["denoise", s(&good), "-o", s(&t.join("tiles")), "-q"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("refusing to overwrite the input"),
        "{}",
        stderr(&o)
    );
    // info marks the missing tile.
    std::fs::write(
        &bad,
        serde_json::to_string(&vpc_json(
            &["./tile0.las".into(), "./gone.laz".into()],
            &[1, 1],
        ))
        .unwrap(),
    )
    .unwrap();
    let o = ok(&["info", s(&bad)]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("tile 2: ./gone.laz: MISSING"), "{text}");
    assert!(text.contains("missing tiles: 1"), "{text}");
}

/// A `.vpc` and standard input together: the `.vpc`'s tiles, then the pipe's tile.
#[test]
fn vpc_and_stdin_in_one_run() {
    let t = TempDir::new("vpc-stdin");
    let tiles = four_tiles(&t, "tiles");
    let vpc = t.join("tiles/three.vpc");
    write_vpc(
        &vpc,
        &(0..3).map(|i| format!("./tile{i}.las")).collect::<Vec<_>>(),
        &[0, 0, 0],
    );
    let (direct, via) = (t.join("direct"), t.join("via"));
    std::fs::create_dir_all(&direct).unwrap();
    std::fs::create_dir_all(&via).unwrap();
    let mut args: Vec<&str> = vec!["denoise"];
    args.extend(tiles.iter().map(|p| s(p)));
    args.extend(["-o", s(&direct), "-q", "--method", "sor"]);
    ok(&args);
    ok_piped(
        &[
            "denoise",
            s(&vpc),
            "-",
            "-o",
            s(&via),
            "-q",
            "--method",
            "sor",
        ],
        std::fs::read(&tiles[3]).unwrap(),
    );
    assert!(
        std::fs::read(direct.join("tile3.las")).unwrap()
            == std::fs::read(via.join("stdin.las")).unwrap()
    );
    for i in 0..3 {
        let n = format!("tile{i}.las");
        assert!(std::fs::read(direct.join(&n)).unwrap() == std::fs::read(via.join(&n)).unwrap());
    }
    let written: Value =
        serde_json::from_slice(&std::fs::read(via.join("three.vpc")).unwrap()).unwrap();
    assert_eq!(written["features"].as_array().unwrap().len(), 3);
}

/// Regression: a piped run's report named the spool file as its input and the staging
/// file `pointsieve-stdout-PID.las` in the temporary folder as its output.
#[test]
fn a_piped_report_names_stdin_and_stdout() {
    let t = TempDir::new("piped-report");
    let input = synth(&t, "plane", 3000, 5);
    let rep = t.join("r.json");
    let args = [
        "denoise",
        "-",
        "-o",
        "-",
        "--method",
        "sor",
        "--report",
        rep.to_str().unwrap(),
    ];
    ok_piped(&args, std::fs::read(&input).unwrap());
    let r: Value = serde_json::from_slice(&std::fs::read(&rep).unwrap()).unwrap();
    assert_eq!(r["inputs"][0]["path"], "<stdin>", "{r}");
    assert_eq!(r["outputs"][0][0], "-", "{r}");
}

/// Regression: `-o -` with a terminal on standard output wrote binary LAS onto it.
#[test]
fn stdout_to_a_terminal_is_refused() {
    let t = TempDir::new("stdout-tty");
    let input = synth(&t, "plane", 2000, 6);
    // `script` gives the command a pseudo-terminal as its standard output.
    let cmd = format!(
        "{} denoise {} -o - --method sor; echo \"exit=$?\"",
        env!("CARGO_BIN_EXE_pointsieve"),
        input.display()
    );
    let o = std::process::Command::new("script")
        .args(["-qec", &cmd, "/dev/null"])
        .stdin(Stdio::null())
        .output()
        .expect("script (util-linux) runs");
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(
        s.contains("standard output is a terminal") && s.contains("exit=2"),
        "{s}"
    );
    assert!(!s.contains("LASF"), "LAS bytes on the terminal");
}

/// Regression: SIGTERM (and Ctrl-C) while `denoise -` waited on an idle pipe was ignored
/// until data came or the pipe closed. The run stops within a moment, exit 1,
/// "interrupted", its scratch folder removed, no output.
#[test]
#[cfg(unix)]
fn sigterm_on_an_idle_pipe_stops_the_run() {
    let t = TempDir::new("pipe-idle-term");
    let out = t.join("out.las");
    let mut child = bin()
        .args(["denoise", "-", "-o", s(&out)])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Some bytes, then nothing more: the pipe stays open and idle.
    let mut w = child.stdin.take().unwrap();
    w.write_all(b"LASF").unwrap();
    w.flush().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(500));
    let kill = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let t0 = std::time::Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break Some(st);
        }
        if t0.elapsed().as_secs() >= 10 {
            break None;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    drop(w);
    let Some(status) = status else {
        let _ = child.kill();
        let _ = child.wait();
        panic!("SIGTERM ignored while standard input was idle");
    };
    assert_interrupted_cleanly(&mut child, status, &t.0, "idle pipe");
}

/// Regression: planning a `.vpc` compared every output (and input) with every input,
/// each comparison a stat and a canonicalisation: 601 tiles took 12 s, 5,000 minutes,
/// before any point was read. 3,000 tiles (empty files: the run then stops at the first,
/// exit 2) are planned in well under a second now; the limit below leaves a wide margin
/// for a loaded machine, where the pairwise plan took minutes.
#[test]
fn planning_a_vpc_of_thousands_of_tiles_is_not_quadratic() {
    let t = TempDir::new("vpc-many");
    let tiles = t.join("tiles");
    let out = t.join("out");
    std::fs::create_dir_all(&tiles).unwrap();
    std::fs::create_dir_all(&out).unwrap();
    let n = 3000;
    let hrefs: Vec<String> = (0..n)
        .map(|i| {
            let p = tiles.join(format!("t{i:04}.las"));
            std::fs::write(&p, b"").unwrap();
            format!("tiles/t{i:04}.las")
        })
        .collect();
    let vpc = t.join("all.vpc");
    write_vpc(&vpc, &hrefs, &vec![1; n]);
    let mut child = bin()
        .args(["denoise", s(&vpc), "-o", s(&out), "-q"])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if t0.elapsed().as_secs() >= 20 {
            let _ = child.kill();
            let _ = child.wait();
            panic!("planning {n} tiles took over 20 s");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    // The plan passed: the run stopped at the first (empty) tile.
    assert_eq!(status.code(), Some(2), "{err}");
    assert!(err.contains("t0000.las"), "{err}");
}

/// Regression: with a missing TMPDIR, `-o -` was refused as a missing output folder naming
/// `pointsieve-stdout-PID.las`, a file the user never gave.
#[test]
fn a_missing_tmpdir_is_named_as_such() {
    let t = TempDir::new("no-tmpdir");
    let input = synth(&t, "plane", 1500, 8);
    let o = bin()
        .args([
            "denoise",
            input.to_str().unwrap(),
            "-o",
            "-",
            "--method",
            "sor",
        ])
        .env("TMPDIR", t.join("missing"))
        .stdout(Stdio::piped())
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(
        e.contains("temporary folder") && e.contains("TMPDIR"),
        "{e}"
    );
    assert!(!e.contains("pointsieve-stdout"), "{e}");
}
