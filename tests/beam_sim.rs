//! The mixed-pixel test (`core::beam`) on one small simulated scan (`benches/scan_sim.rs`):
//! a clean scan (one-ray footprint) loses at most 1 % (the goal, measured at ≤ 0.03 % in
//! BENCHMARKS.md §9), and on the same scene with mixed pixels it finds some with a
//! precision above 0.5 (measured 0.887 over seeds 11..13; a floor against regressions,
//! not the goal of 0.9, which is missed).

#[allow(dead_code)]
#[path = "../benches/scan_sim.rs"]
mod scan_sim;

use pointsieve::core::beam::{BeamParams, angular_step, mixed_pixels};
use scan_sim::{Rng, Sim, Truth, scan, scene};

#[test]
fn mixed_pixels_are_found_and_clean_scans_keep_their_points() {
    let mut rng = Rng::new(7);
    let station = [0.0, 0.0, 1.5];
    let sc = scene(&mut rng, 60, &[station]);
    let sim = Sim {
        az: (0.0, 1.5),
        ..Sim::default()
    };
    let p = BeamParams::default();
    let (pts, _, _) = scan(&sc, station, &Sim { sub: 1, ..sim }, &mut rng);
    let step = angular_step(station, &pts, 0.05).unwrap();
    let f = mixed_pixels(station, &pts, step, &p);
    let lost = f.iter().filter(|&&x| x).count();
    assert!(
        lost * 100 <= pts.len(),
        "clean scan: {lost} of {}",
        pts.len()
    );
    let (pts, truth, _) = scan(&sc, station, &sim, &mut rng);
    let f = mixed_pixels(station, &pts, step, &p);
    let tp = (0..pts.len())
        .filter(|&i| f[i] && truth[i] == Truth::Mixed)
        .count();
    let fp = (0..pts.len())
        .filter(|&i| f[i] && truth[i] == Truth::Surface)
        .count();
    assert!(tp > 0 && tp * 2 > tp + fp, "tp {tp}, fp {fp}");
}
