//! Helpers shared by the integration tests: run the binary, make files, read records.
#![allow(dead_code)]

#[allow(unused_imports)]
pub use pointsieve::io::las::raw::{self, at, f64_at, put, u16_at, u32_at, u64_at};
use pointsieve::io::las::{self, LasInput, LasWriter};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod crafted;
#[allow(unused_imports)]
pub use crafted::{Crafted, raw_vlr};

/// A path as the text of a command-line argument (test paths are UTF-8).
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A finished command's stderr as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// How many point records a LAS/LAZ file holds (read through, not the header's count).
pub fn count(p: &Path) -> u64 {
    records(p).1.len() as u64
}

/// Asserts a refusal: exit 2 (bad input or usage), no panic, and every one of `wants`
/// in the message. Returns the message.
pub fn refused(o: &Output, wants: &[&str]) -> String {
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(2), "wanted exit 2: {e}");
    assert!(!e.contains("panicked"), "{e}");
    for w in wants {
        assert!(e.contains(w), "wanted {w:?} in: {e}");
    }
    e
}

/// A fresh temporary folder, removed on drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(name: &str) -> TempDir {
        let d = std::env::temp_dir().join(format!("pointsieve-test-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        TempDir(d)
    }
    pub fn join(&self, p: &str) -> PathBuf {
        self.0.join(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Checks that a run stopped by a signal (`status`, its stderr still unread in `child`)
/// failed with exit 1 and "interrupted" and left nothing in `outdir`; `what` names the
/// case in the messages.
pub fn assert_interrupted_cleanly(
    child: &mut std::process::Child,
    status: std::process::ExitStatus,
    outdir: &Path,
    what: &str,
) {
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert_eq!(status.code(), Some(1), "{what}: {err}");
    assert!(err.contains("interrupted"), "{what}: {err}");
    let left: Vec<_> = std::fs::read_dir(outdir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name())
        .collect();
    assert!(left.is_empty(), "{what}: left {left:?}");
}

pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pointsieve"))
}

/// Runs the binary with `args`; returns the output.
pub fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("run pointsieve")
}

/// `pointsieve synth KIND` of `n` points with `seed` into `t` (`KIND-N-SEED.las`).
pub fn synth(t: &TempDir, kind: &str, n: usize, seed: u64) -> PathBuf {
    let p = t.join(&format!("{kind}-{n}-{seed}.las"));
    ok(&[
        "synth",
        kind,
        "-o",
        p.to_str().unwrap(),
        "--points",
        &n.to_string(),
        "--seed",
        &seed.to_string(),
    ]);
    p
}

/// Runs and asserts success.
pub fn ok(args: &[&str]) -> Output {
    let o = run(args);
    assert!(
        o.status.success(),
        "pointsieve {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// `pointsieve denoise INPUTS -o OUT EXTRA…`; returns the output, whatever its exit.
pub fn denoise(inputs: &[&Path], out: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["denoise"];
    args.extend(inputs.iter().map(|p| s(p)));
    args.extend(["-o", s(out)]);
    args.extend(extra);
    run(&args)
}

/// [`denoise`], asserting success.
pub fn denoised(inputs: &[&Path], out: &Path, extra: &[&str]) -> Output {
    let o = denoise(inputs, out, extra);
    assert!(
        o.status.success(),
        "denoise {inputs:?} -o {out:?} {extra:?} failed: {}",
        stderr(&o)
    );
    o
}

/// A file of `tests/data`.
pub fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// All raw records of a LAS/LAZ file.
pub fn records(path: &Path) -> (LasInput, Vec<Vec<u8>>) {
    let f = LasInput::open(path).unwrap();
    let rl = f.header.record_len as usize;
    let mut out = Vec::new();
    f.for_each_block(|_, b| {
        out.extend(b.chunks_exact(rl).map(|r| r.to_vec()));
        Ok(())
    })
    .unwrap();
    (f, out)
}

/// Writes a LAS 1.2 format-1 file from coordinates (scale 0.001), class 1 unless given.
pub fn write_las(path: &Path, pts: &[[f64; 3]], classes: Option<&[u8]>, gps: Option<&[f64]>) {
    let h = las::new_header(1, [0.001; 3], [0.0; 3]);
    let mut w =
        LasWriter::with_header(path, &h, &[], &[], false, &pointsieve::io::Temps::new()).unwrap();
    for (i, p) in pts.iter().enumerate() {
        let mut r = [0u8; 28];
        las::Format(1).set_xyz(&mut r, p.map(|v| (v / 0.001).round() as i32));
        r[14] = 1 | (1 << 3);
        r[15] = classes.map(|c| c[i]).unwrap_or(1);
        let t = gps.map(|g| g[i]).unwrap_or(i as f64);
        r[20..28].copy_from_slice(&t.to_le_bytes());
        w.write(&r).unwrap();
    }
    w.finish().unwrap().commit().unwrap();
}

/// Writes raw records with the header/VLRs of `template`.
pub fn write_records(path: &Path, template: &LasInput, recs: &[Vec<u8>]) {
    let mut w = LasWriter::create(path, template, false, &pointsieve::io::Temps::new()).unwrap();
    for r in recs {
        w.write(r).unwrap();
    }
    w.finish().unwrap().commit().unwrap();
}

/// Deterministic pseudo-random numbers in [0, 1).
pub struct Lcg(pub u64);
impl Lcg {
    pub fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// The Python of the oracle tests (`POINTSIEVE_PYTHON`, a venv with `needs`), or None:
/// then the test does nothing, which CI forbids (`POINTSIEVE_REQUIRE_LASPY`).
pub fn python(needs: &str) -> Option<String> {
    match std::env::var("POINTSIEVE_PYTHON") {
        Ok(p) => Some(p),
        Err(_) => {
            assert!(
                std::env::var("POINTSIEVE_REQUIRE_LASPY").is_err(),
                "POINTSIEVE_REQUIRE_LASPY is set but POINTSIEVE_PYTHON is not"
            );
            eprintln!("skipping: set POINTSIEVE_PYTHON to a python with {needs} (.ci/run does)");
            None
        }
    }
}

/// Runs `tests/SCRIPT ARGS...` with `python`; its standard output (it must succeed).
pub fn run_script<S: AsRef<std::ffi::OsStr>>(python: &str, script: &str, args: &[S]) -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join(script);
    let o = Command::new(python).arg(&path).args(args).output().unwrap();
    assert!(
        o.status.success(),
        "{script} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o.stdout
}

/// A `.vpc` as `pdal_wrench build_vpc` writes it: one STAC item per tile.
pub fn vpc_json(hrefs: &[String], counts: &[u64]) -> serde_json::Value {
    let features: Vec<serde_json::Value> = hrefs
        .iter()
        .zip(counts)
        .enumerate()
        .map(|(i, (h, c))| {
            serde_json::json!({
                "type": "Feature",
                "stac_version": "1.0.0",
                "stac_extensions": [
                    "https://stac-extensions.github.io/pointcloud/v1.0.0/schema.json",
                    "https://stac-extensions.github.io/projection/v1.1.0/schema.json"
                ],
                "id": format!("tile{i}"),
                "geometry": {"type": "Polygon", "coordinates": [[[0,0],[1,0],[1,1],[0,1],[0,0]]]},
                "bbox": [0, 0, 0, 1, 1, 1],
                "properties": {
                    "datetime": "2023-01-01T00:00:00Z",
                    "pc:count": c, "pc:type": "lidar", "pc:encoding": "?", "pc:schemas": [],
                    "proj:wkt2": "", "proj:bbox": [0, 0, 0, 1, 1, 1]
                },
                "links": [],
                "assets": {"data": {"href": h, "roles": ["data"], "file:size": 1234}}
            })
        })
        .collect();
    serde_json::json!({"type": "FeatureCollection", "features": features})
}

pub fn write_vpc(path: &Path, hrefs: &[String], counts: &[u64]) {
    std::fs::write(
        path,
        serde_json::to_string_pretty(&vpc_json(hrefs, counts)).unwrap(),
    )
    .unwrap();
}
