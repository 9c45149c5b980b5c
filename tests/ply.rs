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

/// A PLY with vertices (a grid and outliers above it), an `edge` element
/// (`vertex1`, `vertex2`, `red`) and a `tristrips` element (a `vertex_indices` list with
/// -1 restart marks), in `format`. Returns the vertex count.
fn make_linked_ply(path: &std::path::Path, format: PlyFormat, edges: &[(i32, i32)]) -> usize {
    let side = 40usize;
    let n = side * side + 10;
    let mut r = Lcg(11);
    let mut pts = Vec::new();
    for k in 0..n {
        pts.push(if k < side * side {
            [(k / side) as f32 * 0.1, (k % side) as f32 * 0.1, 0.0]
        } else {
            [
                r.next() as f32 * 4.0,
                r.next() as f32 * 4.0,
                2.0 + r.next() as f32 * 2.0,
            ]
        });
    }
    let strips: [&[i32]; 2] = [&[0, 1, 2, -1, 3, 4, 5], &[n as i32 - 1, 0, 1]];
    let mut b: Vec<u8> = format!(
        "ply\nformat {} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n\
         property float z\nelement edge {}\nproperty int vertex1\nproperty int vertex2\n\
         property uchar red\nelement tristrips 2\nproperty list uchar int vertex_indices\n\
         end_header\n",
        format.ply_name(),
        edges.len()
    )
    .into_bytes();
    let big = format == PlyFormat::BinaryBigEndian;
    let f32b = |v: f32| {
        if big {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let i32b = |v: i32| {
        if big {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    for p in &pts {
        if format == PlyFormat::Ascii {
            b.extend_from_slice(format!("{} {} {}\n", p[0], p[1], p[2]).as_bytes());
        } else {
            p.iter().for_each(|&c| b.extend_from_slice(&f32b(c)));
        }
    }
    for (e, &(v1, v2)) in edges.iter().enumerate() {
        let red = (e % 256) as u8;
        if format == PlyFormat::Ascii {
            b.extend_from_slice(format!("{v1} {v2} {red}\n").as_bytes());
        } else {
            b.extend_from_slice(&i32b(v1));
            b.extend_from_slice(&i32b(v2));
            b.push(red);
        }
    }
    for s in strips {
        if format == PlyFormat::Ascii {
            let items: Vec<String> = s.iter().map(|v| v.to_string()).collect();
            b.extend_from_slice(format!("{} {}\n", s.len(), items.join(" ")).as_bytes());
        } else {
            b.push(s.len() as u8);
            s.iter().for_each(|&v| b.extend_from_slice(&i32b(v)));
        }
    }
    std::fs::write(path, b).unwrap();
    n
}

/// The integers of a raw record of ints (edge: v1 v2 red; strip: count then items).
fn raw_ints(format: PlyFormat, rec: &[u8], layout: &[usize]) -> Vec<i64> {
    if format == PlyFormat::Ascii {
        let s = std::str::from_utf8(rec).unwrap();
        return s.split_whitespace().map(|t| t.parse().unwrap()).collect();
    }
    let big = format == PlyFormat::BinaryBigEndian;
    let mut at = 0;
    let mut out = Vec::new();
    let mut sizes = layout.to_vec();
    // A list: its count (1 byte) gives the number of 4-byte items that follow.
    if sizes == [1] {
        let c = rec[0] as usize;
        sizes.extend(std::iter::repeat_n(4, c));
    }
    for s in sizes {
        let mut a = [0u8; 4];
        a[..s].copy_from_slice(&rec[at..at + s]);
        if big {
            a[..s].reverse();
        }
        out.push(if s == 4 {
            i32::from_le_bytes(a) as i64
        } else {
            a[0] as i64
        });
        at += s;
    }
    out
}

// Regression: records of elements other than `face` that refer to vertices (an
// `edge`'s vertex1/vertex2, a strip's vertex_indices) were copied unchanged when
// vertices were removed, so they pointed at the wrong vertices.
#[test]
fn edges_and_strips_are_renumbered_when_vertices_go() {
    let t = TempDir::new("ply-edges");
    for format in [
        PlyFormat::Ascii,
        PlyFormat::BinaryLittleEndian,
        PlyFormat::BinaryBigEndian,
    ] {
        let input = t.join(&format!("in-{}.ply", format.ply_name()));
        let side = 40i32;
        let nv = side * side + 10;
        // Every vertex to its successor, and each outlier to the grid's first vertex.
        let mut edges: Vec<(i32, i32)> = (0..nv - 1).map(|v| (v, v + 1)).collect();
        edges.extend((side * side..nv).map(|v| (v, 0)));
        let n = make_linked_ply(&input, format, &edges);
        let out = t.join(&format!("out-{}.ply", format.ply_name()));
        let o = ok(&[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        let (src, srecs) = vertices(&input);
        let (dst, drecs) = vertices(&out);
        assert_eq!(srecs.len(), n);
        // Output vertex -> input vertex, by their (unique) coordinates.
        let back: Vec<usize> = drecs
            .iter()
            .map(|r| srecs.iter().position(|s| s == r).expect("kept vertex"))
            .collect();
        let kept: std::collections::HashSet<usize> = back.iter().copied().collect();
        assert!(n - kept.len() >= 5, "outliers removed ({})", n - kept.len());
        let edge = 1;
        let mut got = Vec::new();
        dst.for_each_raw(edge, |_, rec| {
            got.push(raw_ints(format, rec, &[4, 4, 1]));
            Ok(())
        })
        .unwrap();
        let want: Vec<(usize, (i32, i32))> = edges
            .iter()
            .copied()
            .enumerate()
            .filter(|(_, (a, b))| kept.contains(&(*a as usize)) && kept.contains(&(*b as usize)))
            .collect();
        assert_eq!(got.len(), want.len(), "{}", format.ply_name());
        for (g, (e, (a, b))) in got.iter().zip(&want) {
            assert_eq!(back[g[0] as usize], *a as usize, "vertex1 renumbered");
            assert_eq!(back[g[1] as usize], *b as usize, "vertex2 renumbered");
            assert_eq!(g[2], (*e % 256) as i64, "other properties kept");
        }
        let dropped = edges.len() - want.len();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            err.contains(&format!(
                "dropped {dropped} 'edge' records that lost a vertex"
            )),
            "{err}"
        );
        // The strip of grid vertices keeps its -1 mark; the one through an outlier goes.
        let mut strips = Vec::new();
        dst.for_each_raw(2, |_, rec| {
            strips.push(raw_ints(format, rec, &[1]));
            Ok(())
        })
        .unwrap();
        assert_eq!(strips.len(), 2, "strips are kept");
        let s: Vec<Vec<i64>> = strips
            .iter()
            .map(|st| {
                assert_eq!(st[0] as usize, st.len() - 1, "list count rewritten");
                (st[1..].iter())
                    .map(|&v| if v < 0 { v } else { back[v as usize] as i64 })
                    .collect()
            })
            .collect();
        assert_eq!(s[0], [0, 1, 2, -1, 3, 4, 5]);
        // The outlier that started the second strip is gone, and no mark is left.
        assert!(!kept.contains(&(n - 1)), "the last outlier is removed");
        assert_eq!(s[1], [0, 1]);
        // Other modes keep every record as it is (no vertex is removed).
        let cls = t.join(&format!("cls-{}.ply", format.ply_name()));
        ok(&[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            cls.to_str().unwrap(),
            "--mode",
            "classify",
            "-q",
        ]);
        let (cp, _) = vertices(&cls);
        let mut m = 0;
        cp.for_each_raw(edge, |_, _| {
            m += 1;
            Ok(())
        })
        .unwrap();
        assert_eq!(m, edges.len());
        drop(src);
    }
}

#[test]
fn an_edge_index_out_of_range_is_refused_before_writing() {
    let t = TempDir::new("ply-edge-bad");
    let input = t.join("in.ply");
    let n = make_linked_ply(
        &input,
        PlyFormat::BinaryLittleEndian,
        &[(0, 1), (2, 99_999)],
    );
    let out = t.join("out.ply");
    let o = run(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("in.ply"), "{err}");
    assert!(
        err.contains(&format!(
            "edge 1: 'vertex2' vertex index 99999 out of range ({n} vertices)"
        )),
        "{err}"
    );
    assert!(!out.exists(), "no output");
    // A float vertex reference is refused when the header is read.
    let fl = t.join("float.ply");
    std::fs::write(
        &fl,
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
         property float z\nelement edge 0\nproperty float vertex1\nproperty int vertex2\n\
         end_header\n0 0 0\n",
    )
    .unwrap();
    let o = run(&["denoise", fl.to_str().unwrap(), "-o", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("edge property 'vertex1' must be of an integer type, not float"),
        "{err}"
    );
}

#[test]
fn las_scale_sets_the_step_of_a_ply_converted_to_las() {
    let t = TempDir::new("ply-las-scale");
    let input = t.join("in.ply");
    make_linked_ply(&input, PlyFormat::BinaryLittleEndian, &[]);
    let (_, v) = vertices(&input);
    let p = PlyInput::open(&input).unwrap();
    for ext in ["las", "laz"] {
        let out = t.join(&format!("o.{ext}"));
        let o = ok(&[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--mode",
            "classify",
            "--las-scale",
            "0.01",
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("scale 1e-2"), "{err}");
        assert!(err.contains("--las-scale"), "{err}");
        let (l, recs) = records(&out);
        assert_eq!(l.header.scale, [0.01; 3]);
        assert_eq!(recs.len(), v.len());
        for (r, pv) in recs.iter().zip(&v) {
            let q = l.header.format.xyz(r);
            let c = p.xyz(pv);
            for k in 0..3 {
                let back = q[k] as f64 * l.header.scale[k] + l.header.offset[k];
                assert!((back - c[k]).abs() <= 0.005 + 1e-9, "within half a step");
            }
        }
    }
    let out = t.join("bad.las");
    // Too fine for the extent (about 4 units: 4e10 steps), and not a step at all.
    for (scale, want) in [
        ("1e-9", "needs more than 2^31 steps"),
        ("-1", "between 1e-9"),
    ] {
        let o = run(&[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            &format!("--las-scale={scale}"),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(want), "{err}");
        assert!(!out.exists());
    }
    // A LAS input keeps its own scale: the flag would be ignored, so it is refused.
    let las = t.join("o.las");
    let o = run(&[
        "denoise",
        las.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--las-scale",
        "0.01",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("LAS and LAZ inputs keep their own scale"),
        "{err}"
    );
    assert!(!out.exists());
}
