//! Determinism as a property: for random clouds (duplicates, quantised ties, dense
//! clusters, far outliers, sparse and dense parts), the output bytes are the same for
//! repeated runs, for 1, 2 and 8 threads, and for any chunk size down to a few dozen
//! points, for the shift method, SOR and radius.

mod common;
use common::*;
use proptest::prelude::*;

/// A random cloud from `seed`: a bumpy surface, some exact duplicates, a dense cluster,
/// a few far outliers, optionally snapped to a coarse grid so that many distances tie.
fn cloud(seed: u64, n: usize, dup_frac: f64, coarse: bool) -> Vec<[f64; 3]> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut r = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut pts: Vec<[f64; 3]> = Vec::with_capacity(n + n / 2);
    let dense = 0.3 + 0.6 * r();
    for _ in 0..n {
        let (x, y) = if r() < dense {
            (r() * 10.0, r() * 10.0)
        } else {
            (10.0 + r() * 30.0, r() * 10.0) // sparser part beside the dense one
        };
        let z = 0.3 * (x * 0.7).sin() * (y * 0.4).cos() + 0.02 * (r() - 0.5);
        pts.push([x, y, z]);
    }
    for _ in 0..n / 50 {
        let c = [r() * 40.0, r() * 10.0, 1.0 + r()];
        for _ in 0..8 {
            pts.push([c[0] + 0.01 * r(), c[1] + 0.01 * r(), c[2] + 0.01 * r()]);
        }
    }
    for _ in 0..3 {
        pts.push([r() * 400.0 - 200.0, r() * 400.0 - 200.0, 50.0 + r() * 100.0]);
    }
    let dups = (pts.len() as f64 * dup_frac) as usize;
    for _ in 0..dups {
        let i = (r() * pts.len() as f64) as usize % pts.len();
        let times = 1 + (r() * 9.0) as usize;
        for _ in 0..times {
            pts.push(pts[i]);
        }
    }
    if coarse {
        for p in &mut pts {
            *p = p.map(|v| (v / 0.05).round() * 0.05);
        }
    }
    // Shuffle, so record order says nothing about position.
    for i in (1..pts.len()).rev() {
        let j = (r() * (i + 1) as f64) as usize % (i + 1);
        pts.swap(i, j);
    }
    pts
}

fn method_args(m: u8) -> Vec<&'static str> {
    match m {
        0 => vec!["--method", "shift"],
        1 => vec![
            "--method",
            "shift",
            "--k",
            "6",
            "--passes",
            "2",
            "--iterations",
            "3",
        ],
        2 => vec!["--method", "sor", "--k", "8", "--passes", "2"],
        _ => vec![
            "--method",
            "radius",
            "--radius",
            "0.4",
            "--min-neighbours",
            "3",
        ],
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn same_bytes_for_any_threads_and_chunks(
        seed in any::<u64>(),
        n in 300usize..2500,
        dup_frac in 0.0f64..0.2,
        coarse in any::<bool>(),
        m in 0u8..4,
        cp1 in 64usize..400,
        cp2 in 400usize..3000,
    ) {
        let dir = TempDir::new(&format!("det-{seed:x}"));
        let input = dir.join("in.las");
        write_las(&input, &cloud(seed, n, dup_frac, coarse), None, None);
        let margs = method_args(m);
        let run_to = |name: &str, extra: &[&str]| -> Vec<u8> {
            let out = dir.join(name);
            let (i, o) = (input.to_str().unwrap(), out.to_str().unwrap());
            let args = [&["denoise", i, "-o", o, "--quiet", "--mode", "classify"], margs.as_slice(), extra].concat();
            ok(&args);
            std::fs::read(&out).unwrap()
        };
        let reference = run_to("ref.las", &["--threads", "1", "--chunk-points", "100000000"]);
        let (cp1, cp2) = (cp1.to_string(), cp2.to_string());
        for (name, extra) in [
            ("again.las", vec!["--threads", "1", "--chunk-points", "100000000"]),
            ("t2.las", vec!["--threads", "2", "--chunk-points", cp1.as_str()]),
            ("t8.las", vec!["--threads", "8", "--chunk-points", cp2.as_str()]),
            ("default.las", vec![]),
        ] {
            let got = run_to(name, &extra);
            prop_assert!(got == reference, "{margs:?} {extra:?} differs (seed {seed}, n {n})");
        }
    }
}
