//! Integration tests: the binary on real and generated files.

mod common;

use common::*;
use pointsieve::io::las::{LasInput, LasWriter};
use std::collections::BTreeSet;
use std::path::Path;

fn gps_times(path: &Path) -> BTreeSet<u64> {
    let (_, recs) = records(path);
    recs.iter()
        .map(|r| f64::from_le_bytes(r[20..28].try_into().unwrap()).to_bits())
        .collect()
}

/// Kept records are byte-identical, classify changes only the class, the header is right.
fn check_real_file(name: &str) {
    let t = TempDir::new(&format!("real-{name}"));
    let input = data(name);
    let cls = t.join("cls.las");
    let rem = t.join("rem.las");
    let inp = input.to_str().unwrap();
    ok(&[
        "denoise",
        inp,
        "-o",
        cls.to_str().unwrap(),
        "--mode",
        "classify",
        "--class",
        "31",
        "-q",
    ]);
    ok(&["denoise", inp, "-o", rem.to_str().unwrap(), "-q"]);
    let (src, in_recs) = records(&input);
    let (cf, cls_recs) = records(&cls);
    let (rf, rem_recs) = records(&rem);
    let f = src.header.format;
    assert_eq!(cls_recs.len(), in_recs.len());
    let mut removed = vec![false; in_recs.len()];
    for (i, (a, b)) in in_recs.iter().zip(&cls_recs).enumerate() {
        if a != b {
            removed[i] = true;
            assert_eq!(f.class(b), 31);
            let mut a2 = a.clone();
            f.set_class(&mut a2, 31);
            assert_eq!(&a2, b, "classify changed more than the class of record {i}");
        }
    }
    let n_removed = removed.iter().filter(|&&r| r).count();
    assert!(
        n_removed > 0 && n_removed < in_recs.len() / 4,
        "{name}: removed {n_removed}"
    );
    let kept: Vec<&Vec<u8>> = in_recs
        .iter()
        .zip(&removed)
        .filter(|(_, r)| !**r)
        .map(|(a, _)| a)
        .collect();
    assert_eq!(rem_recs.len(), kept.len());
    for (a, b) in kept.iter().zip(&rem_recs) {
        assert_eq!(*a, b, "kept record not byte-identical");
    }
    // Header: counts, counts by return, bounds, scale, offset, VLRs.
    for (out, recs) in [(&rf, &rem_recs), (&cf, &cls_recs)] {
        let h = &out.header;
        assert!(!h.compressed);
        assert_eq!(h.count, recs.len() as u64);
        assert_eq!(h.scale, src.header.scale);
        assert_eq!(h.offset, src.header.offset);
        assert_eq!(h.format, src.header.format);
        let mut by_ret = [0u64; 5];
        let mut lo = [i32::MAX; 3];
        let mut hi = [i32::MIN; 3];
        for r in recs.iter() {
            let rn = f.return_number(r) as usize;
            if (1..=5).contains(&rn) {
                by_ret[rn - 1] += 1;
            }
            let v = f.xyz(r);
            for a in 0..3 {
                lo[a] = lo[a].min(v[a]);
                hi[a] = hi[a].max(v[a]);
            }
        }
        assert_eq!(&h.by_return[..5], &by_ret[..]);
        for a in 0..3 {
            assert_eq!(h.bounds.0[a], lo[a] as f64 * h.scale[a] + h.offset[a]);
            assert_eq!(h.bounds.1[a], hi[a] as f64 * h.scale[a] + h.offset[a]);
        }
        let want: Vec<&Vec<u8>> = src
            .vlrs
            .iter()
            .filter(|v| v.user_id != "laszip encoded")
            .map(|v| &v.raw)
            .collect();
        let got: Vec<&Vec<u8>> = out.vlrs.iter().map(|v| &v.raw).collect();
        assert_eq!(got, want, "VLRs changed");
    }
    // An independent reader (the las crate) opens the output and agrees.
    let mut reader = las::Reader::from_path(&rem).expect("las crate opens output");
    assert_eq!(reader.header().number_of_points(), rem_recs.len() as u64);
    let data = reader.read_all().expect("las crate reads points");
    let pts: Vec<las::Point> = data
        .points()
        .collect::<Result<_, _>>()
        .expect("las crate decodes points");
    assert_eq!(pts.len(), rem_recs.len());
    for (p, r) in pts.iter().zip(&rem_recs).step_by(97) {
        let v = f.xyz(r);
        let sx = src.header.scale[0] * v[0] as f64 + src.header.offset[0];
        assert!((p.x - sx).abs() < 1e-9);
        assert_eq!(u8::from(p.classification), f.class(r));
    }
}

#[test]
fn real_norway_output_is_faithful() {
    check_real_file("norway_class7.laz");
}

#[test]
fn real_autzen_output_is_faithful() {
    check_real_file("autzen_trim.laz");
}

fn denoise_bytes(input: &[&Path], out: &Path, extra: &[&str]) -> Vec<u8> {
    denoised(input, out, &[&["-q"], extra].concat());
    std::fs::read(out).unwrap()
}

/// The central property: output bytes do not depend on chunking or threads.
#[test]
fn chunked_equals_in_core_for_every_method() {
    let t = TempDir::new("oracle");
    let scene = synth(&t, "scene", 20_000, 3);
    let norway = data("norway_class7.laz");
    let out = t.join("o.las");
    for (input, methods) in [
        (
            &scene,
            vec![
                vec!["--method", "shift"],
                vec!["--method", "shift", "--threshold", "paper"],
                vec!["--method", "sor", "--k", "16"],
                vec![
                    "--method",
                    "radius",
                    "--radius",
                    "1.5",
                    "--min-neighbours",
                    "3",
                ],
            ],
        ),
        (
            &norway,
            vec![
                vec!["--method", "shift"],
                vec![
                    "--method",
                    "shift",
                    "--smoother",
                    "laplacian",
                    "--shift",
                    "full",
                ],
            ],
        ),
    ] {
        for m in methods {
            let reference = denoise_bytes(
                &[input],
                &out,
                &[m.as_slice(), &["--threads", "1"]].concat(),
            );
            for (cp, th) in [("700", "1"), ("1500", "2"), ("4321", "8"), ("64", "2")] {
                let got = denoise_bytes(
                    &[input],
                    &out,
                    &[m.as_slice(), &["--chunk-points", cp, "--threads", th]].concat(),
                );
                assert!(
                    got == reference,
                    "{m:?} differs with --chunk-points {cp} --threads {th}"
                );
            }
        }
    }
}

/// A dense patch beside a sparse one and far outliers: many chunks cannot certify their
/// k-NN from the halo, and the result must still equal the in-core one.
#[test]
fn certification_with_sparse_regions_and_far_outliers() {
    let t = TempDir::new("cert");
    let mut r = Lcg(99);
    let mut pts = Vec::new();
    for _ in 0..6000 {
        pts.push([r.next() * 20.0, r.next() * 20.0, r.next() * 0.05]);
    }
    for _ in 0..300 {
        pts.push([20.0 + r.next() * 60.0, r.next() * 20.0, r.next() * 0.05]);
    }
    pts.push([10.0, 10.0, 40.0]);
    pts.push([200.0, 10.0, 0.0]);
    pts.push([200.5, 10.0, 0.3]);
    pts.push([-50.0, -50.0, 5.0]);
    let input = t.join("cert.las");
    write_las(&input, &pts, None, None);
    let out = t.join("o.las");
    for m in [vec!["--method", "shift"], vec!["--method", "sor"]] {
        let reference = denoise_bytes(&[&input], &out, &m);
        for cp in ["300", "1000", "2500"] {
            let got = denoise_bytes(
                &[&input],
                &out,
                &[m.as_slice(), &["--chunk-points", cp]].concat(),
            );
            assert!(got == reference, "{m:?} --chunk-points {cp} differs");
        }
        let (_, kept) = records(&out);
        assert!(kept.len() < pts.len());
    }
}

/// Several tiles are one cloud: the kept points are those of the merged file.
#[test]
fn tiles_give_the_same_kept_points_as_one_file() {
    let t = TempDir::new("tiles");
    let scene = synth(&t, "scene", 16_000, 5);
    let single = t.join("single.las");
    denoise_bytes(&[&scene], &single, &[]);
    let kept_single = gps_times(&single);
    let (src, recs) = records(&scene);
    let f = src.header.format;
    let xs: Vec<i32> = recs.iter().map(|r| f.xyz(r)[0]).collect();
    let ys: Vec<i32> = recs.iter().map(|r| f.xyz(r)[1]).collect();
    let mut sx = xs.clone();
    sx.sort();
    let mut sy = ys.clone();
    sy.sort();
    let qx = |q: usize| sx[sx.len() * q / 4];
    let split_x = |r: usize| (1..4).filter(|&q| xs[r] >= qx(q)).count();
    let split_grid =
        |r: usize| (xs[r] >= sx[sx.len() / 2]) as usize * 2 + (ys[r] >= sy[sy.len() / 2]) as usize;
    for (name, tile_of) in [
        ("x", &split_x as &dyn Fn(usize) -> usize),
        ("grid", &split_grid),
    ] {
        let dir = t.join(&format!("tiles-{name}"));
        let out = t.join(&format!("out-{name}"));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::create_dir_all(&out).unwrap();
        let mut paths = Vec::new();
        for tile in 0..4 {
            let sel: Vec<Vec<u8>> = (0..recs.len())
                .filter(|&r| tile_of(r) == tile)
                .map(|r| recs[r].clone())
                .collect();
            let p = dir.join(format!("tile{tile}.las"));
            write_records(&p, &src, &sel);
            paths.push(p);
        }
        let mut args = vec!["denoise".to_string()];
        args.extend(paths.iter().map(|p| p.to_str().unwrap().to_string()));
        args.extend([
            "-o".into(),
            out.to_str().unwrap().into(),
            "-q".into(),
            "--chunk-points".into(),
            "3000".into(),
        ]);
        let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
        ok(&a);
        let mut kept = BTreeSet::new();
        for tile in 0..4 {
            kept.extend(gps_times(&out.join(format!("tile{tile}.las"))));
        }
        assert_eq!(kept.len(), kept_single.len(), "tiling by {name}");
        assert!(kept == kept_single, "tiling by {name} keeps other points");
    }
}

/// Uncompressed LAS is binned from its memory-mapped records, LAZ (and any mix of
/// tiles with a LAZ among them) from ingest's copy of the coordinates: the two paths
/// decide the same points, for one file and for tiles of both kinds.
#[test]
fn mapped_las_and_copied_laz_decide_alike() {
    let t = TempDir::new("mapped-bin");
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let las = synth(&t, "scene", 12_000, 9);
    let (src, recs) = records(&las);
    let laz_of = |path: &Path, recs: &[Vec<u8>]| {
        let mut w = LasWriter::create(path, &src, true, &pointsieve::io::Temps::new()).unwrap();
        for r in recs {
            w.write(r).unwrap();
        }
        w.finish().unwrap().commit().unwrap();
    };
    let laz = t.join("scene.laz");
    laz_of(&laz, &recs);
    assert_eq!(records(&laz).1, recs, "the LAZ copy holds other records");
    let half = recs.len() / 2;
    let (a, b, b_laz) = (t.join("a.las"), t.join("b.las"), t.join("b.laz"));
    write_records(&a, &src, &recs[..half]);
    write_records(&b, &src, &recs[half..]);
    laz_of(&b_laz, &recs[half..]);
    for m in [&[][..], &["--method", "sor"][..]] {
        let kept = |inputs: &[&Path], name: &str| {
            let out = t.join(name);
            std::fs::create_dir_all(&out).unwrap();
            let mut args = vec!["denoise".to_string()];
            args.extend(inputs.iter().map(|p| s(p)));
            args.extend([
                "-o".into(),
                s(&out),
                "-q".into(),
                "--chunk-points".into(),
                "2000".into(),
            ]);
            args.extend(m.iter().map(|a| a.to_string()));
            ok(&args.iter().map(|a| a.as_str()).collect::<Vec<_>>());
            let mut k = BTreeSet::new();
            for p in inputs {
                let stem = p.file_stem().unwrap().to_str().unwrap();
                let ext = p.extension().unwrap().to_str().unwrap();
                k.extend(gps_times(&out.join(format!("{stem}.{ext}"))));
            }
            k
        };
        let one_las = kept(&[&las], "o1");
        assert!(one_las.len() < recs.len(), "{m:?}: nothing removed");
        assert!(one_las == kept(&[&laz], "o2"), "{m:?}: LAS and LAZ differ");
        assert!(
            one_las == kept(&[&a, &b], "o3"),
            "{m:?}: two LAS tiles differ"
        );
        assert!(
            one_las == kept(&[&a, &b_laz], "o4"),
            "{m:?}: LAS + LAZ tiles differ"
        );
    }
}

/// Precision and recall of the default run (the adaptive rule) and of the paper's rule
/// on generated clouds stay above floors (measured values at the time of writing, in
/// the comments, minus a margin).
#[test]
fn generated_clouds_meet_quality_floors() {
    let t = TempDir::new("quality");
    for (kind, n, rule, min_p, min_r) in [
        ("plane", 40_000, "adaptive", 0.95, 0.58), // 0.994, 0.633
        ("cylinder", 10_000, "adaptive", 0.95, 0.80), // 1.000, 0.850
        ("scene", 60_000, "adaptive", 0.70, 0.55), // 0.756, 0.601
        ("plane", 40_000, "paper", 0.85, 0.70),
        ("cylinder", 10_000, "paper", 0.55, 0.90),
        ("scene", 60_000, "paper", 0.40, 0.68),
    ] {
        let input = synth(&t, kind, n, 1);
        let rep = t.join("r.json");
        let out = t.join("o.las");
        ok(&[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "-q",
            "--truth-class",
            "7",
            "--threshold",
            rule,
            "--report",
            rep.to_str().unwrap(),
        ]);
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&rep).unwrap()).unwrap();
        let p = r["truth"]["overall"]["precision"].as_f64().unwrap();
        let rc = r["truth"]["overall"]["recall"].as_f64().unwrap();
        assert!(
            p >= min_p && rc >= min_r,
            "{kind} ({rule}): precision {p:.3} recall {rc:.3}"
        );
        // The report agrees with the output: kept + removed = input.
        let removed = r["removed"].as_u64().unwrap();
        let (_, kept) = records(&out);
        assert_eq!(kept.len() as u64 + removed, n as u64);
        let per_pass: u64 = r["passes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["removed"].as_u64().unwrap())
            .sum();
        assert_eq!(per_pass, removed);
    }
}

#[test]
fn degenerate_clouds_finish_quickly_with_nothing_removed() {
    let t = TempDir::new("degenerate");
    let line: Vec<[f64; 3]> = (0..500)
        .map(|i| [i as f64 * 0.1, 2.0 * i as f64 * 0.1, 0.0])
        .collect();
    let mut dup10 = Vec::new();
    let mut r = Lcg(5);
    for _ in 0..300 {
        let p = [r.next() * 10.0, r.next() * 10.0, 0.0];
        for _ in 0..10 {
            dup10.push(p);
        }
    }
    let cases: Vec<(&str, Vec<[f64; 3]>, bool)> = vec![
        ("empty", vec![], true),
        (
            "few",
            vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [5.0, 5.0, 5.0],
            ],
            true,
        ),
        ("identical", vec![[3.0, 4.0, 5.0]; 20_000], true),
        ("collinear", line, false),
        ("dup10", dup10, false),
    ];
    for (name, pts, expect_warning) in cases {
        let input = t.join(&format!("{name}.las"));
        write_las(&input, &pts, None, None);
        let out = t.join(&format!("{name}-out.las"));
        let start = std::time::Instant::now();
        let o = run(&[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{name}: {err}");
        assert!(
            start.elapsed().as_secs() < 20,
            "{name} took {:?}",
            start.elapsed()
        );
        if expect_warning {
            assert!(err.contains("warning"), "{name}: no warning in {err}");
        }
        if name != "collinear" {
            let (h, recs) = records(&out);
            assert_eq!(recs.len(), pts.len(), "{name}: nothing may be removed");
            assert_eq!(h.header.count, pts.len() as u64);
        }
    }
}

#[test]
fn smooth_mode_moves_points_and_keeps_all() {
    let t = TempDir::new("smooth");
    let input = synth(&t, "cylinder", 5000, 2);
    let out = t.join("s.las");
    ok(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--mode",
        "smooth",
        "-q",
    ]);
    let (src, a) = records(&input);
    let (_, b) = records(&out);
    assert_eq!(a.len(), b.len());
    let f = src.header.format;
    let moved = a
        .iter()
        .zip(&b)
        .filter(|(x, y)| f.xyz(x) != f.xyz(y))
        .count();
    assert!(moved > a.len() / 2, "only {moved} points moved");
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x[12..], y[12..], "smooth changes only coordinates");
    }
}

#[test]
fn ignored_classes_take_no_part_and_are_written_unchanged() {
    let t = TempDir::new("ignore");
    let input = synth(&t, "plane", 10_000, 4);
    let out = t.join("o.las");
    // Ignore the noise class itself: nothing labelled 7 may be removed.
    ok(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "-q",
        "--ignore-class",
        "7",
    ]);
    let (src, a) = records(&input);
    let (_, b) = records(&out);
    let f = src.header.format;
    let sevens_in = a.iter().filter(|r| f.class(r) == 7).count();
    let sevens_out = b.iter().filter(|r| f.class(r) == 7).count();
    assert_eq!(sevens_in, sevens_out);
}

#[test]
fn bad_usage_exits_2_and_names_the_problem() {
    let t = TempDir::new("usage");
    let input = synth(&t, "plane", 2000, 1);
    let inp = input.to_str().unwrap();
    let out = t.join("o.las");
    let o = out.to_str().unwrap();
    for (args, needle) in [
        (vec!["denoise", inp, "-o", o, "--k", "0"], "--k"),
        (vec!["denoise", inp, "-o", o, "--lambda", "1.5"], "--lambda"),
        (vec!["denoise", inp, "-o", o, "--mu", "-0.2"], "--mu"),
        (vec!["denoise", inp, "-o", o, "--sigma", "-1"], "--sigma"),
        (vec!["denoise", inp, "-o", o, "--passes", "0"], "--passes"),
        (vec!["denoise", inp, "-o", o, "--bogus"], "--bogus"),
        (vec!["denoise", inp, "-o", inp], "overwrite"),
        (
            vec!["denoise", "/nonexistent/in.las", "-o", o],
            "/nonexistent/in.las",
        ),
        (
            vec!["denoise", inp, "-o", "/nonexistent/dir/o.las"],
            "does not exist",
        ),
    ] {
        refused(&run(&args), &[needle]);
        assert!(!out.exists(), "{args:?} left an output");
    }
    // Input untouched after the refused overwrite.
    assert!(LasInput::open(&input).is_ok());
    let leftovers: Vec<_> = std::fs::read_dir(&t.0)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

/// laspy (an independent implementation) reads our outputs with the right facts.
#[test]
fn laspy_reads_the_outputs() {
    let python = match std::env::var("POINTSIEVE_PYTHON") {
        Ok(p) => p,
        Err(_) => {
            assert!(
                std::env::var("POINTSIEVE_REQUIRE_LASPY").is_err(),
                "POINTSIEVE_REQUIRE_LASPY set but POINTSIEVE_PYTHON is not"
            );
            eprintln!("skipping: set POINTSIEVE_PYTHON to a python with laspy (.ci/run does)");
            return;
        }
    };
    let t = TempDir::new("laspy");
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/laspy_check.py");
    for (name, mode) in [
        ("norway_class7.laz", "remove"),
        ("autzen_trim.laz", "classify"),
    ] {
        let out = t.join(&format!("{name}.{mode}.las"));
        ok(&[
            "denoise",
            data(name).to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--mode",
            mode,
            "--class",
            "31",
            "-q",
        ]);
        let o = std::process::Command::new(&python)
            .arg(&script)
            .arg(&out)
            .output()
            .expect("run python");
        assert!(
            o.status.success(),
            "laspy failed on {name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let (ours, recs) = records(&out);
        assert_eq!(v["points"].as_u64().unwrap(), recs.len() as u64);
        assert_eq!(v["len"].as_u64().unwrap(), recs.len() as u64);
        assert_eq!(v["format"].as_u64().unwrap(), ours.header.format.0 as u64);
        for a in 0..3 {
            assert_eq!(v["scales"][a].as_f64().unwrap(), ours.header.scale[a]);
            assert_eq!(v["offsets"][a].as_f64().unwrap(), ours.header.offset[a]);
            let (lo, hi) = (
                v["mins"][a].as_f64().unwrap(),
                v["maxs"][a].as_f64().unwrap(),
            );
            assert!(
                (lo - v["data_mins"][a].as_f64().unwrap()).abs() < 1e-6,
                "header min is the data min"
            );
            assert!(
                (hi - v["data_maxs"][a].as_f64().unwrap()).abs() < 1e-6,
                "header max is the data max"
            );
        }
        if mode == "classify" {
            let n31 = v["classes"]["31"].as_u64().unwrap_or(0);
            assert!(n31 > 0, "laspy sees the classified points");
        }
    }
}

/// `info` shows the right counts and CRS of the real files.
#[test]
fn info_shows_counts_and_crs() {
    for (name, points, crs, classes) in [
        ("norway_class7.laz", "points: 5658", "EPSG:25832", "7: 30"),
        (
            "autzen_trim.laz",
            "points: 110000",
            "NAD_1983_HARN_Lambert_Conformal_Conic",
            "2: 26107",
        ),
    ] {
        let o = ok(&["info", data(name).to_str().unwrap()]);
        let s = String::from_utf8_lossy(&o.stdout);
        assert!(
            s.contains(points) && s.contains(crs) && s.contains(classes),
            "{name}: {s}"
        );
    }
}

/// The SVG plot holds, for each pass, the histogram bars, the Gaussian curve and the threshold.
#[test]
fn plot_has_histogram_curve_and_threshold_per_pass() {
    let t = TempDir::new("plot");
    let svg = t.join("p.svg");
    let out = t.join("o.las");
    let rep = t.join("r.json");
    ok(&[
        "denoise",
        data("norway_class7.laz").to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "-q",
        "--plot",
        svg.to_str().unwrap(),
        "--report",
        rep.to_str().unwrap(),
    ]);
    let s = std::fs::read_to_string(&svg).unwrap();
    assert!(
        s.starts_with("<svg") && s.trim_end().ends_with("</svg>"),
        "well-formed SVG"
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&rep).unwrap()).unwrap();
    // The cluster pass judges components, not scores: it has no histogram.
    let passes: Vec<&serde_json::Value> = r["passes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| !p["histogram"].is_null())
        .collect();
    assert!(passes.len() >= 2);
    assert_eq!(s.matches("fitted Gaussian").count(), passes.len());
    assert_eq!(s.matches("threshold T =").count(), passes.len());
    for p in &passes {
        assert!(
            s.contains(&format!("pass {} (", p["pass"])),
            "caption of pass {}",
            p["pass"]
        );
        let bars = p["histogram"]["counts"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| c.as_u64().unwrap() > 0)
            .count();
        assert!(bars > 10);
    }
    assert!(
        s.matches("<rect").count() > passes.len() * 10,
        "histogram bars drawn"
    );
    assert!(
        s.matches("<polyline").count() >= 2 * passes.len(),
        "curve and threshold lines drawn"
    );
}

#[test]
fn stdout_output_is_the_same_las() {
    let t = TempDir::new("stdout");
    let input = data("norway_class7.laz");
    let file = t.join("f.las");
    ok(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        file.to_str().unwrap(),
        "-q",
    ]);
    let o = ok(&["denoise", input.to_str().unwrap(), "-o", "-", "-q"]);
    assert!(
        o.stdout == std::fs::read(&file).unwrap(),
        "stdout LAS equals file LAS"
    );
}

/// SIGINT and SIGTERM mid-run: exit 1, a message, no output and no temporary file left.
#[test]
fn interrupted_runs_leave_nothing_behind() {
    let t = TempDir::new("sigint");
    let input = synth(&t, "scene", 400_000, 9);
    for sig in ["INT", "TERM"] {
        let outdir = t.join(&format!("out-{sig}"));
        std::fs::create_dir_all(&outdir).unwrap();
        let out = outdir.join("o.las");
        let mut child = bin()
            .args([
                "denoise",
                input.to_str().unwrap(),
                "-o",
                out.to_str().unwrap(),
                "--threads",
                "1",
            ])
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(400));
        let _ = std::process::Command::new("kill")
            .args([&format!("-{sig}"), &child.id().to_string()])
            .status();
        let start = std::time::Instant::now();
        let status = child.wait().unwrap();
        assert!(
            start.elapsed().as_secs() < 30,
            "{sig}: did not stop promptly"
        );
        assert!(
            !status.success(),
            "{sig}: the run (several seconds) finished before the signal"
        );
        assert_interrupted_cleanly(&mut child, status, &outdir, sig);
    }
}

/// `--threads 1` means one worker: besides it, only the main thread, the Ctrl-C
/// handler and the chunk loader may exist. (Regression: the loader built each chunk's
/// index with a parallel sort, which started rayon's global pool of one thread per core
/// outside the run's pool.)
#[test]
fn threads_flag_bounds_the_threads() {
    let t = TempDir::new("threads");
    let input = synth(&t, "scene", 400_000, 5);
    let out = t.join("o.las");
    let mut child = bin()
        .args([
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "-q",
            "--method",
            "sor",
            "--passes",
            "3",
            "--chunk-points",
            "5000",
            "--threads",
            "1",
        ])
        .spawn()
        .unwrap();
    let tasks = format!("/proc/{}/task", child.id());
    let (mut most, mut samples) = (0, 0);
    while child.try_wait().unwrap().is_none() {
        if let Ok(d) = std::fs::read_dir(&tasks) {
            most = most.max(d.count());
            samples += 1;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    assert!(child.wait().unwrap().success());
    assert!(
        samples >= 20,
        "the run ended before it could be watched ({samples} samples)"
    );
    assert!(most <= 4, "{most} threads with --threads 1");
}

/// The removed set equals that of an independent implementation of the paper's method
/// (`docs/method.md`; `benches/reference/sieve_ref.py`, numpy + scipy) on a real tile.
#[test]
fn independent_reference_implementation_agrees() {
    let Ok(python) = std::env::var("POINTSIEVE_PYTHON") else {
        assert!(std::env::var("POINTSIEVE_REQUIRE_LASPY").is_err());
        eprintln!(
            "skipping: set POINTSIEVE_PYTHON to a python with numpy, scipy and laspy (.ci/run does)"
        );
        return;
    };
    let t = TempDir::new("reference");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let input = data("norway_class7.laz");
    let mask = t.join("ref.npy");
    let stats = t.join("ref.json");
    let o = std::process::Command::new(&python)
        .arg(root.join("benches/reference/sieve_ref.py"))
        .arg(&input)
        .arg("--out-mask")
        .arg(&mask)
        .arg("--stats-json")
        .arg(&stats)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "reference failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = std::process::Command::new(&python)
        .args(["-c", "import sys, numpy as np; m = np.load(sys.argv[1]); print(','.join(str(i) for i in np.nonzero(m)[0]))"])
        .arg(&mask)
        .output()
        .unwrap();
    let want: BTreeSet<usize> = String::from_utf8_lossy(&o.stdout)
        .trim()
        .split(',')
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap())
        .collect();
    let out = t.join("cls.las");
    ok(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--mode",
        "classify",
        "--class",
        "31",
        "--threshold",
        "paper",
        "-q",
    ]);
    let (f, recs) = records(&out);
    let got: BTreeSet<usize> = recs
        .iter()
        .enumerate()
        .filter(|(_, r)| f.header.format.class(r) == 31)
        .map(|(i, _)| i)
        .collect();
    assert!(got.len() > 100);
    let inter = got.intersection(&want).count();
    let jaccard = inter as f64 / (got.len() + want.len() - inter) as f64;
    assert!(
        jaccard >= 0.95,
        "Jaccard {jaccard} (ours {}, reference {})",
        got.len(),
        want.len()
    );
    assert_eq!(got, want, "identical removed sets (Jaccard {jaccard})");
}

/// Regression: `synth -o x.ply` wrote LAS bytes under a PLY name (found in session 5).
#[test]
fn synth_refuses_outputs_that_are_not_las() {
    let t = TempDir::new("synth-ext");
    for name in ["x.ply", "x.laz", "x"] {
        let out = t.join(name);
        let r = run(&[
            "synth",
            "plane",
            "-o",
            out.to_str().unwrap(),
            "--points",
            "100",
        ]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{name}: {err}");
        assert!(err.contains(name) && err.contains(".las"), "{name}: {err}");
        assert!(!out.exists(), "{name}: nothing may be written");
    }
}

/// `--verbose` logs each step as it ends even when stderr is a pipe (as in a batch
/// job's log), with the seconds since the start, one `pass N:` line per sweep and per
/// region run; the output is the same as without it; `--quiet --verbose` is refused.
#[test]
fn verbose_logs_each_step_and_changes_nothing() {
    let t = TempDir::new("verbose");
    let input = synth(&t, "scene", 20_000, 5);
    let (a, b) = (t.join("a.las"), t.join("b.las"));
    let i = input.to_str().unwrap();
    let args = [
        "--threshold",
        "paper",
        "--memory",
        "16MiB",
        "--chunk-points",
        "4000",
    ];
    let mut v = vec!["denoise", i, "-o", a.to_str().unwrap(), "-v"];
    v.extend(args);
    let out = ok(&v);
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = err
        .lines()
        .filter(|l| l.starts_with("pointsieve: ["))
        .collect();
    for want in [
        "] read 20000 points from 1 input(s)",
        "] binned ",
        "] pass 1: k-NN sweep of ",
        "] pass 1: graph up to date: ",
        "] pass 1: shifts of ",
        "] pass 1 (shift) done: ",
        "] wrote 1 output(s)",
    ] {
        assert!(
            lines.iter().any(|l| l.contains(want)),
            "no line with {want:?} in:\n{err}"
        );
    }
    // Times since the start never go back.
    let times: Vec<f64> = lines
        .iter()
        .map(|l| {
            let s = &l["pointsieve: [".len()..l.find(" s]").unwrap()];
            s.trim().parse::<f64>().unwrap()
        })
        .collect();
    assert!(times.windows(2).all(|w| w[0] <= w[1]), "{times:?}");
    // Regions smaller than the cloud (4000-point chunks): their closure loads more than
    // the alive points, and the regions line says by how much.
    let overhead: f64 = err
        .split("loaded/alive ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no loaded/alive figure in:\n{err}"));
    assert!(overhead > 1.0, "loaded/alive {overhead} with small regions");
    let mut q = vec!["denoise", i, "-o", b.to_str().unwrap(), "-q"];
    q.extend(args);
    let quiet = ok(&q);
    assert!(
        quiet.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&quiet.stderr)
    );
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let both = run(&["denoise", i, "-o", b.to_str().unwrap(), "-q", "-v"]);
    assert_eq!(both.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&both.stderr).contains("--verbose"));
}
