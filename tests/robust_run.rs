//! Issue 13, run-level classes: LAS score output run again, leftovers of killed runs,
//! mixed CRSs, `--truth-class` that labels nothing, the `--threads` bound. Inputs are
//! generated here.

mod common;

use common::*;
use pointsieve::io::extra_bytes;
use std::path::Path;

/// A noisy plane with a few outliers (LAS 1.2 format 1, scale 1 mm).
fn plane(path: &Path) {
    let mut r = Lcg(11);
    let mut pts = Vec::new();
    for i in 0..50 {
        for j in 0..40 {
            pts.push([i as f64 * 0.2, j as f64 * 0.2, 0.01 * r.next()]);
        }
    }
    for k in 0..12 {
        pts.push([r.next() * 10.0, r.next() * 8.0, 1.0 + k as f64 * 0.3]);
    }
    write_las(path, &pts, None, None);
}

/// Regression: `--mode score` on a score output appended sieve_shift/sieve_pass a
/// second time (laspy: "field occurs more than once"); other modes kept the earlier
/// run's values.
#[test]
fn las_score_output_runs_again() {
    let t = TempDir::new("las-rescore");
    let input = t.join("plane.las");
    plane(&input);
    for ext in ["las", "laz"] {
        let s = t.join(&format!("s.{ext}"));
        assert!(
            denoise(&[&input], &s, &["--mode", "score", "-q"])
                .status
                .success()
        );
        let (f1, r1) = records(&s);
        let s2 = t.join(&format!("s2.{ext}"));
        assert!(
            denoise(&[&s], &s2, &["--mode", "score", "-q"])
                .status
                .success()
        );
        let (f2, r2) = records(&s2);
        assert_eq!(f2.header.record_len, f1.header.record_len, "no second copy");
        let names: Vec<String> = extra_bytes::fields(&f2)
            .into_iter()
            .map(|f| f.name)
            .collect();
        assert_eq!(names, ["sieve_shift", "sieve_pass"]);
        let at = extra_bytes::score_fields(&f2, pointsieve::config::setting_flag)
            .unwrap()
            .unwrap();
        // The same run on the same points: the same scores, in place.
        assert_eq!(r1, r2);
        assert!(r2.iter().any(|r| r[at.pass] > 0));
        if let Ok(py) = std::env::var("POINTSIEVE_PYTHON") {
            let o = std::process::Command::new(py)
                .args([
                    "-c",
                    "import sys, laspy; f = laspy.read(sys.argv[1]); print(len(f.points), int((f.sieve_pass > 0).sum()))",
                ])
                .arg(&s2)
                .output()
                .unwrap();
            assert!(
                o.status.success(),
                "laspy: {}",
                String::from_utf8_lossy(&o.stderr)
            );
            let removed = r2.iter().filter(|r| r[at.pass] > 0).count();
            assert_eq!(
                String::from_utf8_lossy(&o.stdout).trim(),
                format!("{} {removed}", r2.len())
            );
        } else {
            assert!(std::env::var("POINTSIEVE_REQUIRE_LASPY").is_err());
        }
        // Other modes: the fields stay (same layout) but hold 0, with a note.
        for mode in ["remove", "classify", "withheld", "smooth"] {
            let o2 = t.join(&format!("m-{mode}.{ext}"));
            let o = denoise(&[&s], &o2, &["--mode", mode]);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            assert!(String::from_utf8_lossy(&o.stderr).contains("written as 0"));
            let (f, recs) = records(&o2);
            assert_eq!(f.header.record_len, f1.header.record_len);
            assert!(
                recs.iter()
                    .all(|r| r[at.shift..at.shift + 4] == [0; 4] && r[at.pass] == 0),
                "{mode}"
            );
        }
    }
}

/// Regression: `--mode score` on a LAS whose `sieve_shift` field has another type did
/// the whole run and only refused when it came to write the output.
#[test]
fn las_score_fields_of_another_type_are_refused_before_any_work() {
    let t = TempDir::new("las-rescore-bad");
    let input = t.join("plane.las");
    plane(&input);
    let s = t.join("s.las");
    assert!(
        denoise(&[&input], &s, &["--mode", "score", "-q"])
            .status
            .success()
    );
    // The descriptor's data type (2 bytes before its name): f32 (9) becomes u32 (5),
    // the same size, so the file stays a valid LAS.
    let mut b = std::fs::read(&s).unwrap();
    let at = b.windows(11).position(|w| w == b"sieve_shift").unwrap();
    assert_eq!(b[at - 2], 9);
    b[at - 2] = 5;
    let bad = t.join("bad.las");
    std::fs::write(&bad, &b).unwrap();
    let out = t.join("o.las");
    for ext in ["las", "laz", "copc.laz"] {
        let out = t.join(&format!("o.{ext}"));
        let o = denoise(&[&bad], &out, &["--mode", "score", "-v"]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains("bad.las"), "{err}");
        assert!(err.contains("sieve_shift (u32)"), "{err}");
        assert!(err.contains("an earlier --mode score wrote"), "{err}");
        assert!(
            !err.contains("] read "),
            "refused before any point is read: {err}"
        );
        assert!(!out.exists());
    }
    // The io layer names the setting; the caller spells it.
    let (bad_in, _) = records(&bad);
    let msg = extra_bytes::score_fields(&bad_in, |s| format!("<{}>", s.name())).unwrap_err();
    assert!(msg.contains("an earlier <mode> score wrote"), "{msg}");
    // A PLY output carries no extra bytes; other modes write the fields as 0.
    let ply = t.join("o.ply");
    assert!(
        denoise(&[&bad], &ply, &["--mode", "score", "-q"])
            .status
            .success()
    );
    let o = denoise(&[&bad], &out, &["--mode", "remove", "-q"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Regression: SIGKILL left `.pointsieve-scratch-PID` and `.NAME.pointsieve-PID.tmp`
/// behind and later runs neither removed nor mentioned them.
#[test]
fn leftovers_of_killed_runs_are_removed() {
    let t = TempDir::new("stale");
    let input = t.join("plane.las");
    plane(&input);
    // A PID above Linux's largest (2^22) belongs to no process.
    let dead = t.join(".pointsieve-scratch-4999999");
    std::fs::create_dir(&dead).unwrap();
    std::fs::write(dead.join("state.bin"), vec![0u8; 1000]).unwrap();
    let dead_tmp = t.join(".out.las.pointsieve-4999998.tmp");
    std::fs::write(&dead_tmp, b"half").unwrap();
    // This test's own process is alive: its leftovers are named and kept.
    let live = t.join(&format!(".pointsieve-scratch-{}", std::process::id()));
    std::fs::create_dir(&live).unwrap();
    let o = denoise(&[&input], &t.join("out.las"), &[]);
    assert!(o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!dead.exists() && !dead_tmp.exists(), "{e}");
    assert!(
        e.contains("removed") && e.contains(".pointsieve-scratch-4999999"),
        "{e}"
    );
    assert!(e.contains(".out.las.pointsieve-4999998.tmp"), "{e}");
    assert!(live.exists());
    assert!(e.contains("still running"), "{e}");
}

/// Regression: a run in another PID namespace (a container, another host on a shared
/// folder) removed a live run's `.pointsieve-scratch-PID` because that PID did not exist
/// in its own namespace. A live run holds the lock of its folder (and of its temporary
/// outputs): here the test process holds them for folders named after PIDs that exist
/// nowhere, as a run in another namespace would. Those survive and are named; the same
/// leftovers with free locks are removed.
#[test]
fn leftovers_whose_lock_is_held_survive_another_namespace() {
    let t = TempDir::new("stale-lock");
    let input = t.join("plane.las");
    plane(&input);
    let locked = |p: &Path| {
        let f = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(p)
            .unwrap();
        f.lock().unwrap();
        f
    };
    // A PID above Linux's largest (2^22) belongs to no process here.
    let live = t.join(".pointsieve-scratch-4999990");
    std::fs::create_dir(&live).unwrap();
    std::fs::write(live.join("state.bin"), vec![0u8; 1000]).unwrap();
    let _live_lock = locked(&live.join(".lock"));
    let live_tmp = t.join(".out.las.pointsieve-4999991.tmp");
    std::fs::write(&live_tmp, b"being written").unwrap();
    let _tmp_lock = locked(&live_tmp);
    // The same, with nobody holding the lock: a dead run's.
    let dead = t.join(".pointsieve-scratch-4999992");
    std::fs::create_dir(&dead).unwrap();
    drop(locked(&dead.join(".lock")));
    std::fs::write(dead.join("state.bin"), vec![0u8; 1000]).unwrap();
    let dead_tmp = t.join(".out.las.pointsieve-4999993.tmp");
    drop(locked(&dead_tmp));
    let o = denoise(&[&input], &t.join("out.las"), &[]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{e}");
    assert!(live.join("state.bin").exists() && live_tmp.exists(), "{e}");
    assert!(
        e.contains(".pointsieve-scratch-4999990 is in use") && e.contains("holds its lock"),
        "{e}"
    );
    assert!(
        e.contains(".out.las.pointsieve-4999991.tmp is in use"),
        "{e}"
    );
    assert!(!dead.exists() && !dead_tmp.exists(), "{e}");
    assert!(
        e.contains("removed") && e.contains(".pointsieve-scratch-4999992"),
        "{e}"
    );
    // The run's own scratch folder was locked while it ran, and is gone.
    let left: Vec<_> = std::fs::read_dir(&t.0)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".pointsieve-scratch-") && !n.ends_with("4999990"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

/// A live run's scratch folder holds its lock: another process cannot take it.
#[test]
fn a_running_denoise_holds_its_scratch_lock() {
    let t = TempDir::new("scratch-lock");
    let input = t.join("in.las");
    // Large enough to be caught while running on a debug build.
    let o = run(&[
        "synth",
        "scene",
        "-o",
        input.to_str().unwrap(),
        "--points",
        "200000",
        "--seed",
        "3",
    ]);
    assert!(o.status.success());
    let out = t.join("out.las");
    let mut child = bin()
        .args([
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "-q",
        ])
        .spawn()
        .unwrap();
    let dir = t.join(&format!(".pointsieve-scratch-{}", child.id()));
    let lock = dir.join(".lock");
    let t0 = std::time::Instant::now();
    let mut seen = false;
    while t0.elapsed().as_secs() < 60 {
        if let Ok(f) = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(&lock)
        {
            match f.try_lock() {
                Err(std::fs::TryLockError::WouldBlock) => {
                    seen = true;
                    break;
                }
                // Taken between the run's create and its lock, or after its end.
                _ => drop(f),
            }
        }
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let status = child.wait().unwrap();
    assert!(status.success());
    assert!(seen, "the scratch lock of the run was never seen held");
    assert!(!dir.exists());
}

/// A LAS file with a GeoTIFF key directory naming `epsg` (projected).
fn with_epsg(src: &Path, dst: &Path, epsg: u16) {
    let b = std::fs::read(src).unwrap();
    let hs = u16::from_le_bytes([b[94], b[95]]) as usize;
    let otp = u32::from_le_bytes(b[96..100].try_into().unwrap()) as usize;
    let nv = u32::from_le_bytes(b[100..104].try_into().unwrap());
    let keys: Vec<u16> = vec![1, 1, 0, 1, 3072, 0, 1, epsg];
    let payload: Vec<u8> = keys.iter().flat_map(|k| k.to_le_bytes()).collect();
    let mut vlr = vec![0u8; 54];
    vlr[2..2 + 15].copy_from_slice(b"LASF_Projection");
    vlr[18..20].copy_from_slice(&34735u16.to_le_bytes());
    vlr[20..22].copy_from_slice(&(payload.len() as u16).to_le_bytes());
    vlr.extend_from_slice(&payload);
    let mut out = b[..otp].to_vec();
    out.extend_from_slice(&vlr);
    out.extend_from_slice(&b[otp..]);
    out[96..100].copy_from_slice(&((otp + vlr.len()) as u32).to_le_bytes());
    out[100..104].copy_from_slice(&(nv + 1).to_le_bytes());
    assert!(hs <= otp);
    std::fs::write(dst, out).unwrap();
}

/// Regression: tiles in EPSG:32610 and EPSG:2154 were merged into one cloud silently.
#[test]
fn mixed_crs_is_refused() {
    let t = TempDir::new("crs");
    let base = t.join("base.las");
    plane(&base);
    let a = t.join("a.las");
    let b = t.join("b.las");
    let c = t.join("c.las");
    with_epsg(&base, &a, 32610);
    with_epsg(&base, &b, 2154);
    with_epsg(&base, &c, 32610);
    let out = t.join("out");
    std::fs::create_dir(&out).unwrap();
    let o = denoise(&[&a, &b], &out, &[]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("EPSG:32610") && e.contains("EPSG:2154"), "{e}");
    assert!(
        e.contains("a.las") && e.contains("b.las") && e.contains("--allow-mixed-crs"),
        "{e}"
    );
    assert_eq!(
        std::fs::read_dir(&out).unwrap().count(),
        0,
        "nothing written"
    );
    // Same CRS, or one without a CRS: fine; the flag overrides.
    assert!(denoise(&[&a, &c], &out, &["-q"]).status.success());
    let out2 = t.join("out2");
    std::fs::create_dir(&out2).unwrap();
    assert!(denoise(&[&a, &base], &out2, &["-q"]).status.success());
    let out3 = t.join("out3");
    std::fs::create_dir(&out3).unwrap();
    assert!(
        denoise(&[&a, &b], &out3, &["-q", "--allow-mixed-crs"])
            .status
            .success()
    );
}

/// Regression: `--truth-class` of a class no point has printed "precision 0.000".
#[test]
fn truth_class_that_labels_nothing_warns() {
    let t = TempDir::new("truth0");
    let input = t.join("plane.las");
    plane(&input);
    let o = denoise(&[&input], &t.join("o.las"), &["--truth-class", "18"]);
    assert!(o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!e.contains("precision 0.000"), "{e}");
    assert!(
        e.contains("warning: --truth-class 18: no point has these classes"),
        "{e}"
    );
}

/// Regression: `--threads 10000` spent 96 s on 500 points and then ignored SIGTERM.
#[test]
fn threads_are_bounded() {
    let t = TempDir::new("threads");
    let input = t.join("plane.las");
    plane(&input);
    let start = std::time::Instant::now();
    let o = denoise(&[&input], &t.join("o.las"), &["--threads", "100000"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--threads: at most"));
    assert!(start.elapsed().as_secs_f64() < 5.0);
    assert!(!t.join("o.las").exists());
    let max = pointsieve::config::max_threads().to_string();
    assert!(
        denoise(&[&input], &t.join("o.las"), &["--threads", &max, "-q"])
            .status
            .success()
    );
}
