//! Sharded runs (`plan`, `shard`, `merge`, `write`) driven from the test as any engine
//! would drive them: the output bytes equal `pointsieve denoise` with shards much
//! smaller than the cloud, for one input and for four tiles; stale, foreign and changed
//! files are refused by name; a step run twice writes the same bytes.

mod common;
use common::*;
use std::path::Path;
use std::process::Output;

/// What a driven run did.
#[derive(Default, Debug)]
struct Driven {
    shards: usize,
    passes: usize,
    /// Shard steps run (replays included).
    steps: usize,
    /// Steps that needed a wider halo at least once.
    widened: usize,
    /// Steps whose core was smaller than their load (a halo crossing a shard border).
    with_halo: usize,
    /// Fewest records a finished step read (it skips inputs that do not reach its box).
    min_read: f64,
    /// Fewest points a finished step loaded (core and halo).
    min_loaded: f64,
}

fn field(out: &Output, name: &str) -> f64 {
    let text = String::from_utf8_lossy(&out.stdout);
    let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap_or_else(|e| {
        panic!("not JSON ({e}): {text}");
    });
    v[name].as_f64().unwrap_or_else(|| {
        v[name]
            .as_bool()
            .map(|b| b as u8 as f64)
            .unwrap_or_else(|| panic!("no {name} in {text}"))
    })
}

/// Runs every pass of a planned run (replaying steps after each merge), then `write`
/// (per input when `per_input`).
fn drive(shared: &Path, per_input: Option<usize>) -> Driven {
    let plan: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(shared.join("plan.json")).unwrap()).unwrap();
    let mut d = Driven {
        shards: plan["shards"].as_array().unwrap().len(),
        min_read: f64::INFINITY,
        min_loaded: f64::INFINITY,
        ..Driven::default()
    };
    let mut pass = 1;
    loop {
        let mut todo: Vec<usize> = (0..d.shards).collect();
        let mut merges = 0;
        while !todo.is_empty() {
            let mut again = Vec::new();
            let mut key: Option<String> = None;
            for &i in &todo {
                let o = run(&[
                    "shard",
                    s(shared),
                    "--shard",
                    &i.to_string(),
                    "--pass",
                    &pass.to_string(),
                ]);
                d.steps += 1;
                match o.status.code() {
                    Some(0) => {
                        if field(&o, "attempts") > 1.0 {
                            d.widened += 1;
                        }
                        if field(&o, "loaded") > field(&o, "core") {
                            d.with_halo += 1;
                        }
                        d.min_read = d.min_read.min(field(&o, "read"));
                        d.min_loaded = d.min_loaded.min(field(&o, "loaded"));
                    }
                    Some(3) => {
                        let err = String::from_utf8_lossy(&o.stderr);
                        let k = err.trim().rsplit(" key ").next().unwrap().to_string();
                        assert!(
                            key.as_ref().is_none_or(|x| *x == k),
                            "shards ask for different keys"
                        );
                        key = Some(k);
                        again.push(i);
                    }
                    _ => panic!(
                        "shard {i} pass {pass}: {}",
                        String::from_utf8_lossy(&o.stderr)
                    ),
                }
            }
            if let Some(k) = key {
                ok(&["merge", s(shared), "--pass", &pass.to_string(), "--key", &k]);
                merges += 1;
                assert!(merges < 20, "no progress");
            }
            todo = again;
        }
        let end = ok(&[
            "merge",
            s(shared),
            "--pass",
            &pass.to_string(),
            "--key",
            "end",
        ]);
        d.passes = pass;
        if field(&end, "next") == 0.0 {
            break;
        }
        pass += 1;
    }
    match per_input {
        None => {
            ok(&["write", s(shared)]);
        }
        Some(n) => {
            for j in 0..n {
                ok(&["write", s(shared), "--input", &j.to_string()]);
            }
        }
    }
    d
}

fn plan(args: &[&str], shared: &Path, shard_points: usize) -> Output {
    std::fs::create_dir_all(shared).unwrap();
    let sp = shard_points.to_string();
    let all = [
        &["plan"],
        args,
        &["--shared", s(shared), "--shard-points", &sp, "-q"],
    ]
    .concat();
    ok(&all)
}

/// One 50k-point scene in shards of about 2,000 points: SOR (one pass, and two passes
/// with scores) and the shift method with the paper's rule (two passes) give the bytes
/// of `denoise`.
#[test]
fn sor_sharded_equals_denoise_on_one_input() {
    let t = TempDir::new("shard-one");
    let scene = synth(&t, "scene", 50_000, 3);
    for (name, extra) in [
        ("remove", vec!["--method", "sor"]),
        (
            "score2",
            vec![
                "--method", "sor", "--passes", "2", "--k", "8", "--mode", "score",
            ],
        ),
    ] {
        let want = t.join(&format!("want-{name}.las"));
        let got = t.join(&format!("got-{name}.las"));
        let shared = t.join(&format!("shared-{name}"));
        let dargs = [&[s(&scene), "-o", s(&want), "-q"], extra.as_slice()].concat();
        ok(&[&["denoise"], dargs.as_slice()].concat());
        let pargs = [&[s(&scene), "-o", s(&got)], extra.as_slice()].concat();
        plan(&pargs, &shared, 2000);
        let d = drive(&shared, None);
        assert!(d.shards >= 20, "{d:?}");
        assert!(d.with_halo >= d.shards, "every shard loads a halo: {d:?}");
        assert!(
            std::fs::read(&got).unwrap() == std::fs::read(&want).unwrap(),
            "{name}: sharded output differs from denoise ({d:?})"
        );
        if name != "remove" {
            assert_eq!(d.passes, 2, "{d:?}");
        }
    }
}

/// Four tiles (a 2 x 2 split of one scene) in shards of about 2,000 points, written one
/// input at a time: the bytes of `denoise` on the same tiles, for SOR and for the shift
/// method with the paper's rule.
#[test]
fn sor_sharded_equals_denoise_on_four_tiles() {
    let t = TempDir::new("shard-tiles");
    let scene = synth(&t, "scene", 40_000, 5);
    let paths = four_tiles(&t, &scene);
    let want = t.join("want");
    let got = t.join("got");
    std::fs::create_dir_all(&want).unwrap();
    std::fs::create_dir_all(&got).unwrap();
    let ins: Vec<&str> = paths.iter().map(|p| s(p)).collect();
    let m = ["--method", "sor", "--mode", "classify", "--passes", "2"];
    ok(&[&["denoise"], ins.as_slice(), &["-o", s(&want), "-q"], &m].concat());
    let shared = t.join("shared");
    plan(
        &[ins.as_slice(), &["-o", s(&got)], &m].concat(),
        &shared,
        2000,
    );
    let d = drive(&shared, Some(4));
    assert!(d.shards >= 16, "{d:?}");
    for tile in 0..4 {
        let name = format!("tile{tile}.las");
        assert!(
            std::fs::read(got.join(&name)).unwrap() == std::fs::read(want.join(&name)).unwrap(),
            "{name} differs ({d:?})"
        );
    }
}

/// The scene cut into a 2 x 2 grid of tiles (records copied byte for byte).
fn four_tiles(t: &TempDir, scene: &Path) -> Vec<std::path::PathBuf> {
    let (src, recs) = records(scene);
    let f = src.header.format;
    let mut xs: Vec<i32> = recs.iter().map(|r| f.xyz(r)[0]).collect();
    let mut ys: Vec<i32> = recs.iter().map(|r| f.xyz(r)[1]).collect();
    let (x0, y0) = (xs.clone(), ys.clone());
    xs.sort();
    ys.sort();
    let (mx, my) = (xs[xs.len() / 2], ys[ys.len() / 2]);
    let tiles = t.join("tiles");
    std::fs::create_dir_all(&tiles).unwrap();
    let mut paths = Vec::new();
    for tile in 0..4 {
        let sel: Vec<Vec<u8>> = (0..recs.len())
            .filter(|&r| (x0[r] >= mx) as usize * 2 + (y0[r] >= my) as usize == tile)
            .map(|r| recs[r].clone())
            .collect();
        let p = tiles.join(format!("tile{tile}.las"));
        write_records(&p, &src, &sel);
        paths.push(p);
    }
    paths
}

/// Removed points per stage of a one-machine run's report (stages named as the report
/// names them, the first word only).
fn removed_by_stage(report: &Path) -> Vec<(String, u64)> {
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report).unwrap()).unwrap();
    r["passes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            let stage = p["stage"].as_str().unwrap();
            let first = stage.split_whitespace().next().unwrap_or("").to_string();
            (first, p["removed"].as_u64().unwrap())
        })
        .collect()
}

/// The shift method at its default (the adaptive rule: cluster pass, shift passes with
/// the density test and the tail test, plane rounds) in shards of about 2,000 points:
/// the bytes of `denoise` for one input (`--mode score`: the pass that removed each
/// point, and the last scores, also of the points that a one-machine plane round does
/// not recompute) and for four tiles (`--mode classify`). The one-machine
/// run removes points in every stage, so each phase's sharding is exercised.
#[test]
fn adaptive_default_sharded_equals_denoise() {
    let t = TempDir::new("shard-adaptive");
    let scene = synth(&t, "scene", 30_000, 3);
    let report = t.join("report.json");
    let want = t.join("want.las");
    ok(&[
        "denoise",
        s(&scene),
        "-o",
        s(&want),
        "--report",
        s(&report),
        "-q",
    ]);
    let stages = removed_by_stage(&report);
    for stage in ["clusters", "shift", "plane"] {
        let n: u64 = stages
            .iter()
            .filter(|(s, _)| s == stage)
            .map(|(_, n)| n)
            .sum();
        assert!(
            n > 0,
            "the one-machine run removes nothing in {stage}: {stages:?}"
        );
    }
    // At least two plane rounds, so that a round recomputes only some points.
    assert!(
        stages.iter().filter(|(s, _)| s == "plane").count() >= 2,
        "{stages:?}"
    );
    // Scores (the last score of every point, and the pass that removed it).
    let want = t.join("want-score.las");
    let got = t.join("got-score.las");
    ok(&[
        "denoise",
        s(&scene),
        "-o",
        s(&want),
        "--mode",
        "score",
        "-q",
    ]);
    let shared = t.join("shared-score");
    plan(
        &[s(&scene), "-o", s(&got), "--mode", "score"],
        &shared,
        2000,
    );
    let d = drive(&shared, None);
    assert!(d.shards >= 10, "{d:?}");
    assert!(d.with_halo >= d.shards, "every shard loads a halo: {d:?}");
    // Some loads are far from the whole cloud, so certification is exercised.
    assert!(d.min_loaded < 15_000.0, "{d:?}");
    assert_eq!(d.passes, stages.len(), "{d:?}");
    assert!(
        std::fs::read(&got).unwrap() == std::fs::read(&want).unwrap(),
        "sharded scores and passes differ from denoise ({d:?})"
    );
    // Four tiles, written one input at a time.
    let paths = four_tiles(&t, &scene);
    let ins: Vec<&str> = paths.iter().map(|p| s(p)).collect();
    let want = t.join("want-tiles");
    let got = t.join("got-tiles");
    std::fs::create_dir_all(&want).unwrap();
    std::fs::create_dir_all(&got).unwrap();
    ok(&[
        &["denoise"],
        ins.as_slice(),
        &["-o", s(&want), "--mode", "classify", "-q"],
    ]
    .concat());
    let shared = t.join("shared-tiles");
    plan(
        &[ins.as_slice(), &["-o", s(&got), "--mode", "classify"]].concat(),
        &shared,
        2000,
    );
    let d = drive(&shared, Some(4));
    for tile in 0..4 {
        let name = format!("tile{tile}.las");
        assert!(
            std::fs::read(got.join(&name)).unwrap() == std::fs::read(want.join(&name)).unwrap(),
            "{name} differs ({d:?})"
        );
    }
}

/// A report without what a sharded run does not gather from its steps (its costs:
/// time, memory, threads, chunks; see docs/sharded.md) and with the outputs' paths
/// replaced by their file names (the two runs write to different files).
fn report_without_costs(path: &Path) -> serde_json::Value {
    let mut r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let costs = [
        "threads",
        "chunk_target",
        "chunks",
        "grid_cells",
        "resolved",
        "stage_seconds",
        "seconds",
        "peak_rss_bytes",
        "scratch_peak_bytes",
        "heap_arrays_bytes",
    ];
    let o = r.as_object_mut().unwrap();
    for k in costs {
        assert!(o.remove(k).is_some(), "no {k} in {}", path.display());
    }
    let pass_costs = [
        "chunks",
        "loaded",
        "halo",
        "knn_queries",
        "regions",
        "region_loaded",
        "seconds",
    ];
    for p in o["passes"].as_array_mut().unwrap() {
        let p = p.as_object_mut().unwrap();
        for k in pass_costs {
            assert!(
                p.remove(k).is_some(),
                "no passes[].{k} in {}",
                path.display()
            );
        }
    }
    for out in o["outputs"].as_array_mut().unwrap() {
        let name = Path::new(out[0].as_str().unwrap()).file_name().unwrap();
        out[0] = name.to_str().unwrap().into();
    }
    r
}

/// `--report`, `--plot` and `--map` in sharded runs (shards of about 2,000 points): the
/// report equals `denoise`'s but for its costs, the plot and the map have the same
/// bytes, for SOR (two passes) and the adaptive default (cluster pass, shift passes,
/// plane rounds: histograms summed over the shards' own points), on one input and on
/// four tiles. (Regression: `--map` was once accepted by `plan`, exit 0, and no map
/// was drawn.)
#[test]
fn sharded_report_and_plot_equal_denoise() {
    let t = TempDir::new("shard-report");
    let scene = synth(&t, "scene", 30_000, 3);
    let tiles = four_tiles(&t, &scene);
    let one = [scene.clone()];
    let cases: [(&str, &[std::path::PathBuf], &[&str]); 3] = [
        ("sor", &one, &["--method", "sor", "--passes", "2"]),
        ("adaptive", &one, &[]),
        (
            "sor-tiles",
            &tiles,
            &["--method", "sor", "--passes", "2", "--mode", "classify"],
        ),
    ];
    for (name, ins, extra) in cases {
        let ins: Vec<&str> = ins.iter().map(|p| s(p)).collect();
        let mut reports = Vec::new();
        let mut plots = Vec::new();
        let mut maps = Vec::new();
        for who in ["want", "got"] {
            let dir = t.join(&format!("{name}-{who}"));
            std::fs::create_dir_all(&dir).unwrap();
            let out = if ins.len() == 1 {
                dir.join("out.las")
            } else {
                dir.clone()
            };
            let (r, p, m) = (
                dir.join("report.json"),
                dir.join("plot.svg"),
                dir.join("map.png"),
            );
            let args = [
                ins.as_slice(),
                &["-o", s(&out), "--report", s(&r), "--plot", s(&p)],
                &["--map", s(&m)],
                extra,
            ]
            .concat();
            if who == "want" {
                ok(&[&["denoise", "-q"], args.as_slice()].concat());
            } else {
                let shared = t.join(&format!("{name}-shared"));
                plan(&args, &shared, 2000);
                // A report names every output: written by one `write` of them all.
                let o = run(&["write", s(&shared), "--input", "0"]);
                assert_eq!(o.status.code(), Some(2));
                let d = drive(&shared, None);
                assert!(d.shards >= 10, "{name}: {d:?}");
            }
            reports.push(report_without_costs(&r));
            plots.push(std::fs::read(&p).unwrap());
            maps.push(std::fs::read(&m).unwrap());
        }
        let passes = reports[0]["passes"].as_array().unwrap().len();
        assert!(passes >= 2, "{name}: {passes} passes");
        assert!(
            reports[0] == reports[1],
            "{name}: sharded report differs:\n{}\n{}",
            serde_json::to_string_pretty(&reports[0]).unwrap(),
            serde_json::to_string_pretty(&reports[1]).unwrap()
        );
        assert!(plots[0] == plots[1], "{name}: sharded plot differs");
        assert!(maps[0] == maps[1], "{name}: sharded map differs");
    }
}

/// Refusals: what `denoise` refuses (exit 2, before reading), methods not sharded yet,
/// a foreign file, a file of another run, a changed input, a missing input; and a
/// step run twice writes the same bytes.
#[test]
fn sharded_runs_refuse_stale_foreign_and_changed_files() {
    let t = TempDir::new("shard-refuse");
    let scene = synth(&t, "scene", 6000, 7);
    let shared = t.join("shared");
    std::fs::create_dir_all(&shared).unwrap();
    let out = t.join("out.las");
    let code = |o: &Output| o.status.code();
    let err = |o: &Output| String::from_utf8_lossy(&o.stderr).to_string();
    // The output plan of denoise: a bad extension, exit 2, nothing written.
    let o = run(&[
        "plan",
        s(&scene),
        "-o",
        s(&t.join("out.xyz")),
        "--method",
        "sor",
        "--shared",
        s(&shared),
    ]);
    assert_eq!(code(&o), Some(2), "{}", err(&o));
    assert!(std::fs::read_dir(&shared).unwrap().next().is_none());
    // Not sharded: the smoothed coordinates.
    let o = run(&[
        "plan",
        s(&scene),
        "-o",
        s(&out),
        "--mode",
        "smooth",
        "--shared",
        s(&shared),
    ]);
    assert_eq!(code(&o), Some(2));
    assert!(
        err(&o).contains("--mode smooth is not supported"),
        "{}",
        err(&o)
    );
    assert!(std::fs::read_dir(&shared).unwrap().next().is_none());

    plan(
        &[s(&scene), "-o", s(&out), "--method", "sor"],
        &shared,
        1500,
    );
    // A step before its merge exits 3 and names the reduction (the alive count is
    // known from the plan: the first merge a step needs is the score moments').
    let o = run(&["shard", s(&shared), "--shard", "0", "--pass", "1"]);
    assert_eq!(code(&o), Some(3), "{}", err(&o));
    assert!(
        err(&o).contains("needs merge: pass 1 key sor-scores"),
        "{}",
        err(&o)
    );
    let d = drive(&shared, None);
    let first = std::fs::read(&out).unwrap();
    // A step run again (and the write) gives the same bytes.
    let res = shared.join("pass-1/shard-1.bin");
    let before = std::fs::read(&res).unwrap();
    ok(&["shard", s(&shared), "--shard", "1", "--pass", "1"]);
    assert_eq!(std::fs::read(&res).unwrap(), before);
    ok(&["merge", s(&shared), "--pass", "1", "--key", "end"]);
    ok(&["write", s(&shared)]);
    assert_eq!(std::fs::read(&out).unwrap(), first, "{d:?}");

    // An unknown file in the shared folder is named.
    let junk = shared.join("pass-1/notes.txt");
    std::fs::write(&junk, "x").unwrap();
    let o = run(&["shard", s(&shared), "--shard", "0", "--pass", "1"]);
    assert_ne!(code(&o), Some(0));
    assert!(
        err(&o).contains("notes.txt") && err(&o).contains("stale or foreign"),
        "{}",
        err(&o)
    );
    std::fs::remove_file(&junk).unwrap();

    // A file of another run (same names, another plan) is named, never mixed in.
    let other = t.join("other");
    plan(
        &[
            s(&scene),
            "-o",
            s(&t.join("o2.las")),
            "--method",
            "sor",
            "--k",
            "6",
        ],
        &other,
        1500,
    );
    drive(&other, None);
    std::fs::copy(
        other.join("pass-1/shard-0.bin"),
        shared.join("pass-1/shard-0.bin"),
    )
    .unwrap();
    let o = run(&["merge", s(&shared), "--pass", "1", "--key", "end"]);
    assert_ne!(code(&o), Some(0));
    assert!(
        err(&o).contains("shard-0.bin") && err(&o).contains("belongs to run"),
        "{}",
        err(&o)
    );
    // Planning another run into a used folder is refused.
    let o = run(&[
        "plan",
        s(&scene),
        "-o",
        s(&out),
        "--method",
        "sor",
        "--k",
        "7",
        "--shared",
        s(&shared),
    ]);
    assert_eq!(code(&o), Some(2));
    assert!(
        err(&o).contains("plan.json") && err(&o).contains("another run"),
        "{}",
        err(&o)
    );

    // A changed input, then a missing one (as on a worker without the file).
    let mut bytes = std::fs::read(&scene).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&scene, &bytes).unwrap();
    let o = run(&["shard", s(&other), "--shard", "0", "--pass", "1"]);
    assert_eq!(code(&o), Some(2));
    assert!(
        err(&o).contains(s(&scene)) && err(&o).contains("changed"),
        "{}",
        err(&o)
    );
    std::fs::remove_file(&scene).unwrap();
    let o = run(&["write", s(&other)]);
    assert_eq!(code(&o), Some(2));
    assert!(
        err(&o).contains(s(&scene)) && err(&o).contains("missing"),
        "{}",
        err(&o)
    );
}

/// Regression: `plan … -o out.las` with a relative `-o` from another folder, over the
/// same shared folder, was taken as the same run and retargeted its plan; and a plan
/// kept for a resume was another command's (its old outputs overwritten, the new one
/// never written). A plan is the run of one command at resolved paths: anything else
/// is refused with exit 2, naming what differs.
#[test]
fn plans_of_another_command_are_refused() {
    let t = TempDir::new("shard-other-command");
    let scene = synth(&t, "scene", 3000, 5);
    let other = synth(&t, "plane", 3000, 6);
    let shared = t.join("shared");
    std::fs::create_dir_all(&shared).unwrap();
    let (a, b) = (t.join("a"), t.join("b"));
    std::fs::create_dir_all(&a).unwrap();
    std::fs::create_dir_all(&b).unwrap();
    let args = |input: &Path| {
        vec![
            "plan".to_string(),
            s(input).to_string(),
            "-o".into(),
            "out.las".into(),
            "--method".into(),
            "sor".into(),
            "--shared".into(),
            s(&shared).to_string(),
            "--shard-points".into(),
            "1500".into(),
        ]
    };
    let in_dir = |d: &Path, extra: &[&str], input: &Path| {
        bin()
            .args(args(input))
            .args(extra)
            .current_dir(d)
            .output()
            .unwrap()
    };
    let err = |o: &Output| String::from_utf8_lossy(&o.stderr).to_string();
    let o = in_dir(&a, &[], &scene);
    assert_eq!(o.status.code(), Some(0), "{}", err(&o));
    let planned = std::fs::read(shared.join("plan.json")).unwrap();
    // The same words from folder b write b/out.las: another run.
    let o = in_dir(&b, &[], &scene);
    refused(&o, &["another run"]);
    let o = in_dir(&b, &["--resume"], &scene);
    refused(&o, &["another command", s(&b.join("out.las"))]);
    // Another input, and other options, are refused for a resume too.
    let o = in_dir(&a, &["--resume"], &other);
    refused(&o, &["another command", s(&other)]);
    let o = in_dir(&a, &["--resume", "--k", "7"], &scene);
    refused(&o, &["arguments"]);
    assert_eq!(std::fs::read(shared.join("plan.json")).unwrap(), planned);
    // The same command resumes its plan, unchanged.
    let o = in_dir(&a, &["--resume"], &scene);
    assert_eq!(o.status.code(), Some(0), "{}", err(&o));
    assert_eq!(std::fs::read(shared.join("plan.json")).unwrap(), planned);
    // Unless its input changed since.
    let mut bytes = std::fs::read(&scene).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&scene, &bytes).unwrap();
    let o = in_dir(&a, &["--resume"], &scene);
    refused(&o, &["changed"]);
    assert!(!a.join("out.las").exists() && !b.join("out.las").exists());
}

/// Regression: one flipped bit in a shard's partial file was merged silently (removed 0
/// instead of 240). Every binary file of a sharded run carries a checksum: a damaged one
/// is named (exit 2), never merged.
#[test]
fn damaged_shard_files_are_named() {
    let t = TempDir::new("shard-damaged");
    let scene = synth(&t, "scene", 4000, 8);
    let shared = t.join("shared");
    let out = t.join("out.las");
    std::fs::create_dir_all(&shared).unwrap();
    plan(
        &[s(&scene), "-o", s(&out), "--method", "sor"],
        &shared,
        1500,
    );
    drive(&shared, None);
    let flip = |p: &Path, at: usize| {
        let mut b = std::fs::read(p).unwrap();
        b[at] ^= 0x10;
        std::fs::write(p, b).unwrap();
    };
    // A partial of a reduction: its merge names it.
    let reduce = std::fs::read_dir(shared.join("pass-1"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.is_dir())
        .expect("a reduction folder");
    let key = reduce.file_name().unwrap().to_str().unwrap()["reduce-".len()..].to_string();
    let partial = reduce.join("shard-0.bin");
    flip(&partial, 40);
    let o = run(&["merge", s(&shared), "--pass", "1", "--key", &key]);
    refused(&o, &[s(&partial), "damaged"]);
    flip(&partial, 40);
    ok(&["merge", s(&shared), "--pass", "1", "--key", &key]);
    // A shard's results: the end of the pass names it.
    let result = shared.join("pass-1/shard-1.bin");
    let len = std::fs::metadata(&result).unwrap().len() as usize;
    flip(&result, len / 2);
    let o = run(&["merge", s(&shared), "--pass", "1", "--key", "end"]);
    refused(&o, &[s(&result), "damaged"]);
}

/// Regression: `plan` accepted a shared folder holding another run's pass files (its
/// plan removed), and the first step failed. Refused by `plan`, exit 2, naming a file,
/// before the inputs are read.
#[test]
fn plan_refuses_files_without_their_plan() {
    let t = TempDir::new("shard-orphans");
    let scene = synth(&t, "scene", 2000, 9);
    let shared = t.join("shared");
    plan(
        &[s(&scene), "-o", s(&t.join("a.las")), "--method", "sor"],
        &shared,
        1500,
    );
    drive(&shared, None);
    std::fs::remove_file(shared.join("plan.json")).unwrap();
    let o = run(&[
        "plan",
        s(&scene),
        "-o",
        s(&t.join("b.las")),
        "--method",
        "sor",
        "--k",
        "5",
        "--shared",
        s(&shared),
        "--shard-points",
        "1500",
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(
        e.contains(s(&shared)) && e.contains("stale or foreign") && e.contains("no plan.json"),
        "{e}"
    );
    assert!(!shared.join("plan.json").exists());
}

/// Plans `args` into `shared` cut into `n` shards (`plan --shards`).
/// `--method radius` sharded (refused before): two passes in shards of about 2,000
/// points, replayed and following, give the bytes of `denoise`; the plan's halo (the
/// radius) certifies every count at once, so no step reloads wider.
#[test]
fn radius_sharded_equals_denoise() {
    let t = TempDir::new("shard-radius");
    let scene = synth(&t, "scene", 30_000, 4);
    let m = ["--method", "radius", "--passes", "2", "--mode", "classify"];
    let want = t.join("want.las");
    ok(&[&["denoise", s(&scene), "-o", s(&want), "-q"], &m[..]].concat());
    let got = t.join("got.las");
    let shared = t.join("shared");
    plan(
        &[&[s(&scene), "-o", s(&got)], &m[..]].concat(),
        &shared,
        2000,
    );
    let d = drive(&shared, None);
    assert!(d.shards >= 10 && d.with_halo >= d.shards, "{d:?}");
    assert_eq!(d.widened, 0, "the radius is the halo: {d:?}");
    assert_eq!(d.passes, 2, "{d:?}");
    assert!(
        std::fs::read(&got).unwrap() == std::fs::read(&want).unwrap(),
        "radius: sharded output differs from denoise ({d:?})"
    );
    let (got2, shared2) = (t.join("got2.las"), t.join("shared2"));
    plan_into(
        &[&[s(&scene), "-o", s(&got2)], &m[..]].concat(),
        &shared2,
        3,
    );
    for o in follow_all(&shared2, &[0, 1, 2]) {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert_eq!(field(&o, "attempts"), 2.0, "one attempt a pass");
    }
    ok(&["write", s(&shared2)]);
    assert!(std::fs::read(&got2).unwrap() == std::fs::read(&want).unwrap());
}

/// Small SOR shards whose planned box is many times their core hand the engine their
/// near box and a ball about each core point whose k nearest reach beyond it (src/shard/
/// balls.rs): two passes with scores give the bytes of `denoise`, and the engine gets
/// far fewer points than the step holds.
#[test]
fn sor_balls_equal_denoise() {
    let t = TempDir::new("shard-balls");
    let scene = synth(&t, "scene", 30_000, 8);
    let m = ["--method", "sor", "--passes", "2", "--mode", "score"];
    let (want, got, shared) = (t.join("want.las"), t.join("got.las"), t.join("shared"));
    ok(&[&["denoise", s(&scene), "-o", s(&want), "-q"], &m[..]].concat());
    plan_into(&[&[s(&scene), "-o", s(&got)], &m[..]].concat(), &shared, 40);
    let (mut balls, mut loaded, mut held) = (0.0, 0.0, 0.0);
    for o in follow_all(&shared, &(0..40).collect::<Vec<_>>()) {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        balls += field(&o, "balls");
        loaded += field(&o, "loaded");
        held += field(&o, "held");
    }
    assert!(balls > 0.0, "no balls: the test does not test them");
    assert!(loaded * 2.0 < held, "loaded {loaded}, held {held}");
    ok(&["write", s(&shared)]);
    assert!(
        std::fs::read(&got).unwrap() == std::fs::read(&want).unwrap(),
        "SOR with balls differs from denoise"
    );
}

/// The truth line a run prints on standard error.
fn truth_line(o: &Output) -> String {
    let err = String::from_utf8_lossy(&o.stderr);
    let line = err.lines().find(|l| l.starts_with("truth: "));
    line.unwrap_or_else(|| panic!("no truth line in {err}"))
        .to_string()
}

/// `--truth-class` sharded (refused before): the report's truth scores (overall and
/// after each pass) and the printed truth line equal `denoise`'s; as they cover every
/// output, `write --input` is refused for such a run.
#[test]
fn truth_class_sharded_equals_denoise() {
    let t = TempDir::new("shard-truth");
    let scene = synth(&t, "scene", 30_000, 6);
    let m = ["--method", "sor", "--passes", "2", "--truth-class", "7"];
    let (want, got) = (t.join("want"), t.join("got"));
    let mut reports = Vec::new();
    let mut lines = Vec::new();
    for dir in [&want, &got] {
        std::fs::create_dir_all(dir).unwrap();
        let (out, rep) = (dir.join("out.las"), dir.join("report.json"));
        let args = [&[s(&scene), "-o", s(&out), "--report", s(&rep)], &m[..]].concat();
        if dir == &want {
            lines.push(truth_line(&ok(&[&["denoise"], args.as_slice()].concat())));
        } else {
            // Planned without -q: `write` prints the truth line as denoise does.
            let shared = t.join("shared");
            std::fs::create_dir_all(&shared).unwrap();
            let pl = [&["plan"], args.as_slice(), &["--shared", s(&shared)]].concat();
            ok(&[pl.as_slice(), &["--shard-points", "2000"]].concat());
            drive(&shared, None);
            // Once more for the line (drive's output is not kept): the same bytes.
            lines.push(truth_line(&ok(&["write", s(&shared)])));
        }
        reports.push(report_without_costs(&rep));
    }
    assert_eq!(lines[0], lines[1]);
    assert!(!lines[0].starts_with("truth: 0 labelled"), "{}", lines[0]);
    assert!(reports[0]["truth"]["after_pass"].as_array().unwrap().len() == 2);
    assert_eq!(reports[0], reports[1], "sharded report differs");
    // Without a report, the truth scores still cover every output.
    let shared = t.join("shared-noreport");
    plan(
        &[&[s(&scene), "-o", s(&t.join("o3.las"))], &m[..]].concat(),
        &shared,
        4000,
    );
    let o = run(&["write", s(&shared), "--input", "0"]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A `.vpc` input with `-o DIR` sharded (refused before): every tile's output and the
/// `.vpc` written over the outputs have the bytes of `denoise`'s.
#[test]
fn vpc_into_a_folder_sharded_equals_denoise() {
    let t = TempDir::new("shard-vpc");
    let scene = synth(&t, "scene", 30_000, 5);
    let tiles = four_tiles(&t, &scene);
    let hrefs: Vec<String> = (0..4).map(|i| format!("./tile{i}.las")).collect();
    let counts: Vec<u64> = tiles.iter().map(|p| records(p).1.len() as u64).collect();
    let vpc = t.join("tiles/all.vpc");
    write_vpc(&vpc, &hrefs, &counts);
    let m = ["--method", "sor", "--mode", "classify"];
    let (want, got) = (t.join("want"), t.join("got"));
    std::fs::create_dir_all(&want).unwrap();
    std::fs::create_dir_all(&got).unwrap();
    ok(&[&["denoise", s(&vpc), "-o", s(&want), "-q"], &m[..]].concat());
    let shared = t.join("shared");
    plan(&[&[s(&vpc), "-o", s(&got)], &m[..]].concat(), &shared, 2000);
    let d = drive(&shared, None);
    assert!(d.shards >= 10, "{d:?}");
    let names = [
        "all.vpc",
        "tile0.las",
        "tile1.las",
        "tile2.las",
        "tile3.las",
    ];
    for name in names {
        assert!(
            std::fs::read(got.join(name)).unwrap() == std::fs::read(want.join(name)).unwrap(),
            "{name} differs ({d:?})"
        );
    }
    let o = run(&["write", s(&shared), "--input", "1"]);
    assert_eq!(o.status.code(), Some(2), "the .vpc covers every output");
}

fn plan_into(args: &[&str], shared: &Path, n: usize) -> Output {
    std::fs::create_dir_all(shared).unwrap();
    let n = n.to_string();
    ok(&[
        &["plan"],
        args,
        &["--shared", s(shared), "--shards", &n, "-q"],
    ]
    .concat())
}

/// The merges a run made: every pass's `end.json` and merged reductions, but the alive
/// counts (the end of the pass before writes those).
fn merged_files(shared: &Path) -> usize {
    let mut n = 0;
    for pass in std::fs::read_dir(shared).unwrap() {
        let pass = pass.unwrap().path();
        if !pass.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&pass).unwrap() {
            let name = f.unwrap().file_name().to_string_lossy().into_owned();
            let reduction = name.starts_with("reduce-") && name.ends_with(".bin");
            n += usize::from(name == "end.json" || (reduction && name != "reduce-alive.bin"));
        }
    }
    n
}

/// Runs `shard --follow` for each of `shards` (a shard may be listed twice: two copies
/// of one step, as a retried task beside the step of a lost worker) at once; returns
/// each step's output.
fn follow_all(shared: &Path, shards: &[usize]) -> Vec<Output> {
    let kids: Vec<_> = shards
        .iter()
        .map(|i| {
            bin()
                .args(["shard", s(shared), "--shard", &i.to_string()])
                .args(["--pass", "1", "--follow", "--wait-timeout", "300"])
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .expect("run pointsieve")
        })
        .collect();
    kids.into_iter()
        .map(|k| k.wait_with_output().unwrap())
        .collect()
}

/// `shard --follow`: every shard's step at once, each through every pass without a
/// replay (the last shard to arrive merges), gives the bytes of `denoise` for SOR (two
/// passes, scores), the paper's rule and the adaptive default; with a second copy of one
/// step running beside it (same bytes, whichever copy merges). Each merge is made by one
/// step only.
#[test]
fn following_steps_equal_denoise() {
    let t = TempDir::new("shard-follow");
    let scene = synth(&t, "scene", 30_000, 3);
    let sor = ["--method", "sor", "--passes", "2", "--mode", "score"];
    let paper = ["--threshold", "paper", "--passes", "2"];
    for (name, extra, shards) in [
        ("sor", &sor[..], vec![0, 1, 2, 3, 1]),
        ("paper", &paper[..], vec![0, 1, 2]),
        ("default", &["--mode", "score"][..], vec![0, 1, 2]),
    ] {
        let want = t.join(&format!("want-{name}.las"));
        let got = t.join(&format!("got-{name}.las"));
        let shared = t.join(&format!("shared-{name}"));
        ok(&[&["denoise", s(&scene), "-o", s(&want), "-q"], extra].concat());
        let n = *shards.iter().max().unwrap() + 1;
        plan_into(&[&[s(&scene), "-o", s(&got)], extra].concat(), &shared, n);
        let outs = follow_all(&shared, &shards);
        let (mut passes, mut merges, mut kept) = (0.0, 0.0, 0.0);
        for (i, o) in shards.iter().zip(&outs) {
            assert!(
                o.status.success(),
                "{name}: shard {i}: {}",
                String::from_utf8_lossy(&o.stderr)
            );
            assert!(field(o, "loaded") > field(o, "core"), "{name}: no halo");
            passes = field(o, "passes");
            merges += field(o, "merges");
            kept += field(o, "kept");
        }
        assert!(passes >= 2.0, "{name}: one pass only");
        // The passes after the first ran on the engine of the pass before (SOR's
        // 7.5k-point shards hold under 8 times their core: no balls, so kept too).
        assert!(kept >= 1.0, "{name}: no pass ran on a kept engine");
        // Each reduction and each pass's end merged by one step only (the lock file).
        let made = merged_files(&shared);
        assert_eq!(merges, made as f64, "{name}: merges made twice or lost");
        ok(&["write", s(&shared)]);
        assert!(
            std::fs::read(&got).unwrap() == std::fs::read(&want).unwrap(),
            "{name}: following steps differ from denoise"
        );
    }
}

/// A following step whose other shards never run gives up after `--wait-timeout` with
/// exit 1 and says why, instead of waiting for ever; `--shards 0` and `--wait-timeout`
/// without `--follow` are refused (exit 2).
#[test]
fn following_step_alone_times_out() {
    let t = TempDir::new("shard-follow-alone");
    let scene = synth(&t, "scene", 3000, 2);
    let shared = t.join("shared");
    let out = t.join("o.las");
    let args = [s(&scene), "-o", s(&out), "--method", "sor"];
    plan_into(&args, &shared, 2);
    let o = run(&[
        "shard",
        s(&shared),
        "--shard",
        "0",
        "--pass",
        "1",
        "--follow",
        "--wait-timeout",
        "1",
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("a shard of the run is not running"), "{e}");
    let o = run(&[
        "shard",
        s(&shared),
        "--shard",
        "0",
        "--pass",
        "1",
        "--wait-timeout",
        "1",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let empty = t.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let o = run(&[
        &["plan"],
        &args[..],
        &["--shared", s(&empty), "--shards", "0"],
    ]
    .concat());
    refused(&o, &["--shards 0"]);
}

/// Regression: `plan` with an argument that is not UTF-8 (a file name of Latin-1 bytes)
/// panicked (exit 101) while recording its arguments. The plan records them as text:
/// refused with exit 2 and a message, before anything is written.
#[cfg(unix)]
#[test]
fn plan_refuses_arguments_that_are_not_text() {
    use std::os::unix::ffi::OsStrExt;
    let t = TempDir::new("shard-latin1");
    let shared = t.join("shared");
    std::fs::create_dir_all(&shared).unwrap();
    let input = t.0.join(std::ffi::OsStr::from_bytes(b"sc\xe8ne.las"));
    let o = bin()
        .arg("plan")
        .arg(&input)
        .args([
            "-o",
            s(&t.join("o.las")),
            "--method",
            "sor",
            "--shared",
            s(&shared),
        ])
        .output()
        .expect("run pointsieve");
    refused(&o, &["records its arguments as text"]);
    assert!(std::fs::read_dir(&shared).unwrap().next().is_none());
    assert!(!t.join("o.las").exists());
}

/// laspy's test files (tests/data/peers: LAS 1.1–1.4, point formats 0–7, EVLRs, extra
/// bytes, COPC, a file of 4 points) give the same bytes sharded as with `denoise`: SOR in
/// score mode and the adaptive default (on files up to 5,000 points: the larger
/// plane.laz runs SOR only, the default's many rounds there would cost a minute), each
/// file cut into about four shards.
#[test]
fn peer_test_files_sharded_equal_denoise() {
    let t = TempDir::new("shard-peers");
    let dir = data("peers");
    let mut names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    assert!(names.len() >= 12, "peers/: {names:?}");
    for name in &names {
        let input = dir.join(name);
        let n = records(&input).1.len();
        let shard_points = (n / 4).max(250);
        for (how, extra) in [
            ("sor", &["--method", "sor", "--mode", "score"][..]),
            ("default", &[][..]),
        ] {
            if how == "default" && n > 5000 {
                continue;
            }
            let want = t.join(&format!("want-{how}-{name}.las"));
            let got = t.join(&format!("got-{how}-{name}.las"));
            let shared = t.join(&format!("shared-{how}-{name}"));
            ok(&[&["denoise", s(&input), "-o", s(&want), "-q"], extra].concat());
            plan(
                &[&[s(&input), "-o", s(&got)], extra].concat(),
                &shared,
                shard_points,
            );
            drive(&shared, None);
            assert!(
                std::fs::read(&want).unwrap() == std::fs::read(&got).unwrap(),
                "{name} ({how}): sharded bytes differ from denoise's"
            );
        }
    }
}
