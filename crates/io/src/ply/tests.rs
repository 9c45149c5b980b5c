use super::*;
use std::fs::File;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

/// A temporary file removed on drop.
struct Tmp(PathBuf);
impl Drop for Tmp {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}
fn tmp(tag: &str) -> Tmp {
    static N: AtomicUsize = AtomicUsize::new(0);
    Tmp(std::env::temp_dir().join(format!(
        "plytest-{}-{}-{tag}.ply",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )))
}
fn file_with(bytes: &[u8]) -> Tmp {
    let t = tmp("f");
    std::fs::write(&t.0, bytes).unwrap();
    t
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
}

fn all_props() -> Vec<Property> {
    use ScalarType::*;
    layout(&[
        ("x", F64),
        ("y", F64),
        ("z", F32),
        ("red", U8),
        ("green", U8),
        ("blue", U8),
        ("nx", F32),
        ("ny", F32),
        ("nz", F32),
        ("intensity", U16),
        ("label", I32),
        ("flag", I8),
        ("delta", I16),
        ("id", U32),
        ("weight", F64),
    ])
}

/// Random records: any bits for integers, any finite bits for floats.
fn records(props: &[Property], n: usize, seed: u64) -> Vec<u8> {
    let len: usize = props.iter().map(|p| p.ty.size()).sum();
    let mut rng = Rng(seed | 1);
    let mut out = vec![0u8; n * len];
    for r in out.chunks_exact_mut(len) {
        for p in props {
            let d = &mut r[p.offset..p.offset + p.ty.size()];
            loop {
                let v = rng.next();
                let v = match rng.next() % 4 {
                    0 => v % 1000,
                    1 => (v % 2_000_000) as f64 as u64,
                    _ => v,
                };
                let bits = match p.ty {
                    ScalarType::F32 => {
                        let f = if v < 1000 {
                            v as f32 * 0.25 - 100.0
                        } else {
                            f32::from_bits(v as u32)
                        };
                        if !f.is_finite() {
                            continue;
                        }
                        u64::from(f.to_bits())
                    }
                    ScalarType::F64 => {
                        let f = if v < 1000 {
                            v as f64 * 0.001 - 0.3
                        } else {
                            f64::from_bits(v)
                        };
                        if !f.is_finite() {
                            continue;
                        }
                        f.to_bits()
                    }
                    _ => v,
                };
                d.copy_from_slice(&bits.to_le_bytes()[..d.len()]);
                break;
            }
        }
    }
    out
}

fn write_file(
    path: &Path,
    format: PlyFormat,
    props: &[Property],
    recs: &[u8],
    faces: &[Vec<u64>],
    comments: &[String],
    info: &[String],
) {
    let len: usize = props.iter().map(|p| p.ty.size()).sum();
    let n = (recs.len() / len) as u64;
    let mut w = PlyWriter::create_with_info(
        File::create(path).unwrap(),
        format,
        props,
        n,
        faces.len() as u64,
        comments,
        info,
    )
    .unwrap();
    for r in recs.chunks_exact(len) {
        w.write_vertex(r).unwrap();
    }
    for f in faces {
        w.write_face(f).unwrap();
    }
    w.finish().unwrap();
}

/// Every vertex record and face of a file, checking block invariants.
type All = (PlyInput, Vec<u8>, Vec<Vec<u64>>);
fn read_all(path: &Path) -> Result<All, PlyError> {
    let p = PlyInput::open(path)?;
    let mut recs = Vec::new();
    let mut next = 0u64;
    p.for_each_block(|first, b| {
        assert_eq!(first, next);
        assert_eq!(b.len() % p.record_len, 0);
        assert!(!b.is_empty() && b.len() / p.record_len <= 50_000);
        next += (b.len() / p.record_len) as u64;
        recs.extend_from_slice(b);
        Ok(())
    })?;
    assert_eq!(next, p.vertex_count);
    let mut faces = Vec::new();
    p.for_each_face(|f| {
        faces.push(f.to_vec());
        Ok(())
    })?;
    assert_eq!(faces.len() as u64, p.face_count());
    Ok((p, recs, faces))
}

fn err_of(bytes: &[u8]) -> PlyError {
    let t = file_with(bytes);
    match read_all(&t.0) {
        Ok(_) => panic!("expected an error for {:?}", String::from_utf8_lossy(bytes)),
        Err(e) => e,
    }
}

const FORMATS: [PlyFormat; 3] = [
    PlyFormat::Ascii,
    PlyFormat::BinaryLittleEndian,
    PlyFormat::BinaryBigEndian,
];

#[test]
fn round_trip_all_formats() {
    let props = all_props();
    let recs = records(&props, 120_001, 7);
    let comments = vec!["made by test".to_string(), String::new(), "  spaced".into()];
    let info = vec!["tile 5".to_string()];
    let faces: Vec<Vec<u64>> = (0..300u64)
        .map(|i| (0..(i % 256)).map(|k| (i * 7 + k) % 120_001).collect())
        .collect();
    for format in FORMATS {
        let t = tmp("rt");
        write_file(&t.0, format, &props, &recs, &faces, &comments, &info);
        let (p, back, f) = read_all(&t.0).unwrap();
        assert_eq!(p.format, format);
        assert_eq!(p.properties, props);
        assert_eq!(p.record_len, 56);
        assert_eq!(p.vertex_count, 120_001);
        assert_eq!(p.comments, comments);
        assert_eq!(p.obj_info, info);
        assert!(back == recs, "records differ for {format:?}");
        assert_eq!(f, faces);
        let first = p.xyz(&back[..p.record_len]);
        let x = f64::from_le_bytes(recs[0..8].try_into().unwrap());
        assert_eq!(first[0].to_bits(), x.to_bits());
    }
}

#[test]
fn conversion_chain_is_lossless() {
    let props = all_props();
    let recs = records(&props, 5_000, 99);
    let comments = vec!["chain".to_string()];
    let faces = vec![vec![0, 1, 2], vec![4999, 3, 2, 1]];
    let a = tmp("a");
    write_file(
        &a.0,
        PlyFormat::Ascii,
        &props,
        &recs,
        &faces,
        &comments,
        &[],
    );
    let mut src = a.0.clone();
    let mut keep = Vec::new();
    for format in [
        PlyFormat::BinaryLittleEndian,
        PlyFormat::BinaryBigEndian,
        PlyFormat::Ascii,
    ] {
        let (p, back, f) = read_all(&src).unwrap();
        assert!(back == recs);
        assert_eq!(f, faces);
        let t = tmp("c");
        write_file(&t.0, format, &p.properties, &back, &f, &p.comments, &[]);
        src = t.0.clone();
        keep.push(t);
    }
    let (_, back, f) = read_all(&src).unwrap();
    assert!(back == recs);
    assert_eq!(f, faces);
    assert_eq!(std::fs::read(&a.0).unwrap(), std::fs::read(&src).unwrap());
}

/// Test description of one element: (name, properties, rows).
enum TP {
    S(ScalarType),
    L(ScalarType, ScalarType),
}
enum TV {
    S(f64),
    L(Vec<f64>),
}
struct TE {
    name: &'static str,
    props: Vec<(&'static str, TP)>,
    rows: Vec<Vec<TV>>,
}

fn enc(out: &mut Vec<u8>, ty: ScalarType, v: f64, format: PlyFormat) {
    if format == PlyFormat::Ascii {
        out.extend_from_slice(format!("{v} ").as_bytes());
        return;
    }
    let mut b: Vec<u8> = match ty {
        ScalarType::I8 => (v as i8).to_le_bytes().to_vec(),
        ScalarType::U8 => (v as u8).to_le_bytes().to_vec(),
        ScalarType::I16 => (v as i16).to_le_bytes().to_vec(),
        ScalarType::U16 => (v as u16).to_le_bytes().to_vec(),
        ScalarType::I32 => (v as i32).to_le_bytes().to_vec(),
        ScalarType::U32 => (v as u32).to_le_bytes().to_vec(),
        ScalarType::F32 => (v as f32).to_le_bytes().to_vec(),
        ScalarType::F64 => v.to_le_bytes().to_vec(),
    };
    if format == PlyFormat::BinaryBigEndian {
        b.reverse();
    }
    out.extend_from_slice(&b);
}

fn build(format: PlyFormat, elems: &[TE]) -> Vec<u8> {
    let mut h = format!("ply\nformat {} 1.0\ncomment hand made\n", format.ply_name());
    for e in elems {
        h += &format!("element {} {}\n", e.name, e.rows.len());
        for (n, p) in &e.props {
            match p {
                TP::S(t) => h += &format!("property {} {n}\n", t.ply_name()),
                TP::L(c, t) => {
                    h += &format!("property list {} {} {n}\n", c.ply_name(), t.ply_name())
                }
            }
        }
    }
    h += "end_header\n";
    let mut out = h.into_bytes();
    for e in elems {
        for row in &e.rows {
            for ((_, p), v) in e.props.iter().zip(row) {
                match (p, v) {
                    (TP::S(t), TV::S(v)) => enc(&mut out, *t, *v, format),
                    (TP::L(c, t), TV::L(vs)) => {
                        enc(&mut out, *c, vs.len() as f64, format);
                        for v in vs {
                            enc(&mut out, *t, *v, format);
                        }
                    }
                    _ => panic!("bad test element"),
                }
            }
            if format == PlyFormat::Ascii {
                out.push(b'\n');
            }
        }
    }
    out
}

/// Records of `elem` after `remap_record` with `map`: Some(integers of the record)
/// if kept, None if dropped.
fn remapped(p: &PlyInput, elem: usize, map: &[u64]) -> Result<Vec<Option<Vec<i64>>>, PlyError> {
    let mut got = Vec::new();
    let mut out = Vec::new();
    // The callback's error type is the caller's: the remap error is kept aside, typed.
    let mut failed: Option<PlyError> = None;
    let r = p.for_each_raw(elem, |_, rec| {
        let kept = p.remap_record(elem, rec, map, &mut out).map_err(|e| {
            failed = Some(e);
            String::from("stopped")
        })?;
        if !kept {
            got.push(None);
            return Ok(());
        }
        let ints: Vec<i64> = if p.format == PlyFormat::Ascii {
            let s = std::str::from_utf8(&out).unwrap();
            s.split_whitespace().map(|t| t.parse().unwrap()).collect()
        } else {
            // Every test property is a uchar count or an int.
            let big = p.format == PlyFormat::BinaryBigEndian;
            let e = &p.elements[elem];
            let mut at = 0;
            let mut v = Vec::new();
            for q in &e.props {
                let n = match q.kind {
                    Kind::Scalar(_) => 1,
                    Kind::List(..) => {
                        v.push(i64::from(out[at]));
                        at += 1;
                        out[at - 1] as usize
                    }
                };
                for _ in 0..n {
                    v.push(int_at(&out[at..at + 4], ScalarType::I32, big));
                    at += 4;
                }
            }
            assert_eq!(at, out.len());
            v
        };
        got.push(Some(ints));
        Ok(())
    });
    match failed {
        Some(e) => Err(e),
        None => r.map(|()| got),
    }
}

#[test]
fn remap_record_renumbers_edges_strips_and_grids() {
    use ScalarType::*;
    let s = |v: f64| TV::S(v);
    let l = |v: &[f64]| TV::L(v.to_vec());
    // 5 vertices; vertex 1 is removed: 0→0, 2→1, 3→2, 4→3.
    let map = [0, u64::MAX, 1, 2, 3];
    for format in [
        PlyFormat::Ascii,
        PlyFormat::BinaryLittleEndian,
        PlyFormat::BinaryBigEndian,
    ] {
        let elems = [
            TE {
                name: "vertex",
                props: vec![("x", TP::S(F32)), ("y", TP::S(F32)), ("z", TP::S(F32))],
                rows: (0..5).map(|i| vec![s(i as f64), s(0.0), s(0.0)]).collect(),
            },
            TE {
                name: "edge",
                props: vec![("vertex1", TP::S(I32)), ("vertex2", TP::S(I32))],
                rows: vec![
                    vec![s(0.0), s(2.0)],
                    vec![s(1.0), s(4.0)],
                    vec![s(4.0), s(3.0)],
                ],
            },
            TE {
                name: "tristrips",
                props: vec![("vertex_indices", TP::L(U8, I32))],
                rows: vec![
                    vec![l(&[0.0, 1.0, 2.0, 3.0, -1.0, 4.0, 3.0, 2.0])],
                    vec![l(&[1.0, 2.0, 3.0])],
                ],
            },
            TE {
                name: "range_grid",
                props: vec![("vertex_indices", TP::L(U8, I32))],
                rows: vec![vec![l(&[1.0])], vec![l(&[])], vec![l(&[3.0])]],
            },
        ];
        let f = file_with(&build(format, &elems));
        let p = PlyInput::open(&f.0).unwrap();
        assert_eq!(p.ref_elements().collect::<Vec<_>>(), [1, 2, 3]);
        let some = |v: &[i64]| Some(v.to_vec());
        // Edges: renumbered, the one that lost vertex 1 dropped.
        assert_eq!(
            remapped(&p, 1, &map).unwrap(),
            [some(&[0, 1]), None, some(&[3, 2])]
        );
        // Strips: split at the removed vertex, marks kept, none leading or doubled.
        assert_eq!(
            remapped(&p, 2, &map).unwrap(),
            [some(&[8, 0, -1, 1, 2, -1, 3, 2, 1]), some(&[2, 1, 2])]
        );
        // Grid cells: the removed vertex's cell becomes empty; none dropped.
        assert_eq!(
            remapped(&p, 3, &map).unwrap(),
            [some(&[0]), some(&[0]), some(&[1, 2])]
        );
        // Every reference is checked, also after one that lost its vertex.
        let bad = [TE {
            name: "edge",
            props: vec![("vertex1", TP::S(I32)), ("vertex2", TP::S(I32))],
            rows: vec![vec![s(1.0), s(9.0)]],
        }];
        let mut elems = elems;
        elems[1] = bad.into_iter().next().unwrap();
        let f = file_with(&build(format, &elems));
        let p = PlyInput::open(&f.0).unwrap();
        let err = remapped(&p, 1, &map).unwrap_err();
        assert_eq!(
            err,
            PlyError::Body("'vertex2' vertex index 9 out of range (5 vertices)".into())
        );
    }
}

fn mesh(face_first: bool) -> Vec<TE> {
    use ScalarType::*;
    let material = TE {
        name: "material",
        props: vec![("id", TP::S(U8)), ("chars", TP::L(U8, U8))],
        rows: vec![
            vec![TV::S(1.0), TV::L(vec![104.0, 105.0])],
            vec![TV::S(2.0), TV::L(vec![])],
        ],
    };
    let vertex = TE {
        name: "vertex",
        props: vec![
            ("x", TP::S(F32)),
            ("y", TP::S(F32)),
            ("z", TP::S(F32)),
            ("red", TP::S(U8)),
            ("green", TP::S(U8)),
            ("blue", TP::S(U8)),
        ],
        rows: (0..4)
            .map(|i| {
                let i = f64::from(i);
                vec![
                    TV::S(i),
                    TV::S(i * 0.5),
                    TV::S(-i),
                    TV::S(10.0 + i),
                    TV::S(20.0),
                    TV::S(255.0),
                ]
            })
            .collect(),
    };
    let face = TE {
        name: "face",
        props: vec![
            ("flags", TP::S(U8)),
            ("vertex_indices", TP::L(U32, I32)),
            ("texcoord", TP::L(U8, F32)),
        ],
        rows: vec![
            vec![TV::S(3.0), TV::L(vec![0.0, 1.0, 2.0]), TV::L(vec![0.5; 6])],
            vec![TV::S(0.0), TV::L(vec![1.0, 2.0, 3.0, 0.0]), TV::L(vec![])],
        ],
    };
    let edge = TE {
        name: "edge",
        props: vec![("vertex1", TP::S(I32)), ("vertex2", TP::S(I32))],
        rows: vec![vec![TV::S(0.0), TV::S(1.0)]],
    };
    if face_first {
        vec![face, material, vertex, edge]
    } else {
        vec![material, vertex, face, edge]
    }
}

fn mesh_records() -> Vec<u8> {
    let mut out = Vec::new();
    for i in 0..4u8 {
        let i = f32::from(i);
        for v in [i, i * 0.5, -i] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&[10 + i as u8, 20, 255]);
    }
    out
}

#[test]
fn faces_and_extra_elements() {
    for face_first in [false, true] {
        for format in FORMATS {
            let t = file_with(&build(format, &mesh(face_first)));
            let (p, recs, faces) = read_all(&t.0).unwrap();
            assert_eq!(p.comments, vec!["hand made".to_string()]);
            assert_eq!(p.record_len, 15);
            assert_eq!(recs, mesh_records(), "{format:?} face_first={face_first}");
            assert_eq!(faces, vec![vec![0, 1, 2], vec![1, 2, 3, 0]]);
            assert_eq!(p.xyz(&recs[15..30]), [1.0, 0.5, -1.0]);
        }
    }
}

#[test]
fn big_endian_doubles() {
    let mut b = b"ply\nformat binary_big_endian 1.0\nelement vertex 2\n\
        property double x\nproperty double y\nproperty double z\nproperty uchar red\n\
        end_header\n"
        .to_vec();
    let vals: [f64; 6] = [1234567.891, -0.000123, 1e300, 3.5, 2.25, -7.0];
    for (k, v) in vals.iter().enumerate() {
        b.extend_from_slice(&v.to_be_bytes());
        if k % 3 == 2 {
            b.push(200);
        }
    }
    let t = file_with(&b);
    let (p, recs, _) = read_all(&t.0).unwrap();
    assert_eq!(p.format, PlyFormat::BinaryBigEndian);
    assert_eq!(p.xyz(&recs[..25]), [1234567.891, -0.000123, 1e300]);
    assert_eq!(p.xyz(&recs[25..]), [3.5, 2.25, -7.0]);
    assert_eq!(recs[24], 200);
    assert_eq!(&recs[0..8], &1234567.891f64.to_le_bytes());
}

#[test]
fn ascii_layouts() {
    let s = b"ply\r\nformat ascii 1.0\r\nelement vertex 3\r\nproperty float x\r\n\
        property float y\r\nproperty float z\r\nproperty uchar red\r\nproperty int i\r\n\
        end_header\r\n  1\t2.5   3e1 7 -4\r\n\r\n\n0 0 -0.0 7.0 +5\r\n1 1 1 255 1e3";
    let t = file_with(s);
    let (p, recs, _) = read_all(&t.0).unwrap();
    assert_eq!(p.vertex_count, 3);
    assert_eq!(p.xyz(&recs[..17]), [1.0, 2.5, 30.0]);
    assert_eq!(recs[12], 7);
    assert_eq!(&recs[13..17], &(-4i32).to_le_bytes());
    assert_eq!(&recs[17 + 13..17 + 17], &5i32.to_le_bytes());
    assert_eq!(&recs[34 + 13..34 + 17], &1000i32.to_le_bytes());
    assert_eq!(recs[34 + 12], 255);
}

const HEAD: &str = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n\
    property float y\nproperty float z\nend_header\n";

fn has(e: &impl std::fmt::Display, want: &str) {
    let e = e.to_string();
    assert!(e.contains(want), "error {e:?} does not contain {want:?}");
}

/// Each failure has its kind (the header, an unsupported feature, a cut-off body, a
/// bad value, the system), and each kind its fault.
#[test]
fn errors_have_kinds() {
    let bad_value = format!("{HEAD}1 2 3\n1 2 x\n");
    let short = format!("{HEAD}1 2 3\n");
    let kind = |k: fn(String) -> PlyError| std::mem::discriminant(&k(String::new()));
    let cases: [(&[u8], _, Fault); 5] = [
        (b"", kind(PlyError::Header), Fault::Malformed),
        (
            b"ply\nformat ascii 2.0\n",
            kind(PlyError::Unsupported),
            Fault::Unsupported,
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\n",
            kind(PlyError::Truncated),
            Fault::Truncated,
        ),
        (
            short.as_bytes(),
            kind(PlyError::Truncated),
            Fault::Truncated,
        ),
        (bad_value.as_bytes(), kind(PlyError::Body), Fault::Malformed),
    ];
    for (bytes, want, fault) in cases {
        let e = err_of(bytes);
        let what = String::from_utf8_lossy(bytes);
        assert_eq!(std::mem::discriminant(&e), want, "{e:?} for {what:?}");
        assert_eq!(e.fault(), fault, "{e:?}");
    }
    let t = tmp("kinds");
    let missing = t.0.with_extension("missing");
    let e = PlyInput::open(&missing).unwrap_err();
    assert!(matches!(e, PlyError::Io(_)));
    assert_eq!(e.fault(), Fault::Unreadable);
}

#[test]
fn header_errors() {
    has(&err_of(b""), "not a PLY file: it is empty");
    has(
        &err_of(b"ply\nformat ascii 1.0\n"),
        "end_header missing: the file ends after header line 2",
    );
    has(
        &err_of(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n\x01\x02"),
        "line 4: end_header missing",
    );
    let body = "1 2 3\n4 5 6\n";
    for (head, want) in [
        ("plyx\n", "line 1: not a PLY file"),
        (
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty float y\nproperty float z\nend_header\n",
            "PLY has no x property",
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float z\nend_header\n",
            "PLY has no y property",
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nend_header\n",
            "PLY has no z property",
        ),
        (
            "ply\nformat binary_middle_endian 1.0\n",
            "line 2: unknown format 'binary_middle_endian'",
        ),
        ("ply\nformat ascii 2.0\n", "line 2: unsupported PLY version"),
        ("ply\nformat ascii\n", "line 2: malformed format line"),
        (
            "ply\nformat ascii 1.0\nformat ascii 1.0\n",
            "line 3: second format line",
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty float128 x\n",
            "line 4: unknown property type 'float128'",
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty list uchar int x\n",
            "line 4: vertex property 'x' is a list: unsupported",
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty list float int x\n",
            "line 4: list count type must be an integer type",
        ),
        (
            "ply\nformat ascii 1.0\nelement face 1\nproperty list uchar float vertex_indices\n",
            "line 4: face list 'vertex_indices' must have integer items",
        ),
        (
            "ply\nformat ascii 1.0\nproperty float x\n",
            "line 3: property before any element",
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float x\n",
            "line 5: duplicate property 'x'",
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex -2\n",
            "line 3: element count '-2'",
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 99999999999999999999999\n",
            "line 3: element count",
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex\n",
            "line 3: malformed element line",
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 1\nelement vertex 1\n",
            "line 4: duplicate element 'vertex'",
        ),
        (
            "ply\nformat ascii 1.0\nbanana\n",
            "line 3: unknown header keyword 'banana'",
        ),
        (
            "ply\nformat ascii 1.0\nbanana\tsplit\n",
            "line 3: unknown header keyword 'banana'",
        ),
        (
            "ply\nformat ascii 1.0\ncomment \u{e9}t\u{e9}\n\u{80}\n",
            "line 4: end_header missing",
        ),
        (
            "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n",
            "line 5: end_header missing",
        ),
        (
            "ply\nformat ascii 1.0\nelement face 0\nend_header\n",
            "PLY has no vertex element",
        ),
        (
            "ply\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
            "no format line",
        ),
    ] {
        let e = err_of(format!("{head}{body}").as_bytes());
        has(&e, want);
    }
}

#[test]
fn body_errors() {
    // Ascii: non-numeric value, wrong value count, short body, bad face index.
    has(
        &err_of(format!("{HEAD}1 2 3\n4 five 6\n").as_bytes()),
        "line 9 (vertex 1): property 'y': 'five' is not a number",
    );
    has(
        &err_of(format!("{HEAD}1 2 3 4\n4 5 6\n").as_bytes()),
        "line 8 (vertex 0): expected 3 values, found 4",
    );
    has(
        &err_of(format!("{HEAD}1 2\n4 5 6 7\n").as_bytes()),
        "line 8 (vertex 0): expected 3 values, found 2",
    );
    has(
        &err_of(format!("{HEAD}100000 2 3\n").as_bytes()),
        "vertex 1 of 2: file ends at byte 111 (line 8)",
    );
    has(
        &err_of(format!("{HEAD}1 2 3\n4 nan 6\n").as_bytes()),
        "vertex 1: coordinate is not finite",
    );
    has(
        &err_of(format!("{HEAD}1 2 3\n4 5 -inf\n").as_bytes()),
        "vertex 1: coordinate is not finite",
    );
    let red = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n\
        property float z\nproperty uchar red\nend_header\n";
    has(
        &err_of(format!("{red}1 2 3 256\n").as_bytes()),
        "256 is out of range for uchar",
    );
    has(
        &err_of(format!("{red}1 2 3 2.5\n").as_bytes()),
        "'2.5' is not an integer",
    );
    has(
        &err_of(format!("{red}1 2 3 \u{e9}\n").as_bytes()),
        "not a number",
    );
    has(&err_of(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 \xff\n"), "not text");
    let faces = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n\
        property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
        1 2 3\n4 5 6\n";
    has(
        &err_of(format!("{faces}3 0 1 2\n").as_bytes()),
        "line 12 (face 0): vertex index 2 out of range (2 vertices)",
    );
    has(
        &err_of(format!("{faces}3 0 1\n").as_bytes()),
        "fewer than 3 values",
    );
    has(
        &err_of(format!("{faces}2 0 1 1\n").as_bytes()),
        "extra values",
    );
    has(
        &err_of(format!("{faces}-1\n").as_bytes()),
        "count -1 is out of range",
    );
    has(&err_of(faces.as_bytes()), "body too short: element 'face'");
    has(
        &err_of(faces.replace("1 2 3", "100 200 300").as_bytes()),
        "face 0 of 1: file ends at byte",
    );

    // Binary: short body (exact vertex index), NaN coordinate, list element before.
    let bin = "ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\n\
        property float y\nproperty float z\nend_header\n";
    let mut b = bin.as_bytes().to_vec();
    b.extend(std::iter::repeat_n(0u8, 12 * 123 + 5));
    let len = b.len();
    has(
        &err_of(&b),
        &format!("vertex 123 of 1000: file ends at byte {len}"),
    );
    let mut b = bin.replace("1000", "3").into_bytes();
    for v in [1.0f32, 2.0, 3.0, 4.0, f32::NAN, 6.0, 7.0, 8.0, 9.0] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    has(&err_of(&b), "vertex 1: coordinate is not finite");
    let mut b = bin
        .replace("1000", "3")
        .replace("little", "big")
        .into_bytes();
    for v in [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, f32::INFINITY] {
        b.extend_from_slice(&v.to_be_bytes());
    }
    has(&err_of(&b), "vertex 2: coordinate is not finite");

    // A list element before the vertices, with a list running past the end.
    let mut b = b"ply\nformat binary_little_endian 1.0\nelement junk 2\n\
        property list uchar int stuff\nelement vertex 1\nproperty float x\n\
        property float y\nproperty float z\nend_header\n"
        .to_vec();
    b.push(1);
    b.extend_from_slice(&7i32.to_le_bytes());
    b.push(200);
    b.extend_from_slice(&[0u8; 12]);
    has(&err_of(&b), "junk 1 of 2: file ends at byte");
    // A negative list count in a binary face.
    let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n\
        property float y\nproperty float z\nelement face 1\n\
        property list char int vertex_indices\nend_header\n"
        .to_vec();
    b.extend_from_slice(&[0u8; 12]);
    b.push(0xff);
    b.extend_from_slice(&[0u8; 8]);
    has(&err_of(&b), "face 0 of 1: negative list count -1");
    // Binary face index out of range.
    let n = b.len();
    b[n - 9] = 1;
    b[n - 8] = 5;
    has(
        &err_of(&b),
        "face 0: vertex index 5 out of range (1 vertices)",
    );
}

#[test]
fn absurd_counts_fail_fast() {
    let start = std::time::Instant::now();
    for format in ["binary_little_endian", "binary_big_endian", "ascii"] {
        let mut b = format!(
            "ply\nformat {format} 1.0\nelement vertex 10000000000000\nproperty float x\n\
             property float y\nproperty float z\nend_header\n"
        )
        .into_bytes();
        b.extend(std::iter::repeat_n(b'1', 1000));
        let e = err_of(&b);
        if format == "ascii" {
            has(
                &e,
                "body too short: element 'vertex' declares 10000000000000",
            );
        } else {
            has(&e, "vertex 83 of 10000000000000: file ends at byte");
        }
        // Absurd counts in lists and other elements too.
        let b = format!(
            "ply\nformat {format} 1.0\nelement vertex 0\nproperty float x\n\
             property float y\nproperty float z\nelement face 18446744073709551615\n\
             property list uint int vertex_indices\nend_header\n"
        );
        has(&err_of(b.as_bytes()), "face");
    }
    let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\n\
        property float y\nproperty float z\nelement face 1\n\
        property list uint int vertex_indices\nend_header\n"
        .to_vec();
    b.extend_from_slice(&[0u8; 12]);
    b.extend_from_slice(&u32::MAX.to_le_bytes());
    has(&err_of(&b), "face 0 of 1: file ends at byte");
    let b = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n\
        property float y\nproperty float z\nelement face 1\n\
        property list uint int vertex_indices\nend_header\n0 0 0\n4000000000 0\n";
    has(&err_of(b), "fewer than 4000000000 values");
    assert!(start.elapsed().as_secs_f64() < 1.0);
}

#[test]
fn writer_errors() {
    let props = layout(&[
        ("x", ScalarType::F32),
        ("y", ScalarType::F32),
        ("z", ScalarType::F32),
    ]);
    let t = tmp("w");
    let mut w = PlyWriter::create(&t.0, PlyFormat::BinaryLittleEndian, &props, 2, 1, &[]).unwrap();
    assert!(w.write_vertex(&[0u8; 11]).is_err());
    w.write_vertex(&[0u8; 12]).unwrap();
    assert!(w.write_face(&[0]).is_err());
    w.write_vertex(&[0u8; 12]).unwrap();
    assert!(w.write_vertex(&[0u8; 12]).is_err());
    assert!(w.write_face(&[0, 2]).is_err());
    assert!(w.write_face(&vec![0; 256]).is_err());
    w.write_face(&[0, 1, 1]).unwrap();
    assert!(w.write_face(&[0]).is_err());
    w.finish().unwrap();
    let w = PlyWriter::create(&t.0, PlyFormat::Ascii, &props, 2, 0, &[]).unwrap();
    has(&w.finish().unwrap_err(), "wrote 0 vertices, 2 declared");
    let mut bad = props.clone();
    bad[1].offset = 8;
    assert!(PlyWriter::create(&t.0, PlyFormat::Ascii, &bad, 0, 0, &[]).is_err());
    bad[1] = Property {
        name: "x".into(),
        ty: ScalarType::F32,
        offset: 4,
    };
    assert!(PlyWriter::create(&t.0, PlyFormat::Ascii, &bad, 0, 0, &[]).is_err());
    assert!(PlyWriter::create(&t.0, PlyFormat::Ascii, &props, 0, 0, &["a\nb".into()]).is_err());
}

/// Truncations and byte flips of valid files never panic.
#[test]
fn damaged_files_never_panic() {
    for format in FORMATS {
        let good = build(format, &mesh(true));
        let mut rng = Rng(12345);
        for cut in 0..good.len() {
            let t = file_with(&good[..cut]);
            let _ = read_all(&t.0);
        }
        for _ in 0..3000 {
            let mut b = good.clone();
            for _ in 0..1 + rng.next() % 3 {
                let i = (rng.next() % b.len() as u64) as usize;
                b[i] = match rng.next() % 3 {
                    0 => rng.next() as u8,
                    1 => b"0123456789 \n-."[(rng.next() % 14) as usize],
                    _ => b[i] ^ (1 << (rng.next() % 8)),
                };
            }
            let t = file_with(&b);
            let _ = read_all(&t.0);
        }
    }
}

/// Reading speed (run with `--ignored --nocapture`).
#[test]
#[ignore]
fn throughput() {
    use ScalarType::*;
    let props = layout(&[
        ("x", F64),
        ("y", F64),
        ("z", F64),
        ("red", U8),
        ("green", U8),
        ("blue", U8),
    ]);
    let n = 4_000_000;
    let recs = records(&props, n, 3);
    for format in FORMATS {
        let t = tmp("speed");
        write_file(&t.0, format, &props, &recs, &[], &[], &[]);
        let size = std::fs::metadata(&t.0).unwrap().len() as f64;
        let p = PlyInput::open(&t.0).unwrap();
        let start = std::time::Instant::now();
        let mut sum = 0.0;
        p.for_each_block(|_, b| {
            for r in b.chunks_exact(p.record_len) {
                sum += p.xyz(r)[0];
            }
            Ok(())
        })
        .unwrap();
        let s = start.elapsed().as_secs_f64();
        println!("{format:?}: {:.0} MB/s ({:.2} s, {sum})", size / s / 1e6, s);
    }
}
