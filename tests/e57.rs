//! E57 input: files written by pye57 (libE57Format, an independent writer; through
//! tests/e57_oracle.py) give the removals of the same world coordinates in a LAS; the
//! scans and poses in `info` and the report; broken files refused before any work.

mod common;
use common::*;
use e57::{E57Writer, Quaternion, Record as Field, RecordValue, Transform, Translation};
use serde_json::Value;
use std::path::{Path, PathBuf};

fn python() -> Option<String> {
    common::python("pye57 and laspy")
}

fn oracle(python: &str, args: &[&str]) -> String {
    String::from_utf8(run_script(python, "e57_oracle.py", args)).unwrap()
}

#[test]
fn pye57_scans_are_removed_as_the_same_world_coordinates_in_a_las() {
    let Some(py) = python() else { return };
    let t = TempDir::new("e57-oracle");
    oracle(&py, &["make", s(&t.0)]);
    let (e57, world) = (t.join("scans.e57"), t.join("world.las"));
    let (a, b, rep) = (t.join("a.las"), t.join("b.las"), t.join("a.json"));
    let classify = ["--mode", "classify", "-q"];
    ok(&[
        &[
            "denoise",
            s(&e57),
            "-o",
            s(&a),
            "--report",
            s(&rep),
            "--scanner",
            "off",
        ][..],
        &classify,
    ]
    .concat());
    ok(&[&["denoise", s(&world), "-o", s(&b)][..], &classify].concat());
    let c: Value = serde_json::from_str(&oracle(&py, &["compare", s(&a), s(&b)])).unwrap();
    assert_eq!(c["same_xyz"], true, "{c}");
    assert_eq!(c["same_class"], true, "{c}");
    assert!(
        c["a_removed"].as_u64().unwrap() > 10,
        "the outliers are found: {c}"
    );
    assert_eq!(c["a_sources"], serde_json::json!([0, 1]), "scan index: {c}");
    // The report carries each scan's pose and its invalid records.
    let truth: Value =
        serde_json::from_str(&std::fs::read_to_string(t.join("truth.json")).unwrap()).unwrap();
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&rep).unwrap()).unwrap();
    let scans = &r["inputs"][0]["scans"];
    for i in 0..2 {
        let (got, want) = (&scans[i], &truth["scans"][i]);
        assert_eq!(got["name"], format!("station {i}"));
        assert_eq!(got["points"], want["valid"], "{got}");
        assert_eq!(got["invalid"], want["invalid"], "{got}");
        assert_eq!(got["rotation"], want["rotation"], "{got}");
        assert_eq!(got["translation"], want["translation"], "{got}");
    }
    // PLY out: the kept points.
    let ply = t.join("a.ply");
    ok(&["denoise", s(&e57), "-o", s(&ply), "-q", "--scanner", "off"]);
    let kept = c["a"].as_u64().unwrap() - c["a_removed"].as_u64().unwrap();
    let head = std::fs::read(&ply).unwrap();
    let head = String::from_utf8_lossy(&head[..400]);
    assert!(head.contains(&format!("element vertex {kept}\n")), "{head}");
    assert!(head.contains("property ushort scan_index"), "{head}");
}

#[test]
fn e57_output_is_read_back_by_pye57_with_the_kept_points_and_poses() {
    let Some(py) = python() else { return };
    let t = TempDir::new("e57-out");
    oracle(&py, &["make", s(&t.0)]);
    let e57 = t.join("scans.e57");
    let (kept, out, flagged) = (t.join("kept.las"), t.join("out.e57"), t.join("flag.e57"));
    ok(&["denoise", s(&e57), "-o", s(&kept), "-q"]);
    ok(&["denoise", s(&e57), "-o", s(&out), "-q"]);
    ok(&[
        "denoise",
        s(&e57),
        "-o",
        s(&flagged),
        "-q",
        "--mode",
        "classify",
    ]);
    let kept_n = pointsieve::io::las::LasInput::open(&kept)
        .unwrap()
        .header
        .count;
    for (f, records) in [(&out, None), (&flagged, Some(4040))] {
        let c: Value = serde_json::from_str(&oracle(&py, &["same", s(f), s(&kept)])).unwrap();
        assert_eq!(c["e57_valid"], kept_n, "{}: {c}", f.display());
        // kept.las rounds to its scale of 1e-7.
        assert!(
            c["max_diff"].as_f64().unwrap() < 1e-6,
            "{}: {c}",
            f.display()
        );
        let r: Value = serde_json::from_str(&oracle(&py, &["read", s(f)])).unwrap();
        let truth: Value =
            serde_json::from_str(&std::fs::read_to_string(t.join("truth.json")).unwrap()).unwrap();
        for i in 0..2 {
            let (got, want) = (&r["scans"][i], &truth["scans"][i]);
            assert_eq!(got["name"], format!("station {i}"));
            assert_eq!(got["rotation"], want["rotation"]);
            assert_eq!(got["translation"], want["translation"]);
            if let Some(n) = records {
                assert_eq!(got["records"], n, "classify keeps every record");
            }
        }
    }
}

/// A one-scan cartesian E57 of `n` points on a grid, turned 180 degrees about z and moved.
fn write_e57(path: &Path, n: usize) {
    let mut w = E57Writer::from_file(path, "file").unwrap();
    let proto = vec![
        Field::CARTESIAN_X_F64,
        Field::CARTESIAN_Y_F64,
        Field::CARTESIAN_Z_F64,
        Field::CARTESIAN_INVALID_STATE,
    ];
    let mut pc = w.add_pointcloud("g", proto).unwrap();
    pc.set_name(Some("only".into()));
    pc.set_transform(Some(Transform {
        rotation: Quaternion {
            w: 0.0,
            x: 0.0,
            y: 0.0,
            z: 1.0,
        },
        translation: Translation {
            x: 5.0,
            y: 6.0,
            z: 7.0,
        },
    }));
    for i in 0..n {
        let v = [
            (i % 40) as f64 * 0.1,
            (i / 40) as f64 * 0.1,
            (i % 7) as f64 * 0.01,
        ];
        pc.add_point(vec![
            RecordValue::Double(v[0]),
            RecordValue::Double(v[1]),
            RecordValue::Double(v[2]),
            RecordValue::Integer(if i % 100 == 0 { 2 } else { 0 }),
        ])
        .unwrap();
    }
    pc.finalize().unwrap();
    w.finalize().unwrap();
}

#[test]
fn info_lists_the_scans_with_their_poses() {
    let t = TempDir::new("e57-info");
    let p = t.join("one.e57");
    write_e57(&p, 2000);
    let o = ok(&["info", s(&p)]);
    let out = String::from_utf8_lossy(&o.stdout);
    for want in [
        "E57, 1 scan(s)",
        "points: 1980 (valid, every scan)",
        "scan 0: \"only\": 1980 points of 2000 records (20 invalid), cartesian",
        "rotation (w, x, y, z) [0, 0, 0, 1], translation [5, 6, 7]",
        "fields: cartesianX, cartesianY, cartesianZ, cartesianInvalidState",
        "CRS: none",
    ] {
        assert!(out.contains(want), "{want:?} not in\n{out}");
    }
}

#[test]
fn a_truncated_or_foreign_e57_is_refused_before_any_work() {
    let t = TempDir::new("e57-broken");
    let good = t.join("good.e57");
    write_e57(&good, 3000);
    let bytes = std::fs::read(&good).unwrap();
    let cut = t.join("cut.e57");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    // The magic and nothing else.
    let stub = t.join("stub.e57");
    std::fs::write(&stub, b"ASTM-E57").unwrap();
    let out: PathBuf = t.join("out");
    std::fs::create_dir(&out).unwrap();
    for bad in [&cut, &stub] {
        let o = run(&[
            "denoise",
            s(&good),
            s(bad),
            "-o",
            s(&out),
            "--format",
            "las",
            "-q",
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(
            err.contains(s(bad)) && err.contains("not a readable E57 file"),
            "{err}"
        );
        assert_eq!(
            std::fs::read_dir(&out).unwrap().count(),
            0,
            "nothing written"
        );
    }
    // The good file alone runs.
    ok(&["denoise", s(&good), "-o", s(&out), "--format", "las", "-q"]);
    assert!(out.join("good.las").exists());
}
