//! Criterion benchmarks of the kernels: k-NN (index build and queries), λ/μ smoothing
//! over a graph, the 3×3 eigen-solver, the exact statistics merge, and the whole shift
//! computation over a graph. Run with `cargo bench --bench kernels`.
//!
//! `knn_scene` (issue 12) compares the own tree with lean kiddo 6 variants on generated
//! scenes, in one run, on a 2-thread rayon pool: set `KNN_SCENES=a.las,b.las` (and
//! optionally `KNN_KS=10,16`); without it the group is skipped. See benches/floor.sh.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use pointsieve::core::ids::PointId;
use pointsieve::core::neighbours::knn_summary;
use pointsieve::core::neighbours::{Index, knn};
use pointsieve::core::normal::{eigen_sym3, pca_normal, smallest_eigen};
use pointsieve::core::params::ShiftParams;
use pointsieve::core::points::Points;
use pointsieve::core::smooth::{Hoods, factors, smooth};
use pointsieve::core::stats::{FixedPoint, Moments};
use pointsieve::engine::Slot;
use pointsieve::engine::detect::shift::{Region, ShiftWork};
use pointsieve::engine::graph::Graph;
use pointsieve::engine::scratch::Scratch;
use std::hint::black_box;
use std::time::Duration;

#[macro_use]
#[path = "knn_scene_common.rs"]
mod scene;
use scene::{Imm16, Imm32, Mut16, Mut32, max_rel_diff, morton_sorted, read_las};

/// A bumpy 100 m × 100 m surface of `n` points with 1 % outliers, in shuffled order.
fn surface(n: usize) -> Points {
    let mut s = 0x2545_F491_4F6C_DD1Du64;
    let mut r = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let (mut x, mut y, mut z) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..n {
        let (a, b) = (r() * 100.0, r() * 100.0);
        let h = (a * 0.1).sin() + (b * 0.07).cos() + 0.02 * r();
        x.push(a);
        y.push(b);
        z.push(if i % 100 == 0 { h + 5.0 * r() } else { h });
    }
    Points::whole(x, y, z, (0..n as u64).map(PointId).collect())
}

/// The k-NN graph of `c`, with slot = index in `c`.
fn graph_of(c: &Points, k: usize) -> Graph {
    let index = Index::build(c);
    let nn = knn(c, &index, k, &vec![true; c.len()]);
    let mut g = Graph::new(c.len(), k, &Scratch::heap()).unwrap();
    for i in 0..c.len() {
        g.set(i, nn.of(i).iter().map(|&j| Slot(j)));
    }
    g
}

fn bench_knn(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("knn");
    for n in [20_000usize, 200_000] {
        let c = surface(n);
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::new("index_build", n), &c, |b, c| {
            b.iter(|| black_box(Index::build(c)))
        });
        let index = Index::build(&c);
        let all = vec![true; n];
        g.bench_with_input(BenchmarkId::new("query_k10", n), &c, |b, c| {
            b.iter(|| black_box(knn(c, &index, 10, &all)))
        });
    }
    g.finish();
}

fn bench_smooth(cr: &mut Criterion) {
    let n = 200_000;
    let k = 10;
    let c = surface(n);
    let graph = graph_of(&c, k);
    let nbr = graph.lists().rows();
    let len: Vec<u16> = (0..n).map(|s| graph.of(s).len() as u16).collect();
    let w = vec![1.0 / k as f64; n * k];
    let hoods = Hoods {
        stride: k,
        size: &len,
        idx: nbr,
        w: &w,
    };
    let f = factors(true, 0.5, -0.53, 10);
    let mut g = cr.benchmark_group("smooth");
    g.throughput(Throughput::Elements((n * f.len()) as u64));
    g.bench_function("taubin_20_steps_200k", |b| {
        let start: Vec<[f64; 3]> = (0..n).map(|i| [c.x[i], c.y[i], c.z[i]]).collect();
        let mut p = start.clone();
        let mut s = vec![[0.0; 3]; n];
        b.iter(|| {
            p.copy_from_slice(&start);
            smooth(&mut p, &mut s, &hoods, &f);
            black_box(p[0])
        })
    });
    g.finish();
}

fn bench_eigen(cr: &mut Criterion) {
    let c = surface(11);
    let mut g = cr.benchmark_group("eigen");
    g.bench_function("eigen_sym3", |b| {
        let m = [2.0, 0.3, 0.1, 1.5, 0.2, 0.01];
        b.iter(|| black_box(eigen_sym3(black_box(&m))))
    });
    g.bench_function("smallest_eigen_closed_form", |b| {
        let m = [2.0, 0.3, 0.1, 1.5, 0.2, 0.01];
        b.iter(|| black_box(smallest_eigen(black_box(&m))))
    });
    g.bench_function("pca_normal_11_points", |b| {
        b.iter(|| black_box(pca_normal(11, |i| c.pos(i))))
    });
    g.finish();
}

fn bench_stats(cr: &mut Criterion) {
    let fp = FixedPoint::for_extent(150.0);
    let vals: Vec<u64> = (0..1_000_000u64)
        .map(|i| fp.quantise((i % 977) as f64 * 1e-3))
        .collect();
    let mut g = cr.benchmark_group("stats");
    g.throughput(Throughput::Elements(vals.len() as u64));
    g.bench_function("push_1m", |b| {
        b.iter(|| {
            let mut m = Moments::default();
            vals.iter().for_each(|&q| m.push(q));
            black_box(m)
        })
    });
    g.bench_function("merge_1000_parts", |b| {
        let parts: Vec<Moments> = vals
            .chunks(1000)
            .map(|c| {
                let mut m = Moments::default();
                c.iter().for_each(|&q| m.push(q));
                m
            })
            .collect();
        b.iter(|| {
            let mut m = Moments::default();
            parts.iter().for_each(|p| m.merge(p));
            black_box(m)
        })
    });
    g.finish();
}

fn bench_shift(cr: &mut Criterion) {
    let n = 200_000;
    // The old `Params::default()` (the paper's values); run reads k, the smoother and
    // the shift measure only.
    let p = ShiftParams::paper();
    let c = surface(n);
    let graph = graph_of(&c, p.k);
    let alive = vec![1u8; n];
    let mut work = ShiftWork::new(&Scratch::heap());
    let mut out = vec![0.0; n];
    let whole = [Region::of_runs(std::iter::once(0..n))];
    let mut g = cr.benchmark_group("shift");
    g.throughput(Throughput::Elements(n as u64));
    g.sample_size(10);
    g.bench_function("weights_smooth_normals_200k", |b| {
        b.iter(|| {
            work.run(
                [&c.x, &c.y, &c.z],
                &graph,
                &alive,
                0.5,
                &p,
                &whole,
                None,
                &mut out,
                false,
                &pointsieve::core::run::Cancel::new(),
            )
            .unwrap();
            black_box(out[0])
        })
    });
    g.finish();
}

fn bench_knn_scene(cr: &mut Criterion) {
    let Ok(scenes) = std::env::var("KNN_SCENES") else {
        eprintln!("knn_scene: KNN_SCENES not set, skipped");
        return;
    };
    let ks: Vec<usize> = std::env::var("KNN_KS")
        .unwrap_or_else(|_| "10,16".into())
        .split(',')
        .map(|s| s.trim().parse().expect("KNN_KS"))
        .collect();
    // Two threads (criterion's group cannot move into a pool's `install`, so this is
    // rayon's global pool; kiddo's parallel build and the queries all run on it).
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build_global();
    eprintln!("knn_scene: rayon threads {}", rayon::current_num_threads());
    let mut g = cr.benchmark_group("knn_scene");
    g.sample_size(10);
    g.warm_up_time(Duration::from_secs(1));
    g.measurement_time(Duration::from_secs(4));
    for path in scenes.split(',') {
        let c = read_las(path);
        let n = c.len();
        eprintln!("knn_scene: {path}: {n} points");
        g.throughput(Throughput::Elements(n as u64));
        let (pts, perm) = morton_sorted(&c);
        // Builds. The own build includes its Morton sort and deduplication (serial, on
        // one thread); kiddo builds from points already in Morton order (their sort is
        // `kiddo_morton_sort`). kiddo's `new_from_slice` builds in parallel on the
        // current pool from 262,144 points on; `serial` forces its serial build.
        {
            g.bench_function(BenchmarkId::new("build/own", n), |b| {
                b.iter(|| black_box(Index::build(&c)))
            });
            g.bench_function(BenchmarkId::new("build/kiddo_morton_sort", n), |b| {
                b.iter(|| black_box(morton_sorted(&c)))
            });
            macro_rules! builds {
                ($($name:literal, $t:ty);*) => {$(
                    g.bench_function(BenchmarkId::new(concat!("build/", $name), n), |b| {
                        b.iter(|| black_box(<$t>::new_from_slice(&pts).unwrap()))
                    });
                    g.bench_function(BenchmarkId::new(concat!("build/", $name, "_serial"), n), |b| {
                        b.iter(|| black_box(<$t>::builder().with_serial_construction()
                            .build_from_slice(&pts).unwrap()))
                    });
                )*};
            }
            builds!("kiddo_imm_b16", Imm16; "kiddo_imm_b32", Imm32;
                    "kiddo_mut_b16", Mut16; "kiddo_mut_b32", Mut32);
        }
        let index = Index::build(&c);
        let t16 = Imm16::new_from_slice(&pts).unwrap();
        let t32 = Imm32::new_from_slice(&pts).unwrap();
        let m16 = Mut16::new_from_slice(&pts).unwrap();
        let m32 = Mut32::new_from_slice(&pts).unwrap();
        let all = vec![true; n];
        for &k in &ks {
            let own = knn(&c, &index, k, &all);
            let mut idx = vec![0u32; n * k];
            let mut d2 = vec![0f64; n * k];
            {
                // The searches agree on the distances before anything is timed.
                kiddo_lists!(&t16, &pts, k, idx, d2);
                eprintln!(
                    "knn_scene: n {n} k {k}: kiddo_imm_b16 vs own, max rel diff {:.1e}",
                    max_rel_diff(&own, &perm, &d2, k)
                );
                kiddo_lists!(&m32, &pts, k, idx, d2);
                eprintln!(
                    "knn_scene: n {n} k {k}: kiddo_mut_b32 vs own, max rel diff {:.1e}",
                    max_rel_diff(&own, &perm, &d2, k)
                );
                g.bench_function(BenchmarkId::new(format!("query_k{k}/own_knn"), n), |b| {
                    b.iter(|| black_box(knn(&c, &index, k, &all)))
                });
                g.bench_function(
                    BenchmarkId::new(format!("query_k{k}/own_summary"), n),
                    |b| b.iter(|| black_box(knn_summary(&c, &index, k, &all))),
                );
                g.bench_function(
                    BenchmarkId::new(format!("query_k{k}/kiddo_imm_b16"), n),
                    |b| {
                        b.iter(|| {
                            kiddo_lists!(&t16, &pts, k, idx, d2);
                            black_box(d2[0])
                        })
                    },
                );
                g.bench_function(
                    BenchmarkId::new(format!("query_k{k}/kiddo_imm_b32"), n),
                    |b| {
                        b.iter(|| {
                            kiddo_lists!(&t32, &pts, k, idx, d2);
                            black_box(d2[0])
                        })
                    },
                );
                g.bench_function(
                    BenchmarkId::new(format!("query_k{k}/kiddo_imm_b32_summary"), n),
                    |b| {
                        let (mut mean, mut kth) = (vec![0f64; n], vec![0f64; n]);
                        b.iter(|| {
                            kiddo_summary!(&t32, &pts, k, mean, kth);
                            black_box(mean[0])
                        })
                    },
                );
                g.bench_function(
                    BenchmarkId::new(format!("query_k{k}/kiddo_mut_b16"), n),
                    |b| {
                        b.iter(|| {
                            kiddo_lists!(&m16, &pts, k, idx, d2);
                            black_box(d2[0])
                        })
                    },
                );
                g.bench_function(
                    BenchmarkId::new(format!("query_k{k}/kiddo_mut_b32"), n),
                    |b| {
                        b.iter(|| {
                            kiddo_lists!(&m32, &pts, k, idx, d2);
                            black_box(d2[0])
                        })
                    },
                );
            }
        }
    }
    g.finish();
}

criterion_group!(
    kernels,
    bench_knn_scene,
    bench_knn,
    bench_smooth,
    bench_eigen,
    bench_stats,
    bench_shift
);
criterion_main!(kernels);
