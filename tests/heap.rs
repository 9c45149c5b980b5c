//! The adaptive default's heap stays near its budget when the cluster pass's reach test
//! spans many points (issue #15). Its own test binary: the peak is the process's
//! RssAnon, sampled while the run goes on, so nothing else may run beside it.

use pointsieve::RunContext;
use pointsieve::config::MethodOptions;
use pointsieve::memory::{PointsRun, denoise_points};

/// The process's anonymous resident memory (heap, stacks), in bytes.
fn rss_anon() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    let line = s
        .lines()
        .find(|l| l.starts_with("RssAnon:"))
        .expect("RssAnon in /proc/self/status");
    let kb: u64 = line
        .split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .expect("RssAnon in kB");
    kb * 1024
}

/// Runs `f` while a thread samples RssAnon every millisecond; returns its result and
/// the highest sample above the one before `f` started.
fn peak_during<T>(f: impl FnOnce() -> T) -> (T, u64) {
    let start = rss_anon();
    let done = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|s| {
        let sampler = s.spawn(|| {
            let mut peak = start;
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                peak = peak.max(rss_anon());
                std::thread::sleep(std::time::Duration::from_millis(1));
            }
            peak.max(rss_anon())
        });
        let out = f();
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        let peak = sampler.join().expect("sampler");
        (out, peak.saturating_sub(start))
    })
}

/// A 60 × 60 plane of 360,000 points (10 cm apart, a little relief) and, 6 m above its
/// middle, a detached blob of 10 points: the blob's 10th neighbours lie on the plane, so
/// its reach test covers a box about 50 m wide, most of the plane.
fn plane_and_blob() -> (Vec<[f64; 3]>, std::ops::Range<usize>) {
    let mut xyz = Vec::new();
    for i in 0..600u64 {
        for j in 0..600u64 {
            let z = 0.01 * ((i * 7 + j * 13) % 5) as f64;
            xyz.push([i as f64 * 0.1, j as f64 * 0.1, z]);
        }
    }
    let blob = xyz.len()..xyz.len() + 10;
    for t in 0..10u64 {
        let f = |m: u64| ((t * m) % 11) as f64 / 11.0 * 0.2;
        xyz.push([30.0 + f(3), 30.0 + f(5), 6.0 + f(7)]);
    }
    (xyz, blob)
}

#[test]
fn the_cluster_pass_heap_does_not_grow_with_its_reach_box() {
    let (xyz, blob) = plane_and_blob();
    let params = MethodOptions::default()
        .params()
        .expect("the default method");
    let mut how = PointsRun::new(params);
    how.threads = 2;
    how.memory = 16 << 20;
    how.validate().expect("valid run");
    let cx = RunContext::quiet();
    let (res, peak) = peak_during(|| denoise_points(&xyz, None, &how, &cx));
    let res = res.expect("the run");
    eprintln!("heap growth during the run: {:.1} MB", peak as f64 / 1e6);
    // The blob went in the cluster pass (so its reach test ran, over the big box).
    assert_eq!(res.passes[0].stage, "clusters");
    for i in blob {
        assert_eq!(res.state[i].removed_pass(), Some(1), "blob point {i}");
    }
    // Loading that box with its index and 16-NN lists grew the heap by 48 MB (10 MB
    // with the batched exact searches).
    assert!(
        peak < 28 << 20,
        "heap grew by {} MB under a 16 MiB budget",
        peak >> 20
    );
}
