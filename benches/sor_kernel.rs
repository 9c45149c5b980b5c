//! The k-NN kernel of SOR alone: one index over a whole scene (`Index::build`), then
//! `knn_summary` of every point on a rayon pool of THREADS (default 2), REPS times;
//! prints each repetition's build and query seconds (wall, and the thread's CPU) and a checksum of the means (equal
//! checksums: the same bits). Used to A/B changes to crates/core/src/neighbours.rs.
//!
//! Usage: `cargo run --release --example sor_kernel -- REPS K SCENE.las`

#[macro_use]
#[allow(dead_code)]
#[path = "knn_scene_common.rs"]
mod scene;

use pointsieve::core::neighbours::{Index, knn_summary};
use std::time::Instant;

/// CPU nanoseconds of the calling thread so far (Linux schedstat): unlike wall time,
/// not inflated by other processes on a loaded machine.
fn thread_cpu() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .map_or(f64::NAN, |ns| ns * 1e-9)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let usage = "usage: sor_kernel REPS K SCENE.las";
    let reps: usize = args.get(1).and_then(|s| s.parse().ok()).expect(usage);
    let k: usize = args.get(2).and_then(|s| s.parse().ok()).expect(usage);
    let c = scene::read_las(args.get(3).expect(usage));
    let threads = std::env::var("THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let sel = vec![true; c.len()];
    for r in 0..reps {
        let (t, c0) = (Instant::now(), thread_cpu());
        let index = Index::build(&c);
        let (build, build_cpu) = (t.elapsed().as_secs_f64(), thread_cpu() - c0);
        let t = Instant::now();
        // On one thread, its CPU time is the query's; on more, it is not printed.
        let (s, query_cpu) = pool.install(|| {
            let c0 = thread_cpu();
            let s = knn_summary(&c, &index, k, &sel);
            (s, thread_cpu() - c0)
        });
        let query = t.elapsed().as_secs_f64();
        let sum = s
            .mean
            .iter()
            .chain(&s.kth)
            .fold(0u64, |h, m| h.rotate_left(5) ^ m.to_bits());
        println!(
            "rep {r}: build {build:.3} s, query {query:.3} s, checksum {sum:016x}, cpu build {build_cpu:.3} query {query_cpu:.3}"
        );
    }
}
