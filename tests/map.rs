//! The removal map (`--map FILE.png|FILE.svg`, issue 17): run the binary on a
//! `synth scene` cloud, decode the image, and check that removed points are coloured
//! where they are and nowhere only kept points are.
//!
//! The removed points come from the same run in `--mode withheld` (removed points get
//! the withheld flag; the scene's own classes are untouched), projected with the
//! frame the map stores in its `pointsieve-map` text chunk.

mod common;

use common::*;
use pointsieve::io::Source;
use std::collections::HashSet;
use std::path::Path;

/// The frame numbers of the `pointsieve-map` text.
#[derive(Debug)]
struct Geo {
    plan: [usize; 4],
    side: [usize; 4],
    mpp: f64,
    zmpp: f64,
    axis: usize,
    origin: [f64; 3],
}

fn parse_geo(s: &str) -> Geo {
    let field = |k: &str| -> Vec<f64> {
        let v = s
            .split_whitespace()
            .find_map(|kv| kv.strip_prefix(&format!("{k}=")))
            .unwrap_or_else(|| panic!("no {k} in {s:?}"));
        v.split(',').map(|x| x.parse().unwrap()).collect()
    };
    let u4 = |k: &str| {
        let v = field(k);
        [v[0] as usize, v[1] as usize, v[2] as usize, v[3] as usize]
    };
    let o = field("origin");
    Geo {
        plan: u4("plan"),
        side: u4("side"),
        mpp: field("mpp")[0],
        zmpp: field("zmpp")[0],
        axis: field("axis")[0] as usize,
        origin: [o[0], o[1], o[2]],
    }
}

/// Pixel index of coordinate `v` (about the origin), as the map computes it: the same
/// f64 operations on the same numbers, so no pixel edge can round differently.
fn cell(v: f64, mpp: f64, n: usize) -> usize {
    ((v / mpp).floor().max(0.0) as usize).min(n - 1)
}

/// Image (column, row) of a point in the plan and side views.
fn pixels(g: &Geo, p: [f64; 3]) -> ((usize, usize), (usize, usize)) {
    let d = [0, 1, 2].map(|a| p[a] - g.origin[a]);
    let (c, r) = (cell(d[0], g.mpp, g.plan[2]), cell(d[1], g.mpp, g.plan[3]));
    let (sc, sr) = (
        cell(d[g.axis], g.mpp, g.side[2]),
        cell(d[2], g.zmpp, g.side[3]),
    );
    (
        (g.plan[0] + c, g.plan[1] + g.plan[3] - 1 - r),
        (g.side[0] + sc, g.side[1] + g.side[3] - 1 - sr),
    )
}

/// Every point of a LAS file: coordinates as the run reads them, and the withheld flag.
fn points(path: &Path) -> Vec<([f64; 3], bool)> {
    let s = Source::open(path).unwrap();
    let rl = s.record_len();
    let mut out = Vec::new();
    s.for_each_block(|_, b| {
        for rec in b.chunks_exact(rl) {
            out.push((s.xyz(rec), s.withheld(rec)));
        }
        Ok(())
    })
    .unwrap();
    out
}

/// A decoded PNG: size, RGB pixels, its `pointsieve-map` text.
struct Image {
    w: usize,
    h: usize,
    rgb: Vec<u8>,
    geo: String,
}

impl Image {
    fn at(&self, (c, r): (usize, usize)) -> [u8; 3] {
        let i = 3 * (r * self.w + c);
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }
}

fn decode(bytes: &[u8]) -> Image {
    let mut d = png::Decoder::new(std::io::Cursor::new(bytes));
    d.set_transformations(png::Transformations::EXPAND);
    let mut r = d.read_info().unwrap();
    let geo = r
        .info()
        .uncompressed_latin1_text
        .iter()
        .find(|t| t.keyword == "pointsieve-map")
        .map(|t| t.text.clone())
        .expect("a pointsieve-map text chunk");
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.buffer_size());
    Image {
        w: info.width as usize,
        h: info.height as usize,
        rgb: buf,
        geo,
    }
}

/// The colour of pass 1 (src/map.rs).
const PASS1: [u8; 3] = [0xe0, 0x1b, 0x24];

fn is_grey(c: [u8; 3]) -> bool {
    c[0] == c[1] && c[1] == c[2]
}

fn scene(t: &TempDir, n: usize) -> std::path::PathBuf {
    let p = t.join(&format!("scene-{n}.las"));
    ok(&[
        "synth",
        "scene",
        "-o",
        p.to_str().unwrap(),
        "--points",
        &n.to_string(),
    ]);
    p
}

/// The map's PNG has the size the cloud's extent implies, and pass 1's colour exactly
/// where removed points are (in both views); pixels with only kept points around them
/// are grey.
#[test]
fn png_colours_removed_points_where_they_are() {
    let t = TempDir::new("map-png");
    let input = scene(&t, 60_000);
    let out = t.join("o.las");
    let map = t.join("m.png");
    ok(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--method",
        "sor",
        "--mode",
        "withheld",
        "--map",
        map.to_str().unwrap(),
        "-q",
    ]);
    let img = decode(&std::fs::read(&map).unwrap());
    let g = parse_geo(&img.geo);
    let pts = points(&out);
    let removed = pts.iter().filter(|p| p.1).count();
    assert!(removed > 100, "sor removed only {removed}");

    // The expected frame, from the cloud itself.
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for (p, _) in &pts {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    assert_eq!(g.origin, lo, "the map's origin is the minimum corner");
    let e = [0, 1, 2].map(|a| hi[a] - lo[a]);
    let mpp = (e[0] / 1600.0).max(e[1] / 1000.0);
    assert_eq!(g.mpp, mpp);
    assert_eq!(g.plan[2], ((e[0] / mpp).ceil() as usize).min(1600));
    assert_eq!(g.plan[3], ((e[1] / mpp).ceil() as usize).min(1000));
    assert_eq!(g.side[2], g.plan[2 + g.axis]);
    assert!((80..=360).contains(&g.side[3]), "{g:?}");
    assert!(g.plan[0] + g.plan[2] < img.w && g.side[1] + g.side[3] < img.h);
    assert!(
        img.w <= 1600 + 500 && img.h <= 1000 + 360 + 200,
        "{}x{}",
        img.w,
        img.h
    );

    let mut hit = [HashSet::new(), HashSet::new()];
    for (p, _) in pts.iter().filter(|p| p.1) {
        let (a, b) = pixels(&g, *p);
        hit[0].insert(a);
        hit[1].insert(b);
    }
    for (view, set) in ["plan", "side"].iter().zip(&hit) {
        assert!(set.len() > 50, "{view}: {} removed pixels", set.len());
        for &px in set {
            assert_eq!(img.at(px), PASS1, "{view}: removed point at {px:?}");
        }
    }
    // Kept points with no removed point in their 3 x 3 neighbourhood (the map grows
    // lone removed pixels by one) are grey.
    let near = |set: &HashSet<(usize, usize)>, (c, r): (usize, usize)| {
        (c - 1..=c + 1).any(|cc| (r - 1..=r + 1).any(|rr| set.contains(&(cc, rr))))
    };
    let mut checked = [0, 0];
    for (p, _) in pts.iter().filter(|p| !p.1) {
        let (a, b) = pixels(&g, *p);
        for (i, px) in [a, b].into_iter().enumerate() {
            if !near(&hit[i], px) {
                let c = img.at(px);
                assert!(is_grey(c) && c != [255; 3], "kept point at {px:?}: {c:?}");
                checked[i] += 1;
            }
        }
    }
    assert!(checked[0] > 10_000 && checked[1] > 1_000, "{checked:?}");
}

/// With several passes each removing pass has its own colour, and the legend names
/// each pass's stage and count.
#[test]
fn passes_have_their_own_colours() {
    let t = TempDir::new("map-passes");
    let input = scene(&t, 40_000);
    let out = t.join("o.las");
    let map = t.join("m.png");
    let svg = t.join("m.svg");
    let rep = t.join("r.json");
    for m in [&map, &svg] {
        ok(&[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--method",
            "sor",
            "--passes",
            "3",
            "--sigma",
            "1.5",
            "--map",
            m.to_str().unwrap(),
            "--report",
            rep.to_str().unwrap(),
            "-q",
        ]);
    }
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&rep).unwrap()).unwrap();
    let removing: Vec<(u64, u64)> = r["passes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["pass"].as_u64().unwrap(), p["removed"].as_u64().unwrap()))
        .filter(|p| p.1 > 0)
        .collect();
    assert!(removing.len() >= 2, "{removing:?}");
    let img = decode(&std::fs::read(&map).unwrap());
    let colours: HashSet<[u8; 3]> = img
        .rgb
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    let palette = [[0xe0, 0x1b, 0x24], [0x1c, 0x71, 0xd8], [0xff, 0x8c, 0x00]];
    // The passes that removed points take the colours in order.
    for (rank, (pass, _)) in removing.iter().enumerate() {
        assert!(
            colours.contains(&palette[rank]),
            "pass {pass}'s colour is missing"
        );
    }
    // The SVG's legend is text: each removing pass with its stage and count.
    let s = std::fs::read_to_string(&svg).unwrap();
    for (pass, n) in &removing {
        let n = n.to_string();
        let grouped = if n.len() > 3 {
            format!("{},{}", &n[..n.len() - 3], &n[n.len() - 3..])
        } else {
            n
        };
        let entry = format!("pass {pass} sor: {grouped}");
        assert!(s.contains(&entry), "legend lacks {entry:?}");
    }
}

/// The SVG is one document with the raster as one embedded PNG, vector text, legend and
/// scale bar, and stays small whatever the number of points.
#[test]
fn svg_is_well_formed_and_bounded() {
    let t = TempDir::new("map-svg");
    for n in [5_000, 80_000] {
        let input = scene(&t, n);
        let out = t.join("o.las");
        let map = t.join(&format!("m-{n}.svg"));
        ok(&[
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--method",
            "sor",
            "--map",
            map.to_str().unwrap(),
            "-q",
        ]);
        let s = std::fs::read_to_string(&map).unwrap();
        assert!(s.starts_with("<svg ") && s.trim_end().ends_with("</svg>"));
        assert_eq!(s.matches("<image ").count(), 1);
        assert!(s.contains("href=\"data:image/png;base64,"));
        assert!(s.contains("kept: density (log)"));
        assert!(s.contains("removed, by pass:") && s.contains("pass 1 sor: "));
        // A generated scene has no CRS: its lengths are in coordinate units.
        assert!(s.contains("scale in coordinate units"));
        assert!(s.contains(" coordinate units</text>"), "a scale bar label");
        // Tags balance and no element is drawn per point.
        assert_eq!(s.matches("<text").count(), s.matches("</text>").count());
        assert!(
            s.matches('<').count() < 100,
            "{} elements",
            s.matches('<').count()
        );
        // The embedded raster decodes and carries the frame.
        let b64 = s
            .split("base64,")
            .nth(1)
            .and_then(|r| r.split('"').next())
            .unwrap();
        let img = decode(&unbase64(b64));
        parse_geo(&img.geo);
        // Bounded by the pixels, not the points: at most the base64 of three bytes a
        // pixel plus the text.
        assert!(
            s.len() < img.w * img.h * 3 * 4 / 3 + (64 << 10),
            "{} bytes for {}x{} pixels",
            s.len(),
            img.w,
            img.h
        );
    }
}

fn unbase64(s: &str) -> Vec<u8> {
    const A: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let v: Vec<u32> = s
        .bytes()
        .filter(|&b| b != b'=')
        .map(|b| A.iter().position(|&a| a == b).unwrap() as u32)
        .collect();
    let mut out = Vec::new();
    for c in v.chunks(4) {
        let n = c
            .iter()
            .enumerate()
            .fold(0, |n, (i, &x)| n | x << (18 - 6 * i));
        out.extend_from_slice(&n.to_be_bytes()[1..c.len()]);
    }
    out
}

/// `-o -` with a map: the LAS goes to stdout, the map is written beside.
#[test]
fn map_with_stdout_output() {
    let t = TempDir::new("map-stdout");
    let input = scene(&t, 5_000);
    let map = t.join("m.png");
    let o = ok(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        "-",
        "--method",
        "sor",
        "--map",
        map.to_str().unwrap(),
        "-q",
    ]);
    assert_eq!(&o.stdout[..4], b"LASF");
    let img = decode(&std::fs::read(&map).unwrap());
    assert!(img.w > 100 && img.h > 100);

    // Standard input in, the map titled <stdin> (not by the spool file).
    let svg = t.join("m.svg");
    let o = bin()
        .args(["denoise", "-", "-o", "-", "--method", "sor", "-q", "--map"])
        .arg(&svg)
        .stdin(std::fs::File::open(&input).unwrap())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = std::fs::read_to_string(&svg).unwrap();
    assert!(
        s.contains("removal map: &lt;stdin&gt;"),
        "title names <stdin>"
    );
    assert!(!s.contains("spool"));
}
