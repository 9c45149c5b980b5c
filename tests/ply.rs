//! PLY in and out: every vertex property kept, faces remapped or dropped, conversions.

mod common;

use common::*;
use pointsieve::io::ply::{PlyFormat, PlyInput, PlyWriter, ScalarType, layout};

/// A noisy grid with colour, normals and a custom property, a few outliers, and faces.
fn make_ply(path: &std::path::Path, format: PlyFormat) -> (usize, usize) {
    let props = layout(&[
        ("x", ScalarType::F32),
        ("y", ScalarType::F32),
        ("z", ScalarType::F64),
        ("red", ScalarType::U8),
        ("green", ScalarType::U8),
        ("blue", ScalarType::U8),
        ("nx", ScalarType::F32),
        ("quality", ScalarType::U16),
    ]);
    let side = 60usize;
    let n = side * side + 10;
    let mut faces = Vec::new();
    for i in 0..side - 1 {
        for j in 0..side - 1 {
            let v = (i * side + j) as u64;
            faces.push(vec![v, v + 1, v + side as u64]);
        }
    }
    let mut w = PlyWriter::create(
        path,
        format,
        &props,
        n as u64,
        faces.len() as u64,
        &["test cloud".into()],
    )
    .unwrap();
    let mut r = Lcg(3);
    for k in 0..n {
        let (x, y, z) = if k < side * side {
            (
                (k / side) as f32 * 0.1,
                (k % side) as f32 * 0.1,
                0.002 * r.next(),
            )
        } else {
            (
                r.next() as f32 * 6.0,
                r.next() as f32 * 6.0,
                1.0 + r.next() * 2.0,
            )
        };
        let mut rec = Vec::new();
        rec.extend_from_slice(&x.to_le_bytes());
        rec.extend_from_slice(&y.to_le_bytes());
        rec.extend_from_slice(&z.to_le_bytes());
        rec.extend_from_slice(&[(k % 256) as u8, 7, 200]);
        rec.extend_from_slice(&(0.5f32).to_le_bytes());
        rec.extend_from_slice(&((k * 3) as u16).to_le_bytes());
        w.write_vertex(&rec).unwrap();
    }
    for f in &faces {
        w.write_face(f).unwrap();
    }
    w.finish().unwrap();
    (n, faces.len())
}

fn vertices(path: &std::path::Path) -> (PlyInput, Vec<Vec<u8>>) {
    let p = PlyInput::open(path).unwrap();
    let mut out = Vec::new();
    p.for_each_block(|_, b| {
        out.extend(b.chunks_exact(p.record_len).map(|r| r.to_vec()));
        Ok(())
    })
    .unwrap();
    (p, out)
}

#[test]
fn ply_round_trips_keep_every_property_and_drop_broken_faces() {
    let t = TempDir::new("ply");
    for format in [
        PlyFormat::Ascii,
        PlyFormat::BinaryLittleEndian,
        PlyFormat::BinaryBigEndian,
    ] {
        let input = t.join(&format!("in-{}.ply", format.ply_name()));
        let (n, nf) = make_ply(&input, format);
        let (src, recs) = vertices(&input);
        let cls = t.join("cls.ply");
        let o = ok(&[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            cls.to_str().unwrap(),
            "--mode",
            "classify",
        ]);
        let (cp, crecs) = vertices(&cls);
        assert_eq!(cp.format, format);
        assert_eq!(crecs.len(), n);
        assert_eq!(
            cp.properties.len(),
            src.properties.len() + 1,
            "classification added"
        );
        let removed: Vec<bool> = crecs.iter().map(|r| r[src.record_len] == 7).collect();
        let nrem = removed.iter().filter(|&&x| x).count();
        assert!(nrem >= 5, "{nrem} removed");
        for (a, b) in recs.iter().zip(&crecs) {
            assert_eq!(&b[..src.record_len], &a[..], "vertex properties unchanged");
        }
        assert!(
            removed[n - 10..].iter().filter(|&&x| x).count() >= 5,
            "outliers found"
        );
        let rem = t.join("rem.ply");
        let o2 = ok(&[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            rem.to_str().unwrap(),
        ]);
        let (rp, rrecs) = vertices(&rem);
        assert_eq!(rp.properties, src.properties);
        assert_eq!(rp.comments, src.comments);
        let kept: Vec<&Vec<u8>> = recs
            .iter()
            .zip(&removed)
            .filter(|(_, r)| !**r)
            .map(|(a, _)| a)
            .collect();
        assert_eq!(rrecs.len(), kept.len());
        assert!(rrecs.iter().zip(kept).all(|(a, b)| a == b));
        // Faces: those that lost a vertex are dropped and the count reported.
        let mut faces = 0u64;
        let mut bad = 0;
        rp.for_each_face(|idx| {
            faces += 1;
            if idx.iter().any(|&v| v as usize >= rrecs.len()) {
                bad += 1;
            }
            Ok(())
        })
        .unwrap();
        assert_eq!(bad, 0);
        let dropped = nf as u64 - faces;
        let err = String::from_utf8_lossy(&o2.stderr);
        if dropped > 0 {
            assert!(err.contains(&format!("dropped {dropped} faces")), "{err}");
        }
        drop(o);
    }
}

#[test]
fn conversions_las_ply_las_keep_coordinates() {
    let t = TempDir::new("ply-conv");
    let input = data("norway_class7.laz");
    let ply = t.join("n.ply");
    let back = t.join("n.las");
    ok(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        ply.to_str().unwrap(),
        "--mode",
        "classify",
        "-q",
    ]);
    let o = ok(&[
        "denoise",
        ply.to_str().unwrap(),
        "-o",
        back.to_str().unwrap(),
        "--mode",
        "classify",
        "--passes",
        "1",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("picked from the data"));
    let (src, a) = records(&input);
    let (dst, b) = records(&back);
    assert_eq!(a.len(), b.len());
    let (p, v) = vertices(&ply);
    assert_eq!(v.len(), a.len());
    for ((ra, rb), rv) in a.iter().zip(&b).zip(&v) {
        let xa = src.header.format.xyz(ra);
        let xb = dst.header.format.xyz(rb);
        let pv = p.xyz(rv);
        for k in 0..3 {
            let ca = xa[k] as f64 * src.header.scale[k] + src.header.offset[k];
            let cb = xb[k] as f64 * dst.header.scale[k] + dst.header.offset[k];
            assert!((ca - pv[k]).abs() < 1e-9, "LAS -> PLY keeps coordinates");
            assert!(
                (ca - cb).abs() <= dst.header.scale[k],
                "PLY -> LAS within one step"
            );
        }
    }
}

#[test]
fn bad_ply_inputs_exit_2_with_the_path() {
    let t = TempDir::new("ply-bad");
    let cases: [(&str, &[u8]); 4] = [
        ("nox", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float y\nproperty float z\nend_header\n1 2\n"),
        ("badtype", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quux x\nend_header\n1\n"),
        ("short", b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nproperty float y\nproperty float z\nend_header\n\x00\x00\x00\x00"),
        ("absurd", b"ply\nformat binary_little_endian 1.0\nelement vertex 10000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n"),
    ];
    for (name, bytes) in cases {
        let p = t.join(&format!("{name}.ply"));
        std::fs::write(&p, bytes).unwrap();
        let out = t.join("o.ply");
        let r = run(&["denoise", p.to_str().unwrap(), "-o", out.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{name}: {err}");
        assert!(err.contains(p.to_str().unwrap()), "{name}: {err}");
        assert!(!err.contains("panicked"));
        assert!(!out.exists());
    }
}
