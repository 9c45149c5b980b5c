//! The own k-d tree against lean kiddo 6 variants (issue 12), interleaved: each
//! repetition builds every tree once and runs every search once, in turn, so that a
//! shared machine's load affects all alike; then medians. The same variants as the
//! `knn_scene` criterion group in benches/kernels.rs, on a 2-thread rayon pool.
//!
//! The own tree honours the (distance, id) tie-break and deduplicates positions;
//! kiddo does neither, so this compares the search only (the distances agree and are
//! checked). kiddo's trees are built from the points already in Morton order and
//! queried in that order; that sort is timed separately (`kiddo_morton_sort`), while the
//! own build includes its own sort.
//!
//! Usage: `cargo run --release --example knn_lean -- REPS K[,K...] SCENE.las...`; with
//! `KNN_LEAN_OWN=1` in the environment only the own tree is timed (for A/B runs of two
//! builds of the own tree, where kiddo's times would only add load).

#[macro_use]
#[path = "knn_scene_common.rs"]
mod scene;

use pointsieve::core::neighbours::{Index, knn, knn_summary};
use scene::{Imm16, Imm32, Mut16, Mut32, max_rel_diff, morton_sorted, read_las};
use std::collections::BTreeMap;
use std::hint::black_box;
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let usage = "usage: knn_lean REPS K[,K...] SCENE.las...";
    let reps: usize = args.get(1).and_then(|s| s.parse().ok()).expect(usage);
    let ks: Vec<usize> = args
        .get(2)
        .expect(usage)
        .split(',')
        .map(|s| s.parse().expect(usage))
        .collect();
    rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build_global()
        .unwrap();
    println!(
        "# knn_lean: reps {reps}, k {ks:?}, rayon threads {}",
        rayon::current_num_threads()
    );
    let own_only = std::env::var_os("KNN_LEAN_OWN").is_some_and(|v| v == "1");
    for path in &args[3..] {
        let c = read_las(path);
        let n = c.len();
        let (pts, perm) = morton_sorted(&c);
        let all = vec![true; n];
        println!("# {path}: {n} points");
        let mut t: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        let mut tc: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        let mut rec = |name: String, (s, c): (f64, f64)| {
            println!("n {n} {name} {s:.4}s cpu {c:.4}s (load {})", loadavg());
            t.entry(name.clone()).or_default().push(s);
            tc.entry(name).or_default().push(c);
        };
        // Wall and process CPU seconds: on a shared machine the CPU time is the steadier.
        macro_rules! time {
            ($e:expr) => {{
                let (t0, c0) = (Instant::now(), cpu_seconds());
                let r = $e;
                (r, (t0.elapsed().as_secs_f64(), cpu_seconds() - c0))
            }};
        }
        for rep in 0..reps {
            let (index, s) = time!(Index::build(&c));
            rec("build/own".into(), s);
            if own_only {
                for &k in &ks {
                    let (r, s) = time!(knn(&c, &index, k, &all));
                    black_box(r);
                    rec(format!("query_k{k}/own_knn"), s);
                    let (r, s) = time!(knn_summary(&c, &index, k, &all));
                    black_box(r);
                    rec(format!("query_k{k}/own_summary"), s);
                }
                continue;
            }
            let (r, s) = time!(morton_sorted(&c));
            black_box(r);
            rec("build/kiddo_morton_sort".into(), s);
            let (t16, s) = time!(Imm16::new_from_slice(&pts).unwrap());
            rec("build/kiddo_imm_b16".into(), s);
            let (t32, s) = time!(Imm32::new_from_slice(&pts).unwrap());
            rec("build/kiddo_imm_b32".into(), s);
            let (m16, s) = time!(Mut16::new_from_slice(&pts).unwrap());
            rec("build/kiddo_mut_b16".into(), s);
            let (m32, s) = time!(Mut32::new_from_slice(&pts).unwrap());
            rec("build/kiddo_mut_b32".into(), s);
            let (r, s) = time!(
                Imm32::builder()
                    .with_serial_construction()
                    .build_from_slice(&pts)
                    .unwrap()
            );
            black_box(r);
            rec("build/kiddo_imm_b32_serial".into(), s);
            let (index, t16, t32, m16, m32) = (&index, &t16, &t32, &m16, &m32);
            for &k in &ks {
                let mut idx = vec![0u32; n * k];
                let mut d2 = vec![0f64; n * k];
                let (own, s) = time!(knn(&c, index, k, &all));
                rec(format!("query_k{k}/own_knn"), s);
                let (r, s) = time!(knn_summary(&c, index, k, &all));
                black_box(r);
                rec(format!("query_k{k}/own_summary"), s);
                let ((), s) = time!(kiddo_lists!(t16, &pts, k, idx, d2));
                rec(format!("query_k{k}/kiddo_imm_b16"), s);
                if rep == 0 {
                    println!(
                        "# n {n} k {k}: kiddo_imm_b16 vs own distances, max rel diff {:.1e}",
                        max_rel_diff(&own, &perm, &d2, k)
                    );
                }
                let ((), s) = time!(kiddo_lists!(t32, &pts, k, idx, d2));
                rec(format!("query_k{k}/kiddo_imm_b32"), s);
                let (mut mean, mut kth) = (vec![0f64; n], vec![0f64; n]);
                let ((), s) = time!(kiddo_summary!(t32, &pts, k, mean, kth));
                rec(format!("query_k{k}/kiddo_imm_b32_summary"), s);
                black_box((&mean, &kth));
                let ((), s) = time!(kiddo_lists!(m16, &pts, k, idx, d2));
                rec(format!("query_k{k}/kiddo_mut_b16"), s);
                let ((), s) = time!(kiddo_lists!(m32, &pts, k, idx, d2));
                rec(format!("query_k{k}/kiddo_mut_b32"), s);
                if rep == 0 {
                    println!(
                        "# n {n} k {k}: kiddo_mut_b32 vs own distances, max rel diff {:.1e}",
                        max_rel_diff(&own, &perm, &d2, k)
                    );
                }
                black_box((&idx, &d2));
            }
        }
        let med = |v: &[f64]| {
            let mut v = v.to_vec();
            v.sort_by(f64::total_cmp);
            let m = v.len() / 2;
            if v.len() % 2 == 1 {
                v[m]
            } else {
                (v[m - 1] + v[m]) / 2.0
            }
        };
        println!("# medians, n {n} ({reps} reps); ratio = variant / own (> 1: own faster)");
        for (name, v) in &t {
            let base = |t: &BTreeMap<String, Vec<f64>>| {
                if name.starts_with("build/") {
                    med(&t["build/own"])
                } else {
                    let q = name.split('/').next().unwrap();
                    med(&t[&format!("{q}/own_knn")])
                }
            };
            let c = &tc[name];
            println!(
                "median n {n} {name:<32} {:>9.4}s  min {:>9.4}s  ratio {:.2}  cpu {:>9.4}s  ratio {:.2}",
                med(v),
                v.iter().copied().fold(f64::INFINITY, f64::min),
                med(v) / base(&t),
                med(c),
                med(c) / base(&tc)
            );
        }
    }
}

/// CPU seconds (user and system, every thread) of this process so far.
fn cpu_seconds() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; the clock id is a constant the
    // kernel knows.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split(' ').next().unwrap_or("?").to_string())
        .unwrap_or_else(|_| "?".into())
}
