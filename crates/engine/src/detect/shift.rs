//! The paper's shift score over the global graph (SPEC §1 steps 3–7).
//!
//! With every point's exact k-NN list in the [`Graph`], the rest of the method needs
//! no spatial queries: ε–k neighbourhoods and their weights come from the lists, the
//! λ/μ steps are sparse products over the whole cloud in store order (neighbours sit in
//! nearby slots, so memory access stays local), and each shift is the displacement along
//! the normal of the smoothed neighbourhood. Nothing here depends on a chunk plan.

use super::clusters;
use super::sor::{gaussian_threshold, sor_sweep, too_few};
use super::{Detector, Needs, Rule};
use crate::Slot;
use crate::engine::PassCx;
use crate::graph::{BLOCK, Graph};
use crate::scratch::{Scratch, ScratchVec};
use pointsieve_core::Result;
use pointsieve_core::clusters::ClusterRule;
use pointsieve_core::detect::{hood_weights, plane_z_scores};
use pointsieve_core::normal::pca_normal;
use pointsieve_core::normal::plane_z;
use pointsieve_core::params::{ShiftKind, ShiftParams, ShiftRule};
use pointsieve_core::points::dist2;
use pointsieve_core::smooth::{Hoods, smooth};
use pointsieve_core::stats::Moments;
use rayon::prelude::*;

/// Working arrays of the shift method, by slot, reused from pass to pass.
pub struct ShiftWork {
    size: ScratchVec<u16>,
    w: ScratchVec<f64>,
    pos: [ScratchVec<f64>; 3],
    spare: [ScratchVec<f64>; 3],
    score: ScratchVec<f64>,
}

impl ShiftWork {
    /// Arrays for `points` slots and lists of `k`.
    pub fn new(points: usize, k: usize, scratch: &Scratch) -> Result<ShiftWork> {
        let f = |name: &str| scratch.alloc::<f64>(points, name);
        Ok(ShiftWork {
            size: scratch.alloc::<u16>(points, "hood-size.bin")?,
            w: scratch.alloc::<f64>(points * k, "hood-w.bin")?,
            pos: [
                f("smooth-a-x.bin")?,
                f("smooth-a-y.bin")?,
                f("smooth-a-z.bin")?,
            ],
            spare: [
                f("smooth-b-x.bin")?,
                f("smooth-b-y.bin")?,
                f("smooth-b-z.bin")?,
            ],
            score: f("shift.bin")?,
        })
    }

    /// Computes the shift of every alive slot from the original positions `orig`
    /// (by slot), the graph and the pass's ε. Read them with [`ShiftWork::scores`].
    pub fn run(
        &mut self,
        orig: [&[f64]; 3],
        graph: &Graph,
        alive: &[u8],
        eps: f64,
        p: &ShiftParams,
    ) {
        let k = graph.k;
        let (nbr, len) = graph.arrays();
        let [ox, oy, oz] = orig;
        // Neighbourhoods and weights.
        self.size
            .as_mut_slice()
            .par_chunks_mut(BLOCK)
            .zip(self.w.as_mut_slice().par_chunks_mut(BLOCK * k))
            .enumerate()
            .for_each(|(b, (size, w))| {
                let mut d = vec![0.0; k];
                for t in 0..size.len() {
                    let s = b * BLOCK + t;
                    if alive[s] == 0 {
                        size[t] = 0;
                        continue;
                    }
                    let l = len[s] as usize;
                    let ps = [ox[s], oy[s], oz[s]];
                    for (dj, &j) in d.iter_mut().zip(&nbr[s * k..s * k + l]) {
                        let j = j.index();
                        *dj = dist2(ps, [ox[j], oy[j], oz[j]]).sqrt();
                    }
                    size[t] = hood_weights(&d[..l], eps, &mut w[t * k..t * k + k]) as u16;
                }
            });
        let hoods = Hoods {
            stride: k,
            size: self.size.as_slice(),
            idx: nbr,
            w: self.w.as_slice(),
        };
        // Smoothing, on copies of the positions.
        let [px, py, pz] = &mut self.pos;
        let [sx, sy, sz] = &mut self.spare;
        let (px, py, pz) = (px.as_mut_slice(), py.as_mut_slice(), pz.as_mut_slice());
        px.copy_from_slice(ox);
        py.copy_from_slice(oy);
        pz.copy_from_slice(oz);
        smooth(
            [px, py, pz],
            [sx.as_mut_slice(), sy.as_mut_slice(), sz.as_mut_slice()],
            &hoods,
            &p.factors(),
        );
        // Shifts: the displacement along the normal of the smoothed neighbourhood.
        let (px, py, pz) = (&*px, &*py, &*pz);
        let shift = p.shift;
        self.score
            .as_mut_slice()
            .par_chunks_mut(BLOCK)
            .enumerate()
            .for_each(|(b, out)| {
                for (t, o) in out.iter_mut().enumerate() {
                    let s = b * BLOCK + t;
                    if alive[s] == 0 {
                        *o = 0.0;
                        continue;
                    }
                    let disp = [px[s] - ox[s], py[s] - oy[s], pz[s] - oz[s]];
                    let full = (disp[0] * disp[0] + disp[1] * disp[1] + disp[2] * disp[2]).sqrt();
                    let normal = match shift {
                        ShiftKind::Full => None,
                        ShiftKind::Normal => {
                            let nb = hoods.of(s);
                            pca_normal(nb.len() + 1, |t| {
                                let j = if t == 0 { s } else { nb[t - 1].index() };
                                [px[j], py[j], pz[j]]
                            })
                        }
                    };
                    *o = match normal {
                        Some(nv) => (disp[0] * nv[0] + disp[1] * nv[1] + disp[2] * nv[2]).abs(),
                        None => full,
                    };
                }
            });
    }

    /// Shift per slot (0 for slots that were not alive).
    pub fn scores(&self) -> &[f64] {
        self.score.as_slice()
    }

    /// Smoothed positions per slot.
    pub fn smoothed(&self) -> [&[f64]; 3] {
        [
            self.pos[0].as_slice(),
            self.pos[1].as_slice(),
            self.pos[2].as_slice(),
        ]
    }
}

/// The shift detector. With [`ShiftRule::Paper`] it is SPEC §1: passes of (graph
/// brought up to date, ε from its k-th distances, λ/μ smoothing, shifts along the
/// normals, T = m + c·σ) until `passes` or a pass that removes nothing.
///
/// With the default [`ShiftRule::Adaptive`] a run has phases:
/// 1. **clusters**: small detached blobs of the mutual k-NN graph, removed whole;
/// 2. **shift** passes with T = max(m + c·σ, a·ε); the first also removes the density
///    outliers (mean distance to the 16 nearest above its mean + 4σ); later ones cut
///    only while the tail above T is heavier than three times what the fitted Gaussian
///    predicts (a clean but rough surface's own tail is not);
/// 3. **plane** rounds: points whose distance off the plane of their 32 nearest
///    neighbours exceeds 6 times those neighbours' own spread across it, until a round
///    removes nothing (at most 3).
///
/// Every statistic is an exact global merge, so the result is the in-core one.
pub struct Shift {
    p: ShiftParams,
    passes: usize,
    work: ShiftWork,
    /// The cluster pass's working arrays (label and size per slot), until it ran.
    clusters: Option<(ScratchVec<u32>, ScratchVec<u32>)>,
    phase: Phase,
    /// ε of the last shift pass (scales the plane test's spread floor).
    eps: f64,
    /// The plane rounds' working arrays by slot: each point's 32nd-neighbour distance
    /// from the round that last computed it, and which points to compute.
    plane: Option<(ScratchVec<f64>, ScratchVec<u8>)>,
}

/// Where an adaptive run is.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Clusters,
    Shift(usize),
    Plane(usize),
    Done,
}

/// Neighbours of the density test, and its c.
const DENSITY_K: usize = 16;
const DENSITY_SIGMA: f64 = 4.0;
/// A later shift pass cuts only if more points lie above T than this many times the
/// Gaussian tail 1 − Φ(3) predicts.
const TAIL_FACTOR: f64 = 3.0;
const GAUSS_TAIL_3: f64 = 0.001_349_898_031_630_094_6;
/// Neighbours, threshold and rounds of the plane test.
const PLANE_K: usize = 32;
const PLANE_Z: f64 = 6.0;
const PLANE_ROUNDS: usize = 3;

impl Shift {
    /// A detector with validated parameters and working arrays for `slots` points.
    pub fn new(p: ShiftParams, passes: usize, slots: usize, scratch: &Scratch) -> Result<Shift> {
        let work = ShiftWork::new(slots, p.k, scratch)?;
        let clusters = match p.rule {
            ShiftRule::Adaptive { clusters: true, .. } => Some((
                scratch.alloc::<u32>(slots, "cluster-label.bin")?,
                scratch.alloc::<u32>(slots, "cluster-size.bin")?,
            )),
            _ => None,
        };
        let plane = match p.rule {
            ShiftRule::Adaptive { .. } => Some((
                scratch.alloc::<f64>(slots, "plane-reach.bin")?,
                scratch.alloc::<u8>(slots, "plane-pick.bin")?,
            )),
            ShiftRule::Paper => None,
        };
        let phase = if clusters.is_some() {
            Phase::Clusters
        } else {
            Phase::Shift(0)
        };
        Ok(Shift {
            p,
            passes,
            work,
            clusters,
            phase,
            eps: 0.0,
            plane,
        })
    }

    fn adaptive(&self) -> bool {
        matches!(self.p.rule, ShiftRule::Adaptive { .. })
    }

    /// The phase after the shift passes.
    fn after_shift(&self) -> Phase {
        if self.adaptive() {
            Phase::Plane(0)
        } else {
            Phase::Done
        }
    }

    /// Density outliers of the alive points: mean distance to the 16 nearest above
    /// its mean + 4σ (one SOR sweep into the score array).
    fn density(&self, cx: &mut PassCx) -> Result<Vec<Slot>> {
        // The pass's reported halo stays the graph sweep's.
        let halo = cx.report.halo;
        let m = sor_sweep(cx, DENSITY_K)?;
        let m = cx.reduce("density", m)?;
        cx.report.halo = halo;
        let t = gaussian_threshold(
            m.mean(cx.fp()),
            m.std_dev(cx.fp()),
            DENSITY_SIGMA,
            cx.quantum(),
        );
        Ok(cx.slots_above(t))
    }

    /// One round of the plane test. The first round computes every alive point; later
    /// ones only the points that may have lost a neighbour in the round before (one
    /// removed within their 32nd-neighbour distance): the others have the same 32
    /// nearest, so the same score, bit for bit, and keep it.
    fn plane(&mut self, cx: &mut PassCx, eps: f64, round: usize) -> Result<Rule> {
        let k = PLANE_K;
        // The spread floor: a coordinate step (exactly coplanar neighbours would make
        // any rounding off the plane infinite), or a tiny fraction of ε without one.
        let floor = cx.quantum().max(1e-9 * eps).max(f64::MIN_POSITIVE);
        let (reach, pick) = self
            .plane
            .as_mut()
            .expect("the adaptive rule allocates the plane arrays");
        cx.alive_slots(pick.as_mut_slice());
        // A shard step starts each pass anew (no reach of the round before, and its store
        // holds only the alive points): it computes every alive point, which gives the
        // same scores, as the skip is exact.
        if round > 0 && !cx.is_shard() {
            let gone = cx.removed_in(cx.pass() - 1);
            let axes = cx.store().axes();
            let r = reach.as_slice();
            pick.as_mut_slice()
                .par_iter_mut()
                .enumerate()
                .with_min_len(4096)
                .for_each(|(s, p)| {
                    if *p == 0 {
                        return;
                    }
                    let x = [axes[0][s], axes[1][s], axes[2][s]];
                    let d = r[s];
                    let bound = d * d * (1.0 + 1e-9);
                    let from = gone.partition_point(|q| q[0] < x[0] - d);
                    let hit = gone[from..]
                        .iter()
                        .take_while(|q| q[0] <= x[0] + d)
                        .any(|q| dist2(x, *q) <= bound);
                    *p = hit as u8;
                });
        }
        let halo = cx.knn_halo(k);
        cx.report.halo = halo;
        // Chunks keep every core point's 32-NN list: plan them for that (planned for
        // the graph's k = 10, the default peaked at 88 MB of heap under 64 MiB).
        cx.plan_for(Needs::Graph { k });
        let m = cx.sweep_some(
            halo,
            Some(pick.as_slice()),
            Some(reach.as_mut_slice()),
            |c, idx, select| plane_z_scores(c, idx, k, floor, select),
            |store, state, gid, pos, reach| {
                let nn = store.knn_exact(pos, gid, k, state, reach);
                let axes = store.axes();
                let z = plane_z(
                    pos,
                    nn.len(),
                    |t| {
                        let s = nn[t].2.index();
                        [axes[0][s], axes[1][s], axes[2][s]]
                    },
                    floor,
                );
                let r = if nn.len() == k {
                    nn[k - 1].0.sqrt()
                } else {
                    f64::INFINITY
                };
                (z, r)
            },
        )?;
        // Merged (and, in a shard, every owned point's 32 nearest certified) before the
        // rule judges the scores.
        let m = cx.reduce("plane", m)?;
        cx.report.mean = m.mean(cx.fp());
        cx.report.std_dev = m.std_dev(cx.fp());
        cx.report.gaussian_threshold = PLANE_Z;
        Ok(Rule::Above(PLANE_Z))
    }
}

impl Detector for Shift {
    fn name(&self) -> &'static str {
        "shift"
    }

    fn needs(&self) -> Needs {
        Needs::Graph { k: self.p.k }
    }

    fn max_passes(&self) -> usize {
        if self.adaptive() {
            self.clusters.is_some() as usize + self.passes + PLANE_ROUNDS
        } else {
            self.passes
        }
    }

    fn judged(&mut self, removed: u64) -> bool {
        self.phase = match self.phase {
            Phase::Clusters => Phase::Shift(0),
            Phase::Shift(i) if removed == 0 || i + 1 >= self.passes => self.after_shift(),
            Phase::Shift(i) => Phase::Shift(i + 1),
            Phase::Plane(i) if removed == 0 || i + 1 >= PLANE_ROUNDS => Phase::Done,
            Phase::Plane(i) => Phase::Plane(i + 1),
            Phase::Done => Phase::Done,
        };
        self.phase != Phase::Done
    }

    fn replay(&mut self, removed: u64, eps: f64) -> bool {
        // The cluster and shift passes set ε (the plane rounds use the last one's).
        if matches!(self.phase, Phase::Clusters | Phase::Shift(_)) {
            self.eps = eps;
        }
        self.judged(removed)
    }

    fn pass(&mut self, cx: &mut PassCx) -> Result<Rule> {
        let k = self.p.k;
        let alive = cx.report.alive;
        if alive
            <= k.max(if matches!(self.phase, Phase::Plane(_)) {
                PLANE_K
            } else {
                0
            }) as u64
        {
            cx.warn(too_few(cx.pass(), alive, k));
            return Ok(Rule::Stop);
        }
        if let Phase::Plane(round) = self.phase {
            cx.report.stage = "plane".into();
            return self.plane(cx, self.eps, round);
        }
        let halo = cx.knn_halo(k);
        cx.report.halo = halo;
        // Bring the graph up to date (ε from its k-th distances), then the method over
        // the whole graph.
        let (m1, queries) = cx.update_graph(halo)?;
        // ε: the mean k-th distance, exact once each list is.
        let m1 = cx.reduce_graph("eps", m1, 0)?;
        cx.report.knn_queries = queries;
        let eps = m1.mean(cx.fp());
        cx.report.eps = eps;
        self.eps = eps;
        if !cx.smooth_only()
            && self.phase == Phase::Clusters
            && let Some((mut labels, mut sizes)) = self.clusters.take()
        {
            // The cluster pass (first, once): blobs go before they bias m and σ.
            cx.report.stage = "clusters".into();
            let found = clusters::find(cx, &ClusterRule::default(), &mut labels, &mut sizes)?;
            return Ok(Rule::Listed(found));
        }
        if eps <= 0.0 {
            let pass = cx.pass();
            cx.warn(format!(
                "pass {pass}: ε = 0 (every point has k duplicates): nothing could be judged"
            ));
            return Ok(Rule::Stop);
        }
        let first = self.phase == Phase::Shift(0);
        // The density test of the adaptive rule's first shift pass is measured on the
        // same points as the shifts (it uses the score array first).
        let dense = if self.adaptive() && first && !cx.smooth_only() {
            Some(self.density(cx)?)
        } else {
            None
        };
        {
            let (graph, alive) = cx
                .graph()
                .expect("the engine keeps a graph for Needs::Graph");
            self.work.run(cx.store().axes(), graph, alive, eps, &self.p);
        }
        let keep = cx.smooth_only().then(|| self.work.smoothed());
        let m2 = cx.put_scores(self.work.scores(), keep);
        // A shift depends on the lists of every point its smoothing steps reach, and its
        // normal on its neighbours' smoothed positions: one hop more.
        let m2 = cx.reduce_graph("shift-scores", m2, self.p.steps() + 1)?;
        let (mean, sd) = (m2.mean(cx.fp()), m2.std_dev(cx.fp()));
        cx.report.mean = mean;
        cx.report.std_dev = sd;
        let mut t = gaussian_threshold(mean, sd, self.p.sigma, cx.quantum());
        cx.report.gaussian_threshold = t;
        if let ShiftRule::Adaptive { eps_floor, .. } = self.p.rule {
            // A rough clean surface has a wide Gaussian tail of its own: no shift below
            // a·ε (a fraction of the typical k-NN radius) is judged noise.
            t = t.max(eps_floor * eps);
        }
        if cx.smooth_only() {
            cx.report.threshold = t;
            return Ok(Rule::Stop);
        }
        if let Some(dense) = dense {
            return Ok(Rule::AboveOrListed(t, dense));
        }
        if self.adaptive() {
            let own = Moments {
                n: cx.count_above(t),
                ..Moments::default()
            };
            let above = cx.reduce("tail", own)?.n;
            if (above as f64) <= TAIL_FACTOR * GAUSS_TAIL_3 * alive as f64 {
                // The tail is no heavier than a clean surface's: the shift phase ends.
                cx.report.threshold = t;
                cx.report.stage = "shift (tail within 3x the Gaussian's: not cut)".into();
                return Ok(Rule::Skip);
            }
        }
        Ok(Rule::Above(t))
    }
}

#[cfg(test)]
mod direct_tests {
    use super::ShiftWork;
    use crate::graph::Graph;
    use crate::scratch::Scratch;
    use pointsieve_core::detect::kth_distance;
    use pointsieve_core::ids::PointId;
    use pointsieve_core::neighbours::Index;
    use pointsieve_core::params::ShiftParams;
    use pointsieve_core::points::Points;

    /// A small bumpy plane with two outliers, ids deliberately not in order.
    fn tiny() -> Points {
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
        let id = (0..n as u64).map(|i| PointId((i * 17) % 101)).collect();
        Points::whole(x, y, z, id)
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
        let p = ShiftParams {
            k,
            ..ShiftParams::paper()
        };
        // Brute-force k-NN with (distance, id) order.
        let nn: Vec<Vec<(f64, usize)>> = (0..n)
            .map(|i| {
                let mut v: Vec<(f64, PointId, usize)> = (0..n)
                    .filter(|&j| j != i)
                    .map(|j| {
                        (
                            pointsieve_core::points::dist2(c.pos(i), c.pos(j)).sqrt(),
                            c.id[j],
                            j,
                        )
                    })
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
            graph.set(i, knn.of(i).iter().map(|&j| crate::Slot(j)));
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
        let fp = pointsieve_core::stats::FixedPoint::for_extent(15.0);
        let mut mo = pointsieve_core::stats::Moments::default();
        got.iter().for_each(|&v| mo.push(fp.quantise(v)));
        assert!((mo.mean(&fp) - m).abs() < 1e-9);
        assert!((mo.std_dev(&fp) - sd).abs() < 1e-9);
    }
}
