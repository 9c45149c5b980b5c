//! E57 reader tests on files written by the `e57` crate's writer: spherical records,
//! invalid states, poses, several blocks, and broken files refused on opening.

use super::{BLOCK_POINTS, E57Input, RECORD_LEN, Record};
use e57::{
    E57Writer, IndexBounds, Quaternion, Record as Field, RecordValue, Transform, Translation,
};
use pointsieve_core::Fault;
use std::path::{Path, PathBuf};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pointsieve-e57-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join("f.e57")
}

/// A 90-degree turn about z (x -> y, y -> -x) and a translation.
fn pose() -> Transform {
    let h = std::f64::consts::FRAC_1_SQRT_2;
    Transform {
        rotation: Quaternion {
            w: h,
            x: 0.0,
            y: 0.0,
            z: h,
        },
        translation: Translation {
            x: 10.0,
            y: 20.0,
            z: 30.0,
        },
    }
}

/// Spherical scan: (range, azimuth, elevation, state) per point, on a 2 x 2 grid.
fn write_spherical(path: &Path, pts: &[(f64, f64, f64, i64)]) {
    let mut w = E57Writer::from_file(path, "file-guid").unwrap();
    let proto = vec![
        Field::SPHERICAL_RANGE_F64,
        Field::SPHERICAL_AZIMUTH_F64,
        Field::SPHERICAL_ELEVATION_F64,
        Field::SPHERICAL_INVALID_STATE,
        Field::INTENSITY_U16,
    ];
    let mut pc = w.add_pointcloud("scan-guid", proto).unwrap();
    pc.set_name(Some("spherical".into()));
    pc.set_transform(Some(pose()));
    pc.set_index_bounds(Some(IndexBounds {
        row_min: Some(0),
        row_max: Some(1),
        column_min: Some(0),
        column_max: Some(1),
        ..Default::default()
    }));
    for (i, &(r, a, e, s)) in pts.iter().enumerate() {
        pc.add_point(vec![
            RecordValue::Double(r),
            RecordValue::Double(a),
            RecordValue::Double(e),
            RecordValue::Integer(s),
            RecordValue::Integer(1000 * i as i64),
        ])
        .unwrap();
    }
    pc.finalize().unwrap();
    w.finalize().unwrap();
}

fn records(e: &E57Input) -> Vec<Record> {
    let mut out = vec![];
    e.for_each_block(
        |_, b| {
            out.extend(b.chunks_exact(RECORD_LEN).map(Record::get));
            Ok::<(), String>(())
        },
        |m| m,
    )
    .unwrap();
    out
}

#[test]
fn spherical_records_take_their_pose_and_invalid_ones_are_counted() {
    let p = tmp("spherical");
    let q = std::f64::consts::FRAC_PI_2;
    // State 1 (direction only) and 2 (nothing) have no point.
    write_spherical(
        &p,
        &[
            (2.0, 0.0, 0.0, 0),
            (5.0, q, 0.0, 1),
            (1.0, 0.0, 0.0, 2),
            (3.0, 0.0, q, 0),
        ],
    );
    let e = E57Input::open(&p).unwrap();
    assert_eq!(e.count, 2);
    let s = &e.scans[0];
    assert_eq!((s.records, s.invalid, s.spherical), (4, 2, true));
    assert_eq!(s.grid, Some((2, 2)));
    assert_eq!(s.name, "spherical");
    assert!(
        s.fields.contains(&"sphericalRange".to_string()),
        "{:?}",
        s.fields
    );
    assert_eq!(e.notes.len(), 1, "invalid points are noted");
    let r = records(&e);
    // (2, 0, 0) in the scan's frame: x = 2, turned to y = 2, then translated.
    let want = [[10.0, 22.0, 30.0], [10.0, 20.0, 33.0]];
    for (got, want) in r.iter().zip(want) {
        for a in 0..3 {
            assert!(
                (got.xyz[a] - want[a]).abs() < 1e-12,
                "{:?} vs {want:?}",
                got.xyz
            );
        }
    }
    // Intensity 0 and 3000 of limits 0..65535 (the type's).
    assert_eq!((r[0].intensity, r[1].intensity), (0, 3000));
    assert!(
        r.iter()
            .all(|r| r.has_intensity && !r.has_color && r.scan == 0)
    );
}

#[test]
fn several_scans_stream_in_blocks_in_order() {
    let p = tmp("blocks");
    let mut w = E57Writer::from_file(&p, "g").unwrap();
    let n = [BLOCK_POINTS + 17, 3];
    for (s, &count) in n.iter().enumerate() {
        let proto = vec![
            Field::CARTESIAN_X_F64,
            Field::CARTESIAN_Y_F64,
            Field::CARTESIAN_Z_F64,
        ];
        let mut pc = w.add_pointcloud(&format!("s{s}"), proto).unwrap();
        for i in 0..count {
            let v = (i as f64, s as f64, 0.0);
            pc.add_point(vec![
                RecordValue::Double(v.0),
                RecordValue::Double(v.1),
                RecordValue::Double(v.2),
            ])
            .unwrap();
        }
        pc.finalize().unwrap();
    }
    w.finalize().unwrap();
    let e = E57Input::open(&p).unwrap();
    assert_eq!(e.count, (n[0] + n[1]) as u64);
    assert_eq!(e.scans[1].name, "s1", "no name: the GUID");
    let mut firsts = vec![];
    let mut all = vec![];
    e.for_each_block(
        |first, b| {
            firsts.push(first);
            all.extend(b.chunks_exact(RECORD_LEN).map(Record::get));
            Ok::<(), String>(())
        },
        |m| m,
    )
    .unwrap();
    assert_eq!(firsts, vec![0, BLOCK_POINTS as u64]);
    assert_eq!(all.len(), n[0] + n[1]);
    assert_eq!(all[n[0] - 1].xyz, [(n[0] - 1) as f64, 0.0, 0.0]);
    assert_eq!((all[n[0]].xyz, all[n[0]].scan), ([0.0, 1.0, 0.0], 1));
}

#[test]
fn truncated_and_corrupt_files_are_refused_on_opening() {
    let p = tmp("broken");
    let pts: Vec<_> = (0..5000).map(|i| (1.0 + i as f64, 0.1, 0.2, 0)).collect();
    write_spherical(&p, &pts);
    let whole = std::fs::read(&p).unwrap();
    for cut in [whole.len() / 2, 100, whole.len() - 1] {
        std::fs::write(&p, &whole[..cut]).unwrap();
        let e = E57Input::open(&p)
            .err()
            .unwrap_or_else(|| panic!("cut at {cut} opened"));
        assert_eq!(e.fault(), Some(Fault::Malformed), "{e}");
        let m = e.to_string();
        assert!(
            m.contains("not a readable E57 file") && m.contains("broken"),
            "{m}"
        );
    }
    // A flipped byte in the point data: the page checksum fails.
    let mut bad = whole.clone();
    bad[whole.len() / 3] ^= 0x55;
    std::fs::write(&p, &bad).unwrap();
    assert!(E57Input::open(&p).is_err());
}
