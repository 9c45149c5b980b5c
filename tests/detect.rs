//! The adaptive rule's detectors on crafted clouds with known answers.

mod common;
use common::*;
use std::collections::BTreeSet;

/// A gently rough ground plane (100 m × 100 m), ids 0..n.
fn ground(n: usize, r: &mut Lcg) -> Vec<[f64; 3]> {
    (0..n)
        .map(|_| {
            let (x, y) = (r.next() * 100.0, r.next() * 100.0);
            [x, y, 0.02 * (x * 0.3).sin() + 0.01 * r.next()]
        })
        .collect()
}

/// Blobs of `m` points in a ball of radius `rad` around `c`.
fn blob(c: [f64; 3], m: usize, rad: f64, r: &mut Lcg) -> Vec<[f64; 3]> {
    let mut out = Vec::new();
    while out.len() < m {
        let d = [0, 1, 2].map(|_| (r.next() * 2.0 - 1.0) * rad);
        if d.iter().map(|v| v * v).sum::<f64>() <= rad * rad {
            out.push([c[0] + d[0], c[1] + d[1], c[2] + d[2]]);
        }
    }
    out
}

fn removed_ids(t: &TempDir, input: &std::path::Path, extra: &[&str]) -> BTreeSet<u64> {
    let out = t.join("o.las");
    let mut args = vec![
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "-q",
        "--mode",
        "classify",
        "--class",
        "31",
    ];
    args.extend_from_slice(extra);
    ok(&args);
    let (f, recs) = records(&out);
    recs.iter()
        .filter(|r| f.header.format.class(r) == 31)
        .map(|r| f64::from_le_bytes(r[20..28].try_into().unwrap()) as u64)
        .collect()
}

/// Floating blobs of 10–50 points are removed whole by the cluster pass; a detached flat
/// patch of the same size (a piece of roof, say) and the ground stay.
#[test]
fn the_cluster_pass_removes_floating_blobs_and_keeps_flat_pieces() {
    let t = TempDir::new("clusters");
    let mut r = Lcg(11);
    let mut pts = ground(30_000, &mut r);
    let n_ground = pts.len();
    let mut blobs = BTreeSet::new();
    for (i, m) in [12usize, 25, 40, 50].iter().enumerate() {
        let c = [15.0 + 20.0 * i as f64, 50.0, 6.0];
        for p in blob(c, *m, 0.25, &mut r) {
            blobs.insert(pts.len() as u64);
            pts.push(p);
        }
    }
    // A flat 1 m × 1 m patch of 40 points, 6 m up, far from the blobs.
    let patch: BTreeSet<u64> = (0..40)
        .map(|i| {
            pts.push([
                50.0 + (i % 8) as f64 * 0.14,
                80.0 + (i / 8) as f64 * 0.2,
                6.0,
            ]);
            pts.len() as u64 - 1
        })
        .collect();
    let input = t.join("in.las");
    write_las(&input, &pts, None, None);
    let got = removed_ids(&t, &input, &[]);
    let found = got.intersection(&blobs).count();
    assert_eq!(found, blobs.len(), "every blob point removed");
    assert!(got.is_disjoint(&patch), "the flat patch is kept");
    let ground_lost = got.iter().filter(|&&i| (i as usize) < n_ground).count();
    assert!(
        ground_lost * 200 < n_ground,
        "{ground_lost} ground points removed"
    );
}

/// Regression (issue 29): blobs of 65–150 points a few spacings above a surface (dust,
/// insects, a bird flock near a crown) were never judged, since components of more than 60
/// members counted as structure. They go now; the ground stays.
#[test]
fn the_cluster_pass_removes_large_blobs_near_the_surface() {
    let t = TempDir::new("clusters-near");
    let mut r = Lcg(29);
    // Ground spacing about 0.3 m (nearest neighbour); blobs of radius 0.4-0.6 m with
    // their lowest points 1.5-3 m (5-10 spacings) above it.
    let mut pts = ground(30_000, &mut r);
    let n_ground = pts.len();
    let mut blobs = BTreeSet::new();
    for (i, (m, rad, z)) in [
        (65usize, 0.4, 2.0),
        (90, 0.5, 2.5),
        (120, 0.6, 3.5),
        (150, 0.6, 3.0),
    ]
    .iter()
    .enumerate()
    {
        let c = [15.0 + 20.0 * i as f64, 40.0, *z];
        for p in blob(c, *m, *rad, &mut r) {
            blobs.insert(pts.len() as u64);
            pts.push(p);
        }
    }
    let input = t.join("in.las");
    write_las(&input, &pts, None, None);
    let got = removed_ids(&t, &input, &[]);
    let found = got.intersection(&blobs).count();
    assert_eq!(found, blobs.len(), "every blob point removed");
    let ground_lost = got.iter().filter(|&&i| (i as usize) < n_ground).count();
    assert!(
        ground_lost * 200 < n_ground,
        "{ground_lost} ground points removed"
    );
}

/// Regression (issue 29, round 3): small, wide blobs (15–24 points, radius 1.5–2
/// ground spacings) 3–5 spacings above the ground are only 3–5 of their own spacings
/// away, and the ground points below have some of their members among their 16 nearest:
/// the gap and reach tests kept them. They are denser than the ground, so they go now.
/// The ground keeps its edges: its boundary points are sparser than the rest of the
/// ground, but no sparser than the boundary around them (7f9a87e removed 39 of them).
#[test]
fn blobs_denser_than_the_ground_just_above_it_are_removed_and_its_edges_kept() {
    let t = TempDir::new("clusters-dense-near");
    let mut r = Lcg(29);
    // Ground spacing about 0.29 m (nearest neighbour).
    let mut pts = ground(30_000, &mut r);
    let n_ground = pts.len();
    let mut blobs = Vec::new();
    for (i, (m, rad, z)) in [
        (15usize, 0.45, 1.4),
        (18, 0.5, 1.5),
        (20, 0.55, 1.7),
        (24, 0.6, 1.8),
    ]
    .iter()
    .enumerate()
    {
        let c = [15.0 + 20.0 * i as f64, 40.0, *z];
        let ids: BTreeSet<u64> = blob(c, *m, *rad, &mut r)
            .into_iter()
            .map(|p| {
                pts.push(p);
                pts.len() as u64 - 1
            })
            .collect();
        blobs.push(ids);
    }
    let input = t.join("in.las");
    write_las(&input, &pts, None, None);
    let got = removed_ids(&t, &input, &[]);
    // The smallest and sparsest (15 points in 0.45 m) is as dense as the ground: kept.
    for b in &blobs[1..] {
        assert!(b.is_subset(&got), "a blob of {} points kept", b.len());
    }
    let ground_lost = got.iter().filter(|&&i| (i as usize) < n_ground).count();
    assert!(ground_lost < 15, "{ground_lost} ground points removed");
}

/// A clean rough surface loses almost nothing by default, while the paper's rule cuts
/// its Gaussian tail (issue 14: about 12 % of a clean cylinder).
#[test]
fn a_clean_surface_loses_almost_nothing_by_default() {
    let t = TempDir::new("clean");
    let mut r = Lcg(5);
    let pts: Vec<[f64; 3]> = (0..10_000)
        .map(|_| {
            let a = r.next() * std::f64::consts::TAU;
            let h = r.next() * 4.0;
            [a.cos(), a.sin(), h]
        })
        .collect();
    let input = t.join("cyl.las");
    write_las(&input, &pts, None, None);
    let adaptive = removed_ids(&t, &input, &[]);
    let paper = removed_ids(&t, &input, &["--threshold", "paper"]);
    assert!(adaptive.len() < 100, "{} of 10,000 removed", adaptive.len());
    assert!(
        paper.len() > 500,
        "the paper's rule removed only {}",
        paper.len()
    );
}

/// Flags of the adaptive rule are refused with the paper's rule and with other methods.
#[test]
fn rule_flags_belong_to_their_rule() {
    let t = TempDir::new("ruleflags");
    let input = t.join("in.las");
    write_las(&input, &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], None, None);
    let out = t.join("o.las");
    for (args, flag) in [
        (
            vec!["--threshold", "paper", "--eps-floor", "0.5"],
            "--eps-floor",
        ),
        (
            vec!["--threshold", "paper", "--clusters", "off"],
            "--clusters",
        ),
        (
            vec!["--method", "sor", "--threshold", "paper"],
            "--threshold",
        ),
        (vec!["--method", "radius", "--k", "5"], "--k"),
        (vec!["--radius", "2"], "--radius"),
    ] {
        let mut a = vec![
            "denoise",
            input.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ];
        a.extend(args.iter().copied());
        let o = run(&a);
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(flag), "{args:?}: {err}");
    }
}
