//! Every LAS version and point format, every mode: what the mode does not touch stays
//! byte-identical; LAZ output equals LAS output; score fields read back.

mod common;

use common::*;
use pointsieve::io::las::{FORMAT_SIZES, Format, Header, LasInput, LasWriter, make_vlr};

/// A header for LAS 1.`minor`, point format `fmt`, `extra` extra bytes per record.
fn header(minor: u8, fmt: u8, extra: u16) -> Header {
    let size = raw::header_size_for(minor);
    let mut h = pointsieve::io::las::new_header(0, [0.001; 3], [1000.0, 2000.0, 0.0]);
    let mut raw = h.raw.clone();
    raw.resize(size, 0);
    raw[at::VERSION_MINOR] = minor;
    put(&mut raw, at::HEADER_SIZE, &(size as u16).to_le_bytes());
    put(&mut raw, at::OFFSET_TO_POINTS, &(size as u32).to_le_bytes());
    raw[at::FORMAT] = fmt;
    let rl = FORMAT_SIZES[fmt as usize] + extra;
    put(&mut raw, at::RECORD_LEN, &rl.to_le_bytes());
    h.raw = raw;
    h.version = (1, minor);
    h.format = Format(fmt);
    h.record_len = rl;
    h.offset_to_points = size as u32;
    h
}

/// Noisy plane with a few outliers; all other bytes random (but never withheld, and a
/// valid return number), so byte-faithfulness is tested on every field.
fn make_file(
    path: &std::path::Path,
    minor: u8,
    fmt: u8,
    extra: u16,
    with_evlr: bool,
) -> Vec<Vec<u8>> {
    let h = header(minor, fmt, extra);
    let f = h.format;
    let vlrs = vec![make_vlr("pointsieve-test", 7, "a test VLR", b"hello VLR")];
    let evlrs = if with_evlr {
        let mut raw = vec![0u8; 60];
        put(&mut raw, raw::VLR_USER_ID, b"test-evlr");
        put(&mut raw, raw::VLR_RECORD_ID, &9u16.to_le_bytes());
        put(&mut raw, raw::VLR_LENGTH, &5u64.to_le_bytes());
        raw.extend_from_slice(b"EVLR!");
        let inp_evlr = pointsieve::io::las::Vlr {
            raw,
            user_id: "test-evlr".into(),
            record_id: 9,
            description: String::new(),
            payload_at: 60,
        };
        vec![inp_evlr]
    } else {
        vec![]
    };
    let mut w = LasWriter::with_header(
        path,
        &h,
        &vlrs,
        &evlrs,
        false,
        &pointsieve::io::Temps::new(),
    )
    .unwrap();
    let mut r = Lcg(fmt as u64 * 31 + minor as u64);
    let mut recs = Vec::new();
    for i in 0..3000 {
        let mut rec: Vec<u8> = (0..h.record_len)
            .map(|_| (r.next() * 256.0) as u8)
            .collect();
        let (x, y) = (r.next() * 30.0, r.next() * 30.0);
        let z = if i % 100 == 7 {
            5.0 + r.next() * 10.0
        } else {
            0.01 * r.next()
        };
        f.set_xyz(
            &mut rec,
            [(x / 0.001) as i32, (y / 0.001) as i32, (z / 0.001) as i32],
        );
        if f.extended() {
            rec[14] = 0x11; // return 1 of 1
            rec[15] &= !0x04; // not withheld
            rec[16] = 1;
        } else {
            rec[14] = 0x09;
            rec[15] = 1; // class 1, not withheld
        }
        w.write(&rec).unwrap();
        recs.push(rec);
    }
    w.finish().unwrap().commit().unwrap();
    recs
}

#[test]
fn every_version_and_format_in_every_mode() {
    let t = TempDir::new("formats");
    let cases: Vec<(u8, u8)> = (0..=4u8)
        .flat_map(|minor| {
            let max_fmt = match minor {
                0 | 1 => 1,
                2 => 3,
                3 => 5,
                _ => 10,
            };
            (0..=max_fmt).map(move |f| (minor, f))
        })
        .collect();
    for (minor, fmt) in cases {
        let extra = if fmt % 2 == 0 { 4 } else { 0 };
        let input = t.join(&format!("v1{minor}-f{fmt}.las"));
        let recs = make_file(&input, minor, fmt, extra, minor == 4);
        let src = LasInput::open(&input).unwrap();
        let f = src.header.format;
        let run_mode = |mode: &str, ext: &str| {
            let out = t.join(&format!("v1{minor}-f{fmt}-{mode}.{ext}"));
            ok(&[
                "denoise",
                input.to_str().unwrap(),
                "-o",
                out.to_str().unwrap(),
                "--mode",
                mode,
                "-q",
                "--chunk-points",
                "1000",
            ]);
            let (o, r) = records(&out);
            (o, r)
        };
        let (cf, cls) = run_mode("classify", "las");
        let removed: Vec<bool> = recs.iter().zip(&cls).map(|(a, b)| a != b).collect();
        let n_removed = removed.iter().filter(|&&r| r).count();
        assert!(n_removed >= 20, "1.{minor} f{fmt}: removed {n_removed}");
        for (a, b) in recs.iter().zip(&cls) {
            if a != b {
                let mut a2 = a.clone();
                f.set_class(&mut a2, 7);
                assert_eq!(&a2, b);
            }
        }
        let (wf, wh) = run_mode("withheld", "las");
        for ((a, b), rm) in recs.iter().zip(&wh).zip(&removed) {
            let mut a2 = a.clone();
            if *rm {
                f.set_withheld(&mut a2);
            }
            assert_eq!(
                &a2, b,
                "withheld changes only the flag, on removed points only"
            );
        }
        let (rf, rem) = run_mode("remove", "las");
        let kept: Vec<&Vec<u8>> = recs
            .iter()
            .zip(&removed)
            .filter(|(_, r)| !**r)
            .map(|(a, _)| a)
            .collect();
        assert_eq!(rem.len(), kept.len());
        assert!(rem.iter().zip(kept).all(|(a, b)| a == b));
        // LAZ output decodes to the same records as LAS output, for every format
        // (waveform formats 4, 5, 9, 10 included: the README once said otherwise).
        {
            let (zf, laz) = run_mode("remove", "laz");
            assert!(zf.header.compressed);
            assert!(
                laz == rem,
                "1.{minor} f{fmt}: LAZ output differs from LAS output"
            );
        }
        // Score: the original bytes, then sieve_shift f32 and sieve_pass u8.
        let (sf, sc) = run_mode("score", "las");
        assert_eq!(sf.header.record_len, src.header.record_len + 5);
        let rl = src.header.record_len as usize;
        for ((a, b), rm) in recs.iter().zip(&sc).zip(&removed) {
            assert_eq!(&b[..rl], &a[..]);
            let shift = f32::from_le_bytes(b[rl..rl + 4].try_into().unwrap());
            assert!(shift.is_finite() && shift >= 0.0);
            assert_eq!(b[rl + 4] > 0, *rm);
        }
        assert!(
            sf.vlrs
                .iter()
                .any(|v| v.user_id == "LASF_Spec" && v.record_id == 4)
        );
        for o in [&cf, &wf, &rf, &sf] {
            assert_eq!(o.header.version, (1, minor));
            assert_eq!(o.header.scale, src.header.scale);
            assert_eq!(o.header.offset, src.header.offset);
            assert!(o.vlrs.iter().any(|v| v.raw == src.vlrs[0].raw), "VLR kept");
            assert_eq!(o.evlrs.len(), src.evlrs.len(), "EVLRs kept");
            for (a, b) in o.evlrs.iter().zip(&src.evlrs) {
                assert_eq!(a.raw, b.raw);
            }
        }
    }
}

/// laspy reads the score fields with the values we wrote, and LAZ output.
#[test]
fn laspy_reads_score_fields_and_laz() {
    let Ok(python) = std::env::var("POINTSIEVE_PYTHON") else {
        assert!(std::env::var("POINTSIEVE_REQUIRE_LASPY").is_err());
        eprintln!("skipping: set POINTSIEVE_PYTHON to a python with laspy (.ci/run does)");
        return;
    };
    let t = TempDir::new("laspy-score");
    let input = data("norway_class7.laz");
    let out = t.join("score.laz");
    ok(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--mode",
        "score",
        "-q",
    ]);
    let (_, recs) = records(&out);
    let rl = recs[0].len() - 5;
    let script = "import sys, laspy, numpy as np\nf = laspy.read(sys.argv[1])\nprint(len(f.points), float(np.sum(f.sieve_shift.astype(np.float64))), int(np.sum(f.sieve_pass > 0)))";
    let o = std::process::Command::new(&python)
        .args(["-c", script])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    let v: Vec<&str> = s.split_whitespace().collect();
    let sum: f64 = recs
        .iter()
        .map(|r| f32::from_le_bytes(r[rl..rl + 4].try_into().unwrap()) as f64)
        .sum();
    let removed = recs.iter().filter(|r| r[rl + 4] > 0).count();
    assert_eq!(v[0].parse::<usize>().unwrap(), recs.len());
    assert!((v[1].parse::<f64>().unwrap() - sum).abs() < 1e-6 * sum.max(1.0));
    assert_eq!(v[2].parse::<usize>().unwrap(), removed);
    assert!(removed > 0);
}
