//! The scanner's view in runs (`--scanner`, E57 poses; `docs/method.md` §6): a simulated
//! terrestrial scan (`benches/scan_sim.rs`) written as LAS with one station and as E57
//! with two loses its mixed pixels at the bounds BENCHMARKS.md §9 measured, a clean scan
//! (one-ray footprint) loses at most 1 %, without a station nothing changes, and a
//! malformed `--scanner` is refused before any work.

#[allow(dead_code)]
#[path = "../benches/scan_sim.rs"]
mod scan_sim;

mod common;
use common::*;
use e57::{E57Writer, Quaternion, Record as Field, RecordValue, Transform, Translation};
use scan_sim::{Rng, Sim, Truth, scan, scene};
use std::path::Path;

/// Class 18 marks a true mixed pixel, 17 a blend (left out of the scores), 2 the rest.
fn class_of(t: Truth) -> u8 {
    match t {
        Truth::Mixed => 18,
        Truth::Blend => 17,
        Truth::Surface => 2,
    }
}

/// A detector that removes next to nothing (SOR beyond 1000 standard deviations; a
/// scan has no such point), so that a run's removals are the mixed-pixel test's.
const NOTHING_ELSE: [&str; 6] = ["--method", "sor", "--k", "4", "--sigma", "1000"];

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// (true positives, false positives, mixed pixels, points) of a classify run's output
/// whose input carried the truth classes: removed points are class 7.
fn score(input: &Path, output: &Path) -> (usize, usize, usize, usize) {
    let (_, a) = records(input);
    let (_, b) = records(output);
    assert_eq!(a.len(), b.len());
    let (mut tp, mut fp, mut mixed) = (0, 0, 0);
    for (ra, rb) in a.iter().zip(&b) {
        let removed = rb[15] == 7;
        mixed += (ra[15] == 18) as usize;
        tp += (removed && ra[15] == 18) as usize;
        fp += (removed && ra[15] == 2) as usize;
    }
    (tp, fp, mixed, a.len())
}

fn sim() -> Sim {
    Sim {
        az: (0.0, 2.0),
        ..Sim::default()
    }
}

#[test]
fn mixed_pixels_of_a_las_scan_are_removed_from_its_station() {
    let t = TempDir::new("scanner-las");
    let mut rng = Rng::new(7);
    let st = [3.0, -2.0, 1.5];
    let sc = scene(&mut rng, 60, &[st]);
    let (pts, truth, _) = scan(&sc, st, &sim(), &mut rng);
    let cls: Vec<u8> = truth.iter().map(|&t| class_of(t)).collect();
    let (inp, out) = (t.join("scan.las"), t.join("out.las"));
    write_las(&inp, &pts, Some(&cls), None);
    let at = format!("{},{},{}", st[0], st[1], st[2]);
    let args = [
        "denoise",
        s(&inp),
        "-o",
        s(&out),
        "--mode",
        "classify",
        "-q",
    ];
    ok(&[&args[..], &NOTHING_ELSE, &["--scanner", &at]].concat());
    let (tp, fp, mixed, n) = score(&inp, &out);
    let (rec, prec) = (
        tp as f64 / mixed as f64,
        tp as f64 / (tp + fp).max(1) as f64,
    );
    assert!(mixed > 100, "{mixed} mixed pixels of {n}");
    assert!(
        rec >= 0.4 && prec >= 0.6,
        "recall {rec:.3}, precision {prec:.3}"
    );
    // Without a station (or with --scanner off) nothing is removed: the same bytes.
    let (none, off) = (t.join("none.las"), t.join("off.las"));
    let args = ["denoise", s(&inp), "--mode", "classify", "-q"];
    ok(&[&args[..], &NOTHING_ELSE, &["-o", s(&none)]].concat());
    ok(&[
        &args[..],
        &NOTHING_ELSE,
        &["-o", s(&off), "--scanner", "off"],
    ]
    .concat());
    let (a, b) = (std::fs::read(&none).unwrap(), std::fs::read(&off).unwrap());
    assert!(a == b, "--scanner off and no --scanner differ");
    assert_eq!(score(&inp, &none).0 + score(&inp, &none).1, 0);
    // A clean scan of the same scene (one-ray footprint) loses at most 1 %.
    let (pts, _, _) = scan(&sc, st, &Sim { sub: 1, ..sim() }, &mut rng);
    let (cin, cout) = (t.join("clean.las"), t.join("clean-out.las"));
    write_las(&cin, &pts, Some(&vec![2; pts.len()]), None);
    let args = [
        "denoise",
        s(&cin),
        "-o",
        s(&cout),
        "--mode",
        "classify",
        "-q",
    ];
    ok(&[&args[..], &NOTHING_ELSE, &["--scanner", &at]].concat());
    let (_, fp, _, n) = score(&cin, &cout);
    assert!(fp * 100 <= n, "clean scan: {fp} of {n} removed");
}

/// Writes the scans as one E57 file, each in its station's frame with the station as
/// its pose's translation.
fn write_e57(path: &Path, scans: &[([f64; 3], Vec<[f64; 3]>)]) {
    let mut w = E57Writer::from_file(path, "sim").unwrap();
    for (i, (st, pts)) in scans.iter().enumerate() {
        let proto = vec![
            Field::CARTESIAN_X_F64,
            Field::CARTESIAN_Y_F64,
            Field::CARTESIAN_Z_F64,
        ];
        let mut pc = w.add_pointcloud(&format!("g{i}"), proto).unwrap();
        pc.set_transform(Some(Transform {
            rotation: Quaternion {
                w: 1.0,
                x: 0.0,
                y: 0.0,
                z: 0.0,
            },
            translation: Translation {
                x: st[0],
                y: st[1],
                z: st[2],
            },
        }));
        for p in pts {
            pc.add_point((0..3).map(|a| RecordValue::Double(p[a] - st[a])).collect())
                .unwrap();
        }
        pc.finalize().unwrap();
    }
    w.finalize().unwrap();
}

#[test]
fn mixed_pixels_of_an_e57_with_two_stations_are_removed_from_their_poses() {
    let t = TempDir::new("scanner-e57");
    let mut rng = Rng::new(8);
    let st = [[0.0, 0.0, 1.5], [14.0, 9.0, 1.5]];
    let sc = scene(&mut rng, 60, &st);
    let sim = Sim {
        az: (0.5, 2.0),
        ..Sim::default()
    };
    let (mut scans, mut cls) = (Vec::new(), Vec::new());
    for &s in &st {
        let (pts, truth, _) = scan(&sc, s, &sim, &mut rng);
        cls.extend(truth.iter().map(|&t| class_of(t)));
        scans.push((s, pts));
    }
    let (e57, out) = (t.join("scans.e57"), t.join("out.las"));
    write_e57(&e57, &scans);
    // The truth, as a LAS of the same points in the same order, for `score`.
    let truth = t.join("truth.las");
    let all: Vec<[f64; 3]> = scans.iter().flat_map(|s| s.1.iter().copied()).collect();
    write_las(&truth, &all, Some(&cls), None);
    let args = [
        "denoise",
        s(&e57),
        "-o",
        s(&out),
        "--mode",
        "classify",
        "-q",
    ];
    // Under SOR the poses join only when asked for: without `--scanner poses` SOR at
    // σ 1000 removes nothing.
    ok(&[&args[..], &NOTHING_ELSE].concat());
    let (tp0, fp0, _, _) = score(&truth, &out);
    assert_eq!(tp0 + fp0, 0, "the poses joined --method sor unasked");
    ok(&[&args[..], &NOTHING_ELSE, &["--scanner", "poses"]].concat());
    let (tp, fp, mixed, _) = score(&truth, &out);
    let (rec, prec) = (
        tp as f64 / mixed as f64,
        tp as f64 / (tp + fp).max(1) as f64,
    );
    assert!(mixed > 100, "{mixed} mixed pixels");
    assert!(
        rec >= 0.4 && prec >= 0.6,
        "recall {rec:.3}, precision {prec:.3}"
    );
    // Judged from one wrong station (the first pose for both scans' points, as a LAS
    // with --scanner) the second scan's mixed pixels are not found as well.
    let (wrong, wout) = (t.join("wrong.las"), t.join("wrong-out.las"));
    write_las(&wrong, &all, Some(&cls), None);
    let args = [
        "denoise",
        s(&wrong),
        "-o",
        s(&wout),
        "--mode",
        "classify",
        "-q",
    ];
    ok(&[&args[..], &NOTHING_ELSE, &["--scanner", "0,0,1.5"]].concat());
    let (wtp, _, _, _) = score(&truth, &wout);
    assert!(wtp < tp, "one station: {wtp}, their poses: {tp}");
}

#[test]
fn a_malformed_scanner_is_refused_before_any_work() {
    let t = TempDir::new("scanner-bad");
    let inp = t.join("in.las");
    write_las(&inp, &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], None, None);
    for bad in ["1,2", "1,2,x", "1,2,3,4", "nan,0,0", ""] {
        let out = t.join("out.las");
        let o = run(&["denoise", s(&inp), "-o", s(&out), "--scanner", bad]);
        assert!(!o.status.success(), "{bad:?} accepted");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("not a scanner position"), "{bad:?}: {err}");
        assert!(!out.exists(), "{bad:?}: an output was written");
    }
}

/// A sharded run refuses what the test would join (a cone crosses every shard, and a
/// shard without it would not equal `denoise`), naming the way out.
#[test]
fn sharded_runs_refuse_the_scanner_view() {
    let t = TempDir::new("scanner-shard");
    let inp = synth(&t, "plane", 3000, 2);
    let shared = t.join("shared");
    std::fs::create_dir_all(&shared).unwrap();
    let out = t.join("o.las");
    let plan = |extra: &[&str]| {
        let args = ["plan", s(&inp), "-o", s(&out), "--shared", s(&shared)];
        run(&[&args[..], extra].concat())
    };
    refused(
        &plan(&["--scanner", "1,2,3"]),
        &["mixed-pixel test", "--scanner off"],
    );
    assert!(std::fs::read_dir(&shared).unwrap().next().is_none());
    // Without a station the plan is made.
    assert!(plan(&[]).status.success());
}

/// The map and the title count the mixed pixels as their own entry (they were drawn
/// and counted as pass 1's, the cluster test's): regression test.
#[test]
fn the_map_shows_the_mixed_pixels_apart() {
    let t = TempDir::new("scanner-map");
    let mut rng = Rng::new(11);
    let st = [1.0, 2.0, 1.5];
    let sc = scene(&mut rng, 60, &[st]);
    let (pts, _, _) = scan(&sc, st, &sim(), &mut rng);
    let (inp, out, map, rep) = (
        t.join("scan.las"),
        t.join("out.las"),
        t.join("m.svg"),
        t.join("r.json"),
    );
    write_las(&inp, &pts, None, None);
    let at = format!("{},{},{}", st[0], st[1], st[2]);
    ok(&[
        "denoise",
        s(&inp),
        "-o",
        s(&out),
        "--scanner",
        &at,
        "--map",
        s(&map),
        "--report",
        s(&rep),
        "-q",
    ]);
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&rep).unwrap()).unwrap();
    let mixed = r["mixed_pixels"]["removed"].as_u64().unwrap();
    let removed = r["removed"].as_u64().unwrap();
    assert!(mixed > 100, "{mixed} mixed pixels");
    let grouped = |n: u64| {
        let s = n.to_string();
        let mut out = String::new();
        for (i, ch) in s.chars().enumerate() {
            if i > 0 && (s.len() - i).is_multiple_of(3) {
                out.push(',');
            }
            out.push(ch);
        }
        out
    };
    let svg = std::fs::read_to_string(&map).unwrap();
    let entry = format!("mixed pixels (scanner): {}", grouped(mixed));
    assert!(svg.contains(&entry), "the legend lacks {entry:?}");
    let title = format!("{} removed", grouped(removed));
    assert!(svg.contains(&title), "the title lacks {title:?}");
    // Pass 1's entry counts the pass's own removals only.
    let pass1 = r["passes"][0]["removed"].as_u64().unwrap();
    if pass1 > 0 {
        let stage = r["passes"][0]["stage"].as_str().unwrap();
        let stage = stage.split(' ').next().unwrap();
        let own = format!("pass 1 {stage}: {}", grouped(pass1));
        assert!(svg.contains(&own), "the legend lacks {own:?}");
    }
}
