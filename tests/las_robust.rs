//! LAS/LAZ inputs that real files have and that the reader and writer got wrong (issue
//! 13): disagreeing LAS 1.4 point counts, a negative scale, waveform packets inside the
//! file, COPC, bytes between the VLRs and the points, point-wise LASzip, a point-data
//! offset inside the header. Inputs are built byte by byte here (one real file in
//! tests/data, see tests/data/README.md).

mod common;

use common::*;
use std::path::Path;

fn write(dir: &TempDir, name: &str, b: &[u8]) -> String {
    let p = dir.join(name);
    std::fs::write(&p, b).unwrap();
    p.to_string_lossy().into_owned()
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap()
}

/// `denoise IN -o OUT --mode MODE` (asserts exit 0); returns its stderr.
fn in_mode(inp: &str, out: &Path, mode: &str) -> String {
    // Smooth needs the shift method; the others run SOR (faster).
    let method = if mode == "smooth" { "shift" } else { "sor" };
    let extra = ["--mode", mode, "--method", method];
    stderr(&denoised(&[Path::new(inp)], out, &extra))
}

const MODES: [&str; 5] = ["remove", "classify", "withheld", "score", "smooth"];

// ----------------------------------------------------------------- LAS 1.4 counts

/// Legacy and 64-bit counts disagree: the one the point data holds is used, with a
/// warning naming both; neither fitting is exit 2. bf1e084 used the 64-bit count
/// silently and dropped 2000 of 3000 records.
#[test]
fn las14_counts_disagree_las() {
    let d = TempDir::new("lr-count-las");
    let base = Crafted::new(4, 1).plane(3000).bytes();
    for (case, legacy, c64, want) in [
        ("c64-short", 3000u32, 1000u64, Some(3000u64)),
        ("legacy-short", 1000, 3000, Some(3000)),
        ("c64-long", 3000, 5000, Some(3000)),
        ("both-long", 4000, 5000, None),
    ] {
        let mut b = base.clone();
        put(&mut b, at::LEGACY_COUNT, &legacy.to_le_bytes());
        put(&mut b, at::COUNT, &c64.to_le_bytes());
        let inp = write(&d, &format!("{case}.las"), &b);
        let out = d.join(&format!("{case}-out.las"));
        match want {
            Some(n) => {
                let err = in_mode(&inp, &out, "classify");
                assert_eq!(count(&out), n, "{case}: {err}");
                assert!(
                    err.contains("warning")
                        && err.contains(&format!("legacy point count {legacy}"))
                        && err.contains(&format!("64-bit point count {c64}"))
                        && err.contains(&format!("using {n}")),
                    "{case}: {err}"
                );
                let info = ok(&["info", &inp]);
                let s = String::from_utf8_lossy(&info.stdout);
                assert!(s.contains(&format!("points: {n}")), "{case}: {s}");
            }
            None => {
                let o = run(&["denoise", &inp, "-o", out.to_str().unwrap()]);
                let err = String::from_utf8_lossy(&o.stderr);
                assert_eq!(o.status.code(), Some(2), "{case}: {err}");
                assert!(err.contains("neither fits"), "{case}: {err}");
            }
        }
    }
    // One count (the legacy one 0, as laspy writes LAS 1.4) shorter than the records:
    // the header's count is used and the records it leaves out are named.
    let mut b = base.clone();
    put(&mut b, at::LEGACY_COUNT, &0u32.to_le_bytes());
    put(&mut b, at::COUNT, &1000u64.to_le_bytes());
    let inp = write(&d, "leftover.las", &b);
    let out = d.join("leftover-out.las");
    let err = in_mode(&inp, &out, "classify");
    assert_eq!(count(&out), 1000);
    assert!(
        err.contains("holds 3000 complete records but the header counts 1000"),
        "{err}"
    );
}

/// The same for LAZ: the chunk table decides.
#[test]
fn las14_counts_disagree_laz() {
    let d = TempDir::new("lr-count-laz");
    let inp = write(&d, "a.las", &Crafted::new(4, 1).plane(3000).bytes());
    let laz = d.join("a.laz");
    in_mode(&inp, &laz, "classify");
    let mut b = read(&laz);
    assert_eq!(u32_at(&b, at::LEGACY_COUNT), 3000);
    put(&mut b, at::COUNT, &1000u64.to_le_bytes());
    let bad = write(&d, "b.laz", &b);
    let out = d.join("b-out.laz");
    let err = in_mode(&bad, &out, "classify");
    assert_eq!(count(&out), 3000, "{err}");
    assert!(
        err.contains("using 3000") && err.contains("LAZ chunk table"),
        "{err}"
    );
    // A huge 64-bit count (fuzz, tests/robustness.rs) next to a legacy count the chunks
    // hold: the legacy count is used.
    put(&mut b, at::COUNT, &(1u64 << 61).to_le_bytes());
    let bad = write(&d, "c.laz", &b);
    let out = d.join("c-out.laz");
    let err = in_mode(&bad, &out, "classify");
    assert_eq!(count(&out), 3000, "{err}");
    assert!(err.contains("using 3000"), "{err}");
}

// ----------------------------------------------------------------- negative scale

/// A negative X scale: the output header's bounds are those of the scaled values
/// (bf1e084 wrote min x > max x), in every mode, LAS and LAZ.
#[test]
fn negative_scale_bounds() {
    let d = TempDir::new("lr-negscale");
    let inp = write(
        &d,
        "neg.las",
        &Crafted {
            scale: [-0.001, 0.001, 0.001],
            ..Crafted::new(2, 1)
        }
        .plane(2000)
        .bytes(),
    );
    for mode in MODES {
        for ext in ["las", "laz"] {
            let out = d.join(&format!("o-{mode}.{ext}"));
            in_mode(&inp, &out, mode);
            let (f, recs) = records(&out);
            let b = read(&out);
            let (min, max) = (f64_at(&b, at::BOUNDS + 8), f64_at(&b, at::BOUNDS));
            let xs: Vec<f64> = recs
                .iter()
                .map(|r| i32::from_le_bytes(r[0..4].try_into().unwrap()) as f64 * -0.001)
                .collect();
            let lo = xs.iter().cloned().fold(f64::MAX, f64::min);
            let hi = xs.iter().cloned().fold(f64::MIN, f64::max);
            assert!(min <= max, "{mode} {ext}: min {min} > max {max}");
            assert!(
                (min - lo).abs() < 1e-9 && (max - hi).abs() < 1e-9,
                "{mode} {ext}: header [{min}, {max}], data [{lo}, {hi}]"
            );
            assert_eq!(f.header.scale[0], -0.001);
        }
    }
}

// ----------------------------------------------------------------- waveforms

fn waveform_record(len: usize) -> Vec<u8> {
    let payload: Vec<u8> = (0..len).map(|i| (i * 7 % 251) as u8).collect();
    raw_vlr("LASF_Spec", 65535, "", &payload, true)
}

/// Where header byte 227 points in `out`, and that the record there is `want`.
fn assert_waveform(out: &Path, want: &[u8], what: &str) {
    let b = read(out);
    let at = u64_at(&b, at::WAVEFORM_START) as usize;
    assert!(
        at > 0 && at + want.len() <= b.len(),
        "{what}: waveform offset {at}, file {}",
        b.len()
    );
    assert_eq!(&b[at..at + want.len()], want, "{what}: waveform bytes");
    assert_eq!(
        u16_at(&b, at::GLOBAL_ENCODING) & 2,
        2,
        "{what}: internal-waveform bit"
    );
}

/// LAS 1.3 and 1.4 with internal waveform packets: the packet record is copied after
/// the points (1.4: as its EVLR) and byte 227 points at it, in every mode, LAS and LAZ.
/// bf1e084 dropped the 1.3 record and left byte 227 dangling (1.4: stale).
#[test]
fn internal_waveforms_kept() {
    let d = TempDir::new("lr-wave");
    let wf = waveform_record(300);
    let other = raw_vlr("pointsieve-test", 9, "", b"after the waveforms", true);
    let v13 = Crafted {
        vlrs: vec![raw_vlr("LASF_Spec", 100, "", &[0u8; 26], false)],
        waveform13: Some(wf.clone()),
        ..Crafted::new(3, 4)
    }
    .plane(1500)
    .bytes();
    let v14 = Crafted {
        vlrs: vec![raw_vlr("LASF_Spec", 100, "", &[0u8; 26], false)],
        evlrs: vec![wf.clone(), other.clone()],
        waveform14: true,
        ..Crafted::new(4, 9)
    }
    .plane(1500)
    .bytes();
    for (name, bytes) in [("w13.las", &v13), ("w14.las", &v14)] {
        let inp = write(&d, name, bytes);
        for mode in MODES {
            for ext in ["las", "laz"] {
                let out = d.join(&format!("{name}-{mode}.{ext}"));
                in_mode(&inp, &out, mode);
                assert_waveform(&out, &wf, &format!("{name} {mode} {ext}"));
                if name == "w14.las" {
                    let b = read(&out);
                    let e = u64_at(&b, at::EVLR_START) as usize;
                    assert_eq!(
                        e,
                        u64_at(&b, at::WAVEFORM_START) as usize,
                        "{mode} {ext}: first EVLR"
                    );
                    assert_eq!(&b[b.len() - other.len()..], &other[..]);
                }
            }
        }
    }
    // Internal waveforms announced where no record is: refused, exit 2, file named.
    let mut b = v13.clone();
    let len = b.len() as u64;
    put(&mut b, at::WAVEFORM_START, &(len + 100).to_le_bytes());
    let inp = write(&d, "w13-bad.las", &b);
    let o = run(&["denoise", &inp, "-o", d.join("bad.las").to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("w13-bad.las") && err.contains("internal waveform data"),
        "{err}"
    );
}

/// Regression: a LAS 1.3 waveform record whose length field is near u64::MAX made the
/// reader's end-of-record sum overflow (a panic with overflow checks on, exit 101).
/// Now the record does not fit: refused when the internal-waveform bit is set, else
/// ignored with a warning.
#[test]
fn waveform_length_near_u64_max() {
    let d = TempDir::new("lr-wave-max");
    let mut b = Crafted {
        vlrs: vec![raw_vlr("LASF_Spec", 100, "", &[0u8; 26], false)],
        waveform13: Some(waveform_record(40)),
        ..Crafted::new(3, 4)
    }
    .plane(300)
    .bytes();
    let start = u64_at(&b, at::WAVEFORM_START) as usize;
    put(
        &mut b,
        start + raw::VLR_LENGTH,
        &(u64::MAX - 30).to_le_bytes(),
    );
    let out = d.join("o.las");
    let inp = write(&d, "w-set.las", &b);
    let o = run(&["denoise", &inp, "-o", out.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("w-set.las") && err.contains("internal waveform data"),
        "{err}"
    );
    put(&mut b, at::GLOBAL_ENCODING, &0u16.to_le_bytes());
    let inp = write(&d, "w-clear.las", &b);
    let o = run(&["denoise", &inp, "-o", out.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{err}");
    assert!(err.contains("points at no waveform record"), "{err}");
    assert!(count(&out) > 0 && count(&out) <= 300);
}

// ----------------------------------------------------------------- COPC

/// COPC structures are dropped from every LAS/LAZ output (records move), with a note.
#[test]
fn copc_index_dropped() {
    let d = TempDir::new("lr-copc");
    let inp = write(
        &d,
        "c.las",
        &Crafted {
            vlrs: vec![
                raw_vlr("copc", 1, "", &[1u8; 160], false),
                raw_vlr("copc", 10000, "", &[3u8; 48], false),
                raw_vlr("pointsieve-test", 3, "", b"kept", false),
            ],
            evlrs: vec![
                raw_vlr("copc", 1000, "", &[2u8; 32], true),
                raw_vlr("pointsieve-test", 4, "", b"kept too", true),
            ],
            ..Crafted::new(4, 6)
        }
        .plane(1000)
        .bytes(),
    );
    for mode in MODES {
        for ext in ["las", "laz"] {
            let out = d.join(&format!("o-{mode}.{ext}"));
            let err = in_mode(&inp, &out, mode);
            assert!(err.contains("is COPC") && err.contains("drop"), "{err}");
            let f = pointsieve::io::las::LasInput::open(&out).unwrap();
            let ids: Vec<(String, u16)> = f
                .vlrs
                .iter()
                .chain(&f.evlrs)
                .map(|v| (v.user_id.clone(), v.record_id))
                .filter(|v| v.0 != "laszip encoded" && v.0 != "LASF_Spec")
                .collect();
            assert_eq!(
                ids,
                vec![
                    ("pointsieve-test".to_string(), 3),
                    ("pointsieve-test".to_string(), 4)
                ],
                "{mode} {ext}"
            );
        }
    }
}

// ----------------------------------------------------------------- pre-point bytes

/// Bytes between the last VLR and the points (user padding, LAS 1.0's 0xCCDD) are
/// kept in every mode and format (none added where the input had none). bf1e084
/// dropped them.
#[test]
fn pre_point_bytes_kept() {
    let d = TempDir::new("lr-gap");
    let pad: Vec<u8> = (0..2400).map(|i| (i % 253) as u8).collect();
    let cases = [
        (
            "pad.las",
            2u8,
            vec![raw_vlr("pointsieve-test", 1, "", b"v", false)],
            pad,
        ),
        ("ccdd.las", 0, vec![], vec![0xDD, 0xCC]),
        ("pad14.las", 4, vec![], vec![0xAB; 2]),
    ];
    for (name, minor, vlrs, gap) in cases {
        let inp = write(
            &d,
            name,
            &Crafted {
                vlrs,
                gap: gap.clone(),
                ..Crafted::new(minor, if minor == 4 { 7 } else { 1 })
            }
            .plane(1000)
            .bytes(),
        );
        for mode in MODES {
            for ext in ["las", "laz"] {
                let out = d.join(&format!("{name}-{mode}.{ext}"));
                in_mode(&inp, &out, mode);
                let f = pointsieve::io::las::LasInput::open(&out).unwrap();
                let b = read(&out);
                let otp = f.header.offset_to_points as usize;
                let end = f.header.raw.len() + f.vlrs.iter().map(|v| v.raw.len()).sum::<usize>();
                assert_eq!(&b[end..otp], &gap[..], "{name} {mode} {ext}");
            }
        }
    }
    // LAS 1.0 without its start signature: none is invented.
    let inp = write(&d, "bare10.las", &Crafted::new(0, 1).plane(500).bytes());
    let out = d.join("bare10-out.las");
    in_mode(&inp, &out, "classify");
    assert_eq!(u32_at(&read(&out), 96), 227);
}

// ----------------------------------------------------------------- messages

/// Point-wise LASzip (compressor 1, no chunk table): said so, before any chunk table
/// is read. tests/data/pointwise_laszip_1.2r0.laz is PDAL's
/// test/data/laz/simple-laszip-compressor-version-1.2r0.laz (bf1e084: "chunk table
/// offset … lies outside the file").
#[test]
fn pointwise_laszip_refused() {
    let f = data("pointwise_laszip_1.2r0.laz");
    for cmd in [
        vec!["info"],
        vec!["denoise", "-o", "/tmp/pointsieve-never.las"],
    ] {
        let mut args = vec![cmd[0], f.to_str().unwrap()];
        args.extend(&cmd[1..]);
        let o = run(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(
            err.contains(
                "point-wise LASzip (compressor 1) is not supported; re-compress with laszip or pdal translate"
            ),
            "{err}"
        );
    }
    // A chunked file whose laszip VLR says compressor 1: the compressor is checked first.
    let d = TempDir::new("lr-pointwise");
    let inp = write(&d, "a.las", &Crafted::new(2, 1).plane(300).bytes());
    let laz = d.join("a.laz");
    in_mode(&inp, &laz, "classify");
    let mut b = read(&laz);
    put(
        &mut b,
        raw::MIN_HEADER + raw::VLR_HEADER,
        &1u16.to_le_bytes(),
    );
    let bad = write(&d, "b.laz", &b);
    let o = run(&["info", &bad]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("point-wise LASzip (compressor 1)"), "{err}");
}

/// An offset to point data inside the header is said to be inside the header; one
/// past the end of the file, beyond it.
#[test]
fn offset_to_points_messages() {
    let d = TempDir::new("lr-offset");
    let b = Crafted::new(2, 1).plane(200).bytes();
    for (v, want) in [
        (
            100u32,
            "offset to point data 100 lies inside the header (227 bytes)",
        ),
        (b.len() as u32 + 10, "lies beyond the end of the file"),
    ] {
        let mut c = b.clone();
        put(&mut c, at::OFFSET_TO_POINTS, &v.to_le_bytes());
        let inp = write(&d, &format!("o{v}.las"), &c);
        let o = run(&["info", &inp]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(want), "{err}");
    }
}
