//! Issue 13, PLY classes: re-running on score output, regular clouds (σ = 0), PLY to LAS
//! precision, every element and property kept, writer errors, `info` on PLY. Inputs are
//! crafted here (each test says what it stands for from the conformance corpus).

mod common;

use common::*;
use pointsieve::io::ply::{PlyFormat, PlyInput};
use std::path::Path;

/// The corpus's `extra_elements.ply` shape (trimesh/PDAL meshes): a face element with a
/// `uint` index list, a texcoord list, colours and `face_type`; a `point_list` element
/// with a list; a `material` element; an empty `edge` element. 10 plane points, 4 more
/// plane points and one far outlier (vertex 14), so the outlier and nothing else goes.
fn mesh_text() -> String {
    let mut v = Vec::new();
    for i in 0..5 {
        for j in 0..3 {
            v.push(format!("{} {} 0", i as f32 * 0.25, j as f32 * 0.25));
        }
    }
    v.push("0.5 0.25 9".into());
    format!(
        "ply\nformat ascii 1.0\ncomment crafted\nelement vertex {}\nproperty float x\n\
         property float y\nproperty float z\nelement face 3\n\
         property list uchar uint vertex_indices\nproperty list uchar float texcoord\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nproperty int face_type\n\
         element point_list 2\nproperty list uchar int vertex_index_list\n\
         element edge 0\nproperty int vertex1\nproperty int vertex2\n\
         element material 1\nproperty float shininess\nend_header\n{}\n\
         3 0 1 3 6 0 0 1 0 1 1 255 0 0 1\n3 15 1 3 2 0.5 0.5 0 255 0 2\n4 4 5 8 7 0 9 9 9 -3\n\
         3 0 1 2\n2 3 4\n0.5\n",
        v.len(),
        v.join("\n")
    )
}

/// The ascii mesh in a binary format, encoded by hand (not by the code under test).
fn mesh_binary(big: bool) -> Vec<u8> {
    let t = mesh_text();
    let (head, body) = t.split_once("end_header\n").unwrap();
    let fmt = if big {
        "binary_big_endian"
    } else {
        "binary_little_endian"
    };
    let mut out = head
        .replace("format ascii", &format!("format {fmt}"))
        .into_bytes();
    out.extend_from_slice(b"end_header\n");
    let f32b = |v: f32| {
        if big {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let u32b = |v: u32| {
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
    let lines: Vec<&str> = body.lines().collect();
    for l in &lines[..16] {
        for t in l.split_whitespace() {
            out.extend_from_slice(&f32b(t.parse().unwrap()));
        }
    }
    // Faces: count, uint indices, count, float texcoords, r, g, b, int face_type.
    for l in &lines[16..19] {
        let t: Vec<&str> = l.split_whitespace().collect();
        let n: usize = t[0].parse().unwrap();
        out.push(n as u8);
        for k in 0..n {
            out.extend_from_slice(&u32b(t[1 + k].parse().unwrap()));
        }
        let m: usize = t[1 + n].parse().unwrap();
        out.push(m as u8);
        for k in 0..m {
            out.extend_from_slice(&f32b(t[2 + n + k].parse().unwrap()));
        }
        for k in 0..3 {
            out.push(t[2 + n + m + k].parse::<u8>().unwrap());
        }
        out.extend_from_slice(&i32b(t[5 + n + m].parse().unwrap()));
    }
    for l in &lines[19..21] {
        let t: Vec<&str> = l.split_whitespace().collect();
        out.push(t[0].parse::<u8>().unwrap());
        for x in &t[1..] {
            out.extend_from_slice(&i32b(x.parse().unwrap()));
        }
    }
    out.extend_from_slice(&f32b(0.5));
    out
}

fn header_of(path: &Path) -> String {
    let b = std::fs::read(path).unwrap();
    let end = b.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    String::from_utf8_lossy(&b[..end]).into_owned()
}

fn body_of(path: &Path) -> Vec<u8> {
    let b = std::fs::read(path).unwrap();
    let end = b.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
    b[end..].to_vec()
}

/// Header lines of every element but the vertex element.
fn other_elements(h: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut inside_vertex = false;
    for l in h.lines() {
        if l.starts_with("element ") {
            inside_vertex = l.starts_with("element vertex ");
        }
        if (l.starts_with("element ") || l.starts_with("property ")) && !inside_vertex {
            out.push(l.to_string());
        }
    }
    out
}

fn inputs(t: &TempDir) -> Vec<(std::path::PathBuf, PlyFormat)> {
    let a = t.join("mesh_ascii.ply");
    std::fs::write(&a, mesh_text()).unwrap();
    let l = t.join("mesh_le.ply");
    std::fs::write(&l, mesh_binary(false)).unwrap();
    let b = t.join("mesh_be.ply");
    std::fs::write(&b, mesh_binary(true)).unwrap();
    vec![
        (a, PlyFormat::Ascii),
        (l, PlyFormat::BinaryLittleEndian),
        (b, PlyFormat::BinaryBigEndian),
    ]
}

fn denoise_ply(input: &Path, out: &Path, mode: &str) -> std::process::Output {
    // The paper's rule: these tests are about what the writer keeps, on tiny clouds
    // whose one outlier that rule removes in one pass.
    let rule = ["--k", "4", "--passes", "1", "--threshold", "paper"];
    denoise(&[input], out, &[&rule[..], &["--mode", mode]].concat())
}

/// Regression: face texcoords, colours, face_type, point_list, the empty edge element
/// and material were dropped and `uint` indices became `int`, even in classify and
/// score modes.
#[test]
fn every_element_and_property_is_kept() {
    let t = TempDir::new("ply-elements");
    for (input, format) in inputs(&t) {
        let src = PlyInput::open(&input).unwrap();
        assert_eq!(src.format, format);
        let hin = header_of(&input);
        for mode in ["classify", "score", "remove"] {
            let out = t.join(&format!("out-{mode}.ply"));
            let o = denoise_ply(&input, &out, mode);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            let hout = header_of(&out);
            let want = other_elements(&hin);
            let got = other_elements(&hout);
            if mode == "remove" {
                // The outlier (vertex 15) goes; the face using it goes with it.
                let w: Vec<String> = want
                    .iter()
                    .map(|l| l.replace("element face 3", "element face 2"))
                    .collect();
                assert_eq!(got, w, "{format:?} {mode}\n{hout}");
                let p = PlyInput::open(&out).unwrap();
                assert_eq!(p.vertex_count, 15);
                let mut faces = vec![];
                p.for_each_face(|i| {
                    faces.push(i.to_vec());
                    Ok(())
                })
                .unwrap();
                assert_eq!(faces, vec![vec![0, 1, 3], vec![4, 5, 8, 7]]);
                let e = String::from_utf8_lossy(&o.stderr);
                assert!(e.contains("dropped 1 faces"), "{e}");
            } else {
                assert_eq!(got, want, "{format:?} {mode}\n{hout}");
                // The records after the vertices are the input's, byte for byte.
                let (bi, bo) = (body_of(&input), body_of(&out));
                let out_rl = PlyInput::open(&out).unwrap().record_len;
                let tail = |b: &[u8], rl: usize| -> Vec<u8> {
                    if format == PlyFormat::Ascii {
                        let s = String::from_utf8_lossy(b).into_owned();
                        s.lines()
                            .skip(16)
                            .collect::<Vec<_>>()
                            .join("\n")
                            .into_bytes()
                    } else {
                        b[16 * rl..].to_vec()
                    }
                };
                assert_eq!(tail(&bo, out_rl), tail(&bi, 12), "{format:?} {mode}");
            }
        }
    }
}

/// Regression: any mode but score panicked (index out of bounds in Decisions::score32)
/// on a score output, and score on score failed with "duplicate property".
#[test]
fn score_output_runs_again_in_every_mode() {
    let t = TempDir::new("ply-rescore");
    for (input, _) in inputs(&t) {
        let s = t.join("s.ply");
        assert!(denoise_ply(&input, &s, "score").status.success());
        let first = PlyInput::open(&s).unwrap();
        let names: Vec<&str> = first.properties.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(names, ["x", "y", "z", "sieve_shift", "sieve_pass"]);
        for mode in ["remove", "classify", "smooth", "score"] {
            let out = t.join(&format!("r-{mode}.ply"));
            let o = denoise_ply(&s, &out, mode);
            assert_eq!(
                o.status.code(),
                Some(0),
                "{mode}: {}",
                String::from_utf8_lossy(&o.stderr)
            );
            let p = PlyInput::open(&out).unwrap();
            let names: Vec<String> = p.properties.iter().map(|p| p.name.clone()).collect();
            let mut uniq = names.clone();
            uniq.sort();
            uniq.dedup();
            assert_eq!(uniq.len(), names.len(), "{mode}: {names:?}");
            // Score fields: filled in score mode, zeroed (not stale) otherwise.
            let sp = p
                .properties
                .iter()
                .find(|q| q.name == "sieve_pass")
                .unwrap();
            let ss = p
                .properties
                .iter()
                .find(|q| q.name == "sieve_shift")
                .unwrap();
            let mut passes = 0u64;
            let mut shifts = 0f64;
            p.for_each_block(|_, b| {
                for r in b.chunks_exact(p.record_len) {
                    passes += u64::from(r[sp.offset]);
                    shifts += pointsieve::io::ply::get(r, ss).abs();
                }
                Ok(())
            })
            .unwrap();
            if mode == "score" {
                assert!(passes > 0 && shifts > 0.0, "score fields filled");
            } else {
                assert_eq!((passes, shifts), (0, 0.0), "{mode}: score fields zeroed");
                let e = String::from_utf8_lossy(&o.stderr);
                assert!(e.contains("written as 0"), "{e}");
            }
        }
    }
}

/// Regression: trimesh's cube (24 vertices, 8 corners x 3) lost every point: all scores
/// equal, σ = 0, and no threshold floor for PLY. Also an f64 lattice and its LAS twin.
#[test]
fn regular_ply_keeps_every_point() {
    let t = TempDir::new("ply-regular");
    let mut v = Vec::new();
    for c in 0..8 {
        for _ in 0..3 {
            v.push(format!(
                "{} {} {}",
                if c & 1 == 0 { -0.5 } else { 0.5 },
                if c & 2 == 0 { -0.5 } else { 0.5 },
                if c & 4 == 0 { -0.5 } else { 0.5 }
            ));
        }
    }
    let cube = t.join("cube.ply");
    std::fs::write(
        &cube,
        format!(
            "ply\nformat ascii 1.0\nelement vertex 24\nproperty float x\nproperty float y\n\
             property float z\nend_header\n{}\n",
            v.join("\n")
        ),
    )
    .unwrap();
    let mut g = Vec::new();
    for i in 0..12 {
        for j in 0..12 {
            g.push(format!("{} {} {}", 0.1 * i as f64, 0.1 * j as f64, 0.0));
        }
    }
    let lattice = t.join("lattice.ply");
    std::fs::write(
        &lattice,
        format!(
            "ply\nformat ascii 1.0\nelement vertex 144\nproperty double x\nproperty double y\n\
             property double z\nend_header\n{}\n",
            g.join("\n")
        ),
    )
    .unwrap();
    // SOR judges the lattice's corners and edges farther from their neighbours, rightly;
    // the shift method sees a flat lattice: every shift is 0 up to rounding.
    for (input, n, methods) in [
        (&cube, 24, &["shift", "sor"][..]),
        (&lattice, 144, &["shift"][..]),
    ] {
        for &method in methods {
            for ext in ["ply", "las"] {
                let out = t.join(&format!("o.{ext}"));
                let o = ok(&[
                    "denoise",
                    input.to_str().unwrap(),
                    "-o",
                    out.to_str().unwrap(),
                    "--method",
                    method,
                ]);
                let e = String::from_utf8_lossy(&o.stderr);
                assert!(
                    e.contains(&format!("removed 0 of {n} points")),
                    "{} {method}: {e}",
                    input.display()
                );
            }
        }
    }
}

/// Regression: the scale of a PLY converted to LAS came from every input point, the
/// removed stray point at the origin included (1 cm, every kept z the same); now from
/// the written points, with the largest rounding error printed.
#[test]
fn ply_to_las_scale_comes_from_written_points() {
    let t = TempDir::new("ply-scale");
    let mut v = Vec::new();
    let mut r = Lcg(5);
    for i in 0..40 {
        for j in 0..40 {
            let z = 100.0 + 0.0005 * (r.next() * 16.0).floor();
            v.push(format!(
                "{:.4} {:.4} {z:.4}",
                500000.0 + 0.05 * i as f64,
                5000000.0 + 0.05 * j as f64
            ));
        }
    }
    v.push("0 0 0".into());
    let input = t.join("utm.ply");
    std::fs::write(
        &input,
        format!(
            "ply\nformat ascii 1.0\nelement vertex {}\nproperty double x\nproperty double y\n\
             property double z\nend_header\n{}\n",
            v.len(),
            v.join("\n")
        ),
    )
    .unwrap();
    let out = t.join("utm.las");
    let o = ok(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--method",
        "sor",
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("largest rounding error"), "{e}");
    let (f, recs) = records(&out);
    assert_eq!(recs.len(), 1600, "the stray point is removed");
    assert!(f.header.scale[2] <= 1e-4, "scale {:?}", f.header.scale);
    let mut zs: Vec<i32> = recs.iter().map(|r| f.header.format.xyz(r)[2]).collect();
    zs.sort();
    zs.dedup();
    assert_eq!(zs.len(), 16, "every 0.5 mm step of z kept");
}

/// Coordinates a LAS grid cannot hold (f64 detail far below any scale that fits the
/// extent) are refused before writing unless --allow-precision-loss.
#[test]
fn ply_to_las_refuses_silent_precision_loss() {
    let t = TempDir::new("ply-precision");
    let mut v = Vec::new();
    let mut r = Lcg(9);
    for _ in 0..300 {
        v.push(format!(
            "{:e} {:e} {:e}",
            r.next() * 5000.0,
            r.next() * 5000.0,
            r.next() * 3.0
        ));
    }
    let input = t.join("fine.ply");
    std::fs::write(
        &input,
        format!(
            "ply\nformat ascii 1.0\nelement vertex 300\nproperty double x\nproperty double y\n\
             property double z\nend_header\n{}\n",
            v.join("\n")
        ),
    )
    .unwrap();
    let out = t.join("fine.las");
    let args = |extra: &[&str]| {
        let mut a = vec![
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--method",
            "sor",
        ];
        a.extend_from_slice(extra);
        run(&a)
    };
    let o = args(&[]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("--allow-precision-loss") && e.contains("fine.las"),
        "{e}"
    );
    assert!(!out.exists());
    assert_eq!(std::fs::read_dir(&t.0).unwrap().count(), 1, "nothing left");
    let o = args(&["--allow-precision-loss"]);
    assert!(o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("more than the input's own precision"));
    assert!(out.exists());
}

/// `info` read LAS/LAZ only ("not a LAS/LAZ file" for every PLY).
#[test]
fn info_describes_ply() {
    let t = TempDir::new("ply-info");
    let input = t.join("m.ply");
    std::fs::write(&input, mesh_text()).unwrap();
    let o = ok(&["info", input.to_str().unwrap()]);
    let s = String::from_utf8_lossy(&o.stdout);
    for want in [
        "PLY ascii",
        "points: 16",
        "properties: float x, float y, float z",
        "element face 3: list uchar uint vertex_indices",
        "element point_list 2",
        "bounds min [0.0, 0.0, 0.0] max [1.0, 0.5, 9.0]",
        "CRS: none",
        "a default denoise",
    ] {
        assert!(s.contains(want), "{want:?} missing from\n{s}");
    }
}

/// The PLY writer's errors name the output asked for, not its temporary file (a file
/// size limit makes the write fail).
#[test]
fn writer_errors_name_the_output() {
    let t = TempDir::new("ply-werr");
    let input = t.join("m.ply");
    std::fs::write(&input, mesh_text()).unwrap();
    let big = t.join("big.las");
    let mut pts = Vec::new();
    let mut r = Lcg(1);
    for _ in 0..20000 {
        pts.push([r.next() * 10.0, r.next() * 10.0, r.next()]);
    }
    write_las(&big, &pts, None, None);
    for (inp, out) in [(&input, "o.ply"), (&big, "o.ply"), (&big, "o.las")] {
        let out = t.join(out);
        let cmd = format!(
            "trap '' XFSZ; ulimit -f 8; exec '{}' denoise '{}' -o '{}' --k 4 -q",
            env!("CARGO_BIN_EXE_pointsieve"),
            inp.display(),
            out.display()
        );
        let o = std::process::Command::new("sh")
            .args(["-c", &cmd])
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        if inp == &input {
            // 8 blocks hold the small mesh: it succeeds.
            assert!(o.status.success(), "{e}");
            continue;
        }
        assert_eq!(o.status.code(), Some(1), "{e}");
        assert!(e.contains(&format!("{}:", out.display())), "{e}");
        assert!(!e.contains(".tmp"), "{e}");
    }
}

/// Regression: `--mode score` on a PLY whose `sieve_shift` is an integer wrote the
/// scores truncated into it without a word.
#[test]
fn ply_score_fields_of_another_type_are_refused_before_any_work() {
    let t = TempDir::new("ply-rescore-bad");
    let mut body = String::new();
    for i in 0..30 {
        body.push_str(&format!("{} {} 0 0 0\n", i % 6, i / 6));
    }
    body.push_str("2 2 9 0 0\n");
    let input = t.join("bad.ply");
    std::fs::write(
        &input,
        format!(
            "ply\nformat ascii 1.0\nelement vertex 31\nproperty float x\nproperty float y\n\
             property float z\nproperty uchar sieve_shift\nproperty uchar sieve_pass\n\
             end_header\n{body}"
        ),
    )
    .unwrap();
    let out = t.join("o.ply");
    let o = denoise_ply(&input, &out, "score");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("bad.ply"), "{err}");
    assert!(err.contains("sieve_shift uchar"), "{err}");
    assert!(!out.exists());
    // Other modes zero them, as for any earlier score output.
    let o = denoise_ply(&input, &out, "remove");
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
