//! The scores computed on one chunk: k-th neighbour distance (for ε), SOR and radius.
//!
//! Each function takes a loaded [`Chunk`], computes what it can and reports, for every
//! core point, a score and whether that score is certainly the in-core one. Nothing
//! here knows about files, other chunks or merging. The shift method's smoothing runs
//! over the global graph instead (see [`crate::shift`]).

use crate::chunk::Chunk;
use crate::neighbours::{Index, Knn, knn, knn_summary};

/// Per-point outcome of a chunk (entries are meaningful for core points only).
#[derive(Debug, Clone, Default)]
pub struct Scores {
    /// The score (k-th distance, shift, mean distance or neighbour count).
    pub value: Vec<f64>,
    /// True where the score equals the in-core result.
    pub valid: Vec<bool>,
    /// Where known, an upper bound of the k-th neighbour distance (the chunk's own
    /// k-th distance: the true k nearest can only be nearer), else infinity. Exact
    /// searches for uncertified points start from it.
    pub reach: Vec<f64>,
}

impl Scores {
    fn new(n: usize) -> Scores {
        Scores {
            value: vec![0.0; n],
            valid: vec![false; n],
            reach: vec![f64::INFINITY; n],
        }
    }
}

/// Distance to the k-th neighbour of every core point (for the global ε, and SOR's halo).
/// `valid` is false where the k-NN could not be certified or the point has < k neighbours.
pub fn kth_distance(chunk: &Chunk, index: &Index, k: usize) -> (Scores, Knn) {
    let knn = knn(chunk, index, k, &chunk.core);
    let n = chunk.len();
    let mut s = Scores::new(n);
    for i in 0..n {
        if chunk.core[i] {
            if let Some(d) = knn.kth(i) {
                s.value[i] = d;
                s.reach[i] = d;
            }
            s.valid[i] = knn.certified[i];
        }
    }
    (s, knn)
}

/// SOR score: mean distance to the k neighbours of every core point.
pub fn sor_scores(chunk: &Chunk, index: &Index, k: usize) -> Scores {
    let nn = knn_summary(chunk, index, k, &chunk.core);
    let n = chunk.len();
    let mut s = Scores::new(n);
    for i in 0..n {
        if chunk.core[i] && nn.len[i] > 0 {
            s.value[i] = nn.mean[i];
            s.valid[i] = nn.certified[i];
            s.reach[i] = nn.kth[i];
        }
    }
    s
}

/// Radius score: number of other points within `r`.
pub fn radius_scores(chunk: &Chunk, index: &Index, r: f64) -> Scores {
    let n = chunk.len();
    let mut s = Scores::new(n);
    let mut tmp = Vec::new();
    for i in 0..n {
        if chunk.core[i] {
            s.value[i] = index.count_within(i, r, &mut tmp) as f64;
            s.valid[i] = chunk.region.is_everything() || chunk.region.clearance(chunk.pos(i)) > r;
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::chunk::Chunk;
    use crate::config::Params;
    use crate::graph::Graph;
    use crate::shift::ShiftWork;
    use crate::store::Scratch;

    /// A small bumpy plane with two outliers, ids deliberately not in order.
    fn tiny() -> Chunk {
        let mut x = Vec::new();
        let mut y = Vec::new();
        let mut z = Vec::new();
        for i in 0..7 {
            for j in 0..6 {
                x.push(i as f64 * 0.5 + 0.03 * ((i * j) % 3) as f64);
                y.push(j as f64 * 0.5);
                z.push(0.02 * ((i + 2 * j) % 4) as f64);
            }
        }
        x.push(1.5);
        y.push(1.2);
        z.push(1.0); // outlier above the plane
        x.push(9.0);
        y.push(9.0);
        z.push(3.0); // far isolated outlier
        let n = x.len();
        let id = (0..n as u64).map(|i| (i * 17) % 101).collect();
        Chunk::whole(x, y, z, id)
    }

    /// Independent smallest-eigenvector: analytic eigenvalues of the 3×3 covariance,
    /// then the null space of (C − λI) by the largest cross product of its rows.
    /// `None` when the middle eigenvalue is ≤ 1e-9 of the largest (collinear points).
    fn normal_analytic(c: [[f64; 3]; 3]) -> Option<[f64; 3]> {
        let p1 = c[0][1].powi(2) + c[0][2].powi(2) + c[1][2].powi(2);
        let q = (c[0][0] + c[1][1] + c[2][2]) / 3.0;
        let p2 = (c[0][0] - q).powi(2) + (c[1][1] - q).powi(2) + (c[2][2] - q).powi(2) + 2.0 * p1;
        let p = (p2 / 6.0).sqrt();
        let mut b = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                b[i][j] = (c[i][j] - if i == j { q } else { 0.0 }) / p;
            }
        }
        let det = b[0][0] * (b[1][1] * b[2][2] - b[1][2] * b[2][1])
            - b[0][1] * (b[1][0] * b[2][2] - b[1][2] * b[2][0])
            + b[0][2] * (b[1][0] * b[2][1] - b[1][1] * b[2][0]);
        let r = (det / 2.0).clamp(-1.0, 1.0);
        let phi = r.acos() / 3.0;
        let l_min = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
        let l_max = q + 2.0 * p * phi.cos();
        let l_mid = 3.0 * q - l_min - l_max;
        if l_mid <= 1e-9 * l_max {
            return None;
        }
        let m: Vec<[f64; 3]> = (0..3)
            .map(|i| [0, 1, 2].map(|j| c[i][j] - if i == j { l_min } else { 0.0 }))
            .collect();
        let cross = |a: [f64; 3], b: [f64; 3]| {
            [
                a[1] * b[2] - a[2] * b[1],
                a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0],
            ]
        };
        let cands = [cross(m[0], m[1]), cross(m[0], m[2]), cross(m[1], m[2])];
        let best = cands
            .iter()
            .max_by(|a, b| {
                let na: f64 = a.iter().map(|v| v * v).sum();
                let nb: f64 = b.iter().map(|v| v * v).sum();
                na.total_cmp(&nb)
            })
            .unwrap();
        let n = best.iter().map(|v| v * v).sum::<f64>().sqrt();
        Some(best.map(|v| v / n))
    }

    #[test]
    fn one_pass_matches_a_direct_computation() {
        let c = tiny();
        let n = c.len();
        let k = 6;
        let p = Params {
            k,
            ..Params::default()
        };
        // Brute-force k-NN with (distance, id) order.
        let nn: Vec<Vec<(f64, usize)>> = (0..n)
            .map(|i| {
                let mut v: Vec<(f64, u64, usize)> = (0..n)
                    .filter(|&j| j != i)
                    .map(|j| (crate::chunk::dist2(c.pos(i), c.pos(j)).sqrt(), c.id[j], j))
                    .collect();
                v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                v.into_iter().take(k).map(|(d, _, j)| (d, j)).collect()
            })
            .collect();
        let eps: f64 = nn.iter().map(|l| l[k - 1].0).sum::<f64>() / n as f64;
        let index = Index::build(&c);
        let (kth, _) = kth_distance(&c, &index, k);
        let eps_engine: f64 = kth.value.iter().sum::<f64>() / n as f64;
        assert!((eps - eps_engine).abs() < 1e-12);
        // ε–k neighbourhoods with fallback, weights, λ/μ smoothing.
        let hood: Vec<Vec<(f64, usize)>> = nn
            .iter()
            .map(|l| {
                let inside: Vec<(f64, usize)> = l.iter().copied().filter(|e| e.0 <= eps).collect();
                if inside.is_empty() { l.clone() } else { inside }
            })
            .collect();
        assert!(hood[n - 1].len() == k, "far outlier falls back to its k-NN");
        let w: Vec<Vec<f64>> = hood
            .iter()
            .map(|h| {
                let phi: Vec<f64> = h.iter().map(|e| 1.0 / e.0.max(1e-9 * eps)).collect();
                let s: f64 = phi.iter().sum();
                phi.iter().map(|f| f / s).collect()
            })
            .collect();
        let mut x: Vec<[f64; 3]> = (0..n).map(|i| c.pos(i)).collect();
        for _ in 0..p.iterations {
            for f in [p.lambda, p.mu] {
                let prev = x.clone();
                for i in 0..n {
                    let mut d = [0.0; 3];
                    for (e, wij) in hood[i].iter().zip(&w[i]) {
                        for a in 0..3 {
                            d[a] += wij * (prev[e.1][a] - prev[i][a]);
                        }
                    }
                    for a in 0..3 {
                        x[i][a] = prev[i][a] + f * d[a];
                    }
                }
            }
        }
        let shifts: Vec<f64> = (0..n)
            .map(|i| {
                let set: Vec<[f64; 3]> = std::iter::once(x[i])
                    .chain(hood[i].iter().map(|e| x[e.1]))
                    .collect();
                let disp = [0, 1, 2].map(|a| x[i][a] - c.pos(i)[a]);
                if set.len() < 3 {
                    return disp.iter().map(|v| v * v).sum::<f64>().sqrt();
                }
                let m = set.len() as f64;
                let mean = [0, 1, 2].map(|a| set.iter().map(|q| q[a]).sum::<f64>() / m);
                let mut cov = [[0.0; 3]; 3];
                for q in &set {
                    for r in 0..3 {
                        for s in 0..3 {
                            cov[r][s] += (q[r] - mean[r]) * (q[s] - mean[s]);
                        }
                    }
                }
                match normal_analytic(cov) {
                    Some(nv) => (disp[0] * nv[0] + disp[1] * nv[1] + disp[2] * nv[2]).abs(),
                    None => disp.iter().map(|v| v * v).sum::<f64>().sqrt(),
                }
            })
            .collect();
        // The engine's path: the whole chunk's k-NN into a graph, then the shift method.
        let heap = Scratch::heap();
        let (_, knn) = kth_distance(&c, &index, k);
        let mut graph = Graph::new(n, k, &heap).unwrap();
        for i in 0..n {
            graph.set(i, knn.of(i).iter().copied());
        }
        let alive = vec![1u8; n];
        let mut work = ShiftWork::new(n, k, &heap).unwrap();
        work.run([&c.x, &c.y, &c.z], &graph, &alive, eps_engine, &p);
        let got = work.scores();
        for i in 0..n {
            assert!(
                (got[i] - shifts[i]).abs() < 1e-9,
                "point {i}: engine {} direct {}",
                got[i],
                shifts[i]
            );
        }
        let m = shifts.iter().sum::<f64>() / n as f64;
        let sd = (shifts.iter().map(|s| (s - m).powi(2)).sum::<f64>() / n as f64).sqrt();
        let t = m + p.sigma * sd;
        let removed: Vec<usize> = (0..n).filter(|&i| shifts[i] > t).collect();
        // Both outliers are caught by the threshold, and the engine's statistics agree.
        assert!(
            removed.contains(&(n - 1)) && removed.contains(&(n - 2)),
            "{removed:?}"
        );
        let fp = crate::stats::FixedPoint::for_extent(15.0);
        let mut mo = crate::stats::Moments::default();
        got.iter().for_each(|&v| mo.push(fp.quantise(v)));
        assert!((mo.mean(&fp) - m).abs() < 1e-9);
        assert!((mo.std_dev(&fp) - sd).abs() < 1e-9);
    }
}
