//! k-nearest neighbours with an exact, global tie-break.
//!
//! Real lidar has many duplicate coordinates and many equal distances (quantised
//! coordinates), so "the k nearest" is only well defined with a tie-break: we order
//! candidates by (squared distance, global id). Duplicates are collapsed into unique
//! positions first, so a cloud of a million identical points costs O(k) per query
//! instead of O(n), and one search serves every point at a position.
//!
//! The index is a k-d tree of our own over the unique positions (median splits on the
//! widest axis, tight boxes, small leaves stored as arrays per axis). Every point of a
//! chunk is queried, so queries are made leaf by leaf: the points of one leaf walk the
//! tree together, pruned by box-to-box distance, and test each visited leaf against
//! their own bound. All distances are computed here with [`dist2`], and the box bounds
//! are exact lower bounds of it in floating point, so ties at the cut-off are settled
//! without any slack. (It replaced kiddo, which answered one query at a time and
//! allocated per query: benches/results/BENCHMARKS-2026-12-14-to-17.md §8.)

use crate::points::{Points, dist2};
use rayon::prelude::*;

/// Unique positions per leaf at most. A leaf's points search together, so larger leaves
/// share more of the tree walk and scan more positions a visited leaf: on the 2M-point
/// scene (SOR, k = 16, 6 interleaved runs each) 32 beat 8, 16, 48 and 64 (wall medians
/// 4.0-4.1 s against 4.2-4.4 s for 16), and at 20M 43-44 s against 45-48 s.
const LEAF: usize = 32;

/// Leaves per parallel task.
const TASK_LEAVES: usize = 32;

/// A tree node: a tight bounding box and either a range of tree-ordered positions
/// (leaf, `left == 0`) or two children at `left` and `left + 1`.
#[derive(Debug, Clone, Copy)]
struct Node {
    lo: [f64; 3],
    hi: [f64; 3],
    begin: u32,
    end: u32,
    left: u32,
}

/// Spatial index over the unique positions of a chunk.
pub struct Index {
    /// Unique positions in tree order, per axis.
    ux: Vec<f64>,
    uy: Vec<f64>,
    uz: Vec<f64>,
    /// `members[start[u]..start[u + 1]]` are the chunk indices at unique position u, by id.
    start: Vec<u32>,
    members: Vec<u32>,
    /// Unique position of each chunk point.
    of_point: Vec<u32>,
    nodes: Vec<Node>,
    /// Leaf node numbers in tree order.
    leaves: Vec<u32>,
}

/// Interleaves the low 21 bits of three integers (a Morton / Z-order code).
fn morton3(v: [u64; 3]) -> u64 {
    fn spread(mut x: u64) -> u64 {
        x &= 0x1f_ffff;
        x = (x | (x << 32)) & 0x1f00000000ffff;
        x = (x | (x << 16)) & 0x1f0000ff0000ff;
        x = (x | (x << 8)) & 0x100f00f00f00f00f;
        x = (x | (x << 4)) & 0x10c30c30c30c30c3;
        (x | (x << 2)) & 0x1249249249249249
    }
    spread(v[0]) | (spread(v[1]) << 1) | (spread(v[2]) << 2)
}

/// One neighbour candidate: squared distance, global id, chunk index.
type Cand = (f64, u64, u32);

/// Squared distance from `q` to the box `[lo, hi]`: never more than [`dist2`] from `q`
/// to any point in the box, in floating point too (rounding is monotonic, and the
/// terms are summed in the same order).
#[inline]
fn box_dist2(q: [f64; 3], lo: &[f64; 3], hi: &[f64; 3]) -> f64 {
    // Without branches (they mispredict): at most one of the two differences is
    // positive, and it is the gap.
    let g = |a: usize| (lo[a] - q[a]).max(q[a] - hi[a]).max(0.0);
    let (gx, gy, gz) = (g(0), g(1), g(2));
    gx * gx + gy * gy + gz * gz
}

/// Squared distance between two boxes: a lower bound of [`dist2`] between any point of
/// one and any point of the other, in floating point too.
#[inline]
fn box_box_dist2(a: &Node, b: &Node) -> f64 {
    let g = |x: usize| (b.lo[x] - a.hi[x]).max(a.lo[x] - b.hi[x]).max(0.0);
    let (gx, gy, gz) = (g(0), g(1), g(2));
    gx * gx + gy * gy + gz * gz
}

/// The search state of one unique position: candidates found so far, unordered, that
/// hold every other unique position nearer than the cut-off (and some beyond it since
/// the last [`Query::cut_back`]); once cut back, `need` points counted with multiplicity
/// plus every tie at the cut-off. Appending and cutting back now and then costs less
/// than keeping a sorted list: most candidates that pass the cut-off are dropped later.
struct Query {
    /// (squared distance, unique position, its multiplicity).
    best: Vec<(f64, u32, u32)>,
    /// Points in `best`, with multiplicity.
    total: usize,
    cut: f64,
    need: usize,
}

/// Candidates a list may hold beyond `need` before it is cut back (checked after each
/// leaf scan, so a list holds at most this plus a leaf). A cut-back costs a selection
/// over the list; more slack means fewer of them but a looser cut-off for the pruning.
fn slack(need: usize) -> usize {
    // 2 × need was as fast as or a little faster than 1 × and ½ × at k = 32 on a
    // generated 200k-point scene (benches/knn_lean; BENCHMARKS §7, branch speed3).
    (2 * need).max(8)
}

/// A squared distance's sort key: for the non-negative floats that squared distances
/// are, the order of the bits is the order of the values (and a cheaper comparison).
#[inline]
fn key(e: &(f64, u32, u32)) -> u64 {
    e.0.to_bits()
}

impl Query {
    /// Keeps the candidates with distance at most D, the least distance at which they
    /// hold `need` points counted with multiplicity (every tie at D stays), and makes D
    /// the cut-off. Needs `total >= need > 0`. Which candidates stay depends only on
    /// the set offered, not on its order.
    fn cut_back(&mut self) {
        let (need, best) = (self.need, &mut self.best);
        if self.total == best.len() {
            // Every multiplicity 1 (the usual case): a selection, then the ties of the
            // need-th distance from the rest.
            let (_, &mut (dk, _, _), _) = best.select_nth_unstable_by_key(need - 1, key);
            let mut w = need;
            for r in need..best.len() {
                if best[r].0 == dk {
                    best.swap(w, r);
                    w += 1;
                }
            }
            best.truncate(w);
            self.total = w;
            self.cut = dk;
            return;
        }
        best.sort_unstable_by_key(key);
        let (mut j, mut held) = (0, 0);
        while held < need {
            held += best[j].2 as usize;
            j += 1;
        }
        let dk = best[j - 1].0;
        while j < best.len() && best[j].0 == dk {
            held += best[j].2 as usize;
            j += 1;
        }
        best.truncate(j);
        self.total = held;
        self.cut = dk;
    }

    /// Cuts back if the list holds `need` points and either has no cut-off yet or more
    /// than [`slack`] candidates beyond `need`.
    #[inline]
    fn maybe_cut_back(&mut self) {
        if self.total >= self.need
            && (self.cut == f64::INFINITY || self.best.len() >= self.need + slack(self.need))
        {
            self.cut_back();
        }
    }

    /// The finished list: cut back, then ordered by distance (equal distances in any
    /// order: only the distances matter to the users of `best`).
    fn finish(&mut self) {
        if self.total >= self.need {
            self.cut_back();
        }
        self.best.sort_unstable_by_key(key);
    }
}

impl Index {
    /// Builds the index over all points of the chunk.
    pub fn build(chunk: &Points) -> Index {
        let n = chunk.len();
        let order = morton_order(chunk);
        let (uniq, first) = unique_positions(chunk, &order);
        let nu = uniq.len();
        // The tree permutes the unique positions; then everything is renumbered into
        // tree order so that leaves are contiguous.
        let mut perm: Vec<u32> = (0..nu as u32).collect();
        let mut nodes = Vec::with_capacity(2 * nu / LEAF + 2);
        if nu > 0 {
            nodes.push(Node {
                lo: [0.0; 3],
                hi: [0.0; 3],
                begin: 0,
                end: nu as u32,
                left: 0,
            });
            build_node(&mut nodes, &mut perm, &uniq, 0);
        }
        let mut ux = Vec::with_capacity(nu);
        let mut uy = Vec::with_capacity(nu);
        let mut uz = Vec::with_capacity(nu);
        let mut start = Vec::with_capacity(nu + 1);
        let mut members = Vec::with_capacity(n);
        let mut of_point = vec![0u32; n];
        for (t, &u) in perm.iter().enumerate() {
            let p = uniq[u as usize];
            ux.push(p[0]);
            uy.push(p[1]);
            uz.push(p[2]);
            start.push(members.len() as u32);
            for &i in &order[first[u as usize] as usize..first[u as usize + 1] as usize] {
                members.push(i);
                of_point[i as usize] = t as u32;
            }
        }
        start.push(n as u32);
        let mut leaves: Vec<u32> = (0..nodes.len() as u32)
            .filter(|&i| nodes[i as usize].left == 0)
            .collect();
        leaves.sort_unstable_by_key(|&i| nodes[i as usize].begin);
        Index {
            ux,
            uy,
            uz,
            start,
            members,
            of_point,
            nodes,
            leaves,
        }
    }

    #[inline]
    fn upos(&self, t: usize) -> [f64; 3] {
        [self.ux[t], self.uy[t], self.uz[t]]
    }

    #[inline]
    fn mult(&self, t: usize) -> usize {
        (self.start[t + 1] - self.start[t]) as usize
    }

    fn members_of(&self, u: usize) -> &[u32] {
        &self.members[self.start[u] as usize..self.start[u + 1] as usize]
    }

    /// Offers every position of leaf `node` to query `q` (at unique position `t`), if
    /// the leaf's box is within the query's cut-off.
    #[inline(always)]
    fn scan(&self, node: &Node, t: usize, q: &mut Query) {
        let p = self.upos(t);
        if box_dist2(p, &node.lo, &node.hi) <= q.cut {
            self.scan_leaf(node, t, p, q);
        }
    }

    /// Offers every position of leaf `node` to query `q` (at unique position `t`, `p`).
    #[inline(never)]
    fn scan_leaf(&self, node: &Node, t: usize, p: [f64; 3], q: &mut Query) {
        let (b, e) = (node.begin as usize, node.end as usize);
        let (xs, ys, zs) = (&self.ux[b..e], &self.uy[b..e], &self.uz[b..e]);
        // All distances first (a loop the compiler vectorises), then the rare offers.
        let mut d = [0f64; LEAF];
        for j in 0..xs.len() {
            d[j] = dist2(p, [xs[j], ys[j], zs[j]]);
        }
        for (j, &dj) in d[..xs.len()].iter().enumerate() {
            if dj <= q.cut && b + j != t {
                let m = self.mult(b + j) as u32;
                q.best.push((dj, (b + j) as u32, m));
                q.total += m as usize;
            }
        }
        q.maybe_cut_back();
    }

    /// Runs the searches of the unique positions of leaf `leaf` together.
    fn search_leaf(&self, leaf: usize, qs: &mut [Query], stack: &mut Vec<(u32, f64)>) {
        let l = self.nodes[leaf];
        let qs = &mut qs[..(l.end - l.begin) as usize];
        for (t, q) in (l.begin as usize..).zip(qs.iter_mut()) {
            if q.need > 0 {
                self.scan(&l, t, q);
            }
        }
        // Each query's cut-off (-inf for those not searched: no box is that near), so
        // that the test of a visited leaf against all of them is one loop without
        // branches, which the compiler vectorises.
        let (b0, nq) = (l.begin as usize, qs.len());
        let mut cuts = [f64::NEG_INFINITY; LEAF];
        for (c, q) in cuts.iter_mut().zip(qs.iter()) {
            if q.need > 0 {
                *c = q.cut;
            }
        }
        let (qx, qy, qz) = (
            &self.ux[b0..b0 + nq],
            &self.uy[b0..b0 + nq],
            &self.uz[b0..b0 + nq],
        );
        let worst = |cuts: &[f64; LEAF]| cuts.iter().fold(f64::NEG_INFINITY, |m, &c| m.max(c));
        let mut bound = worst(&cuts);
        stack.clear();
        stack.push((0, 0.0));
        while let Some((n, lb)) = stack.pop() {
            if lb > bound {
                continue;
            }
            let node = &self.nodes[n as usize];
            if node.left == 0 {
                if n as usize != leaf {
                    let mut near = [false; LEAF];
                    for j in 0..nq {
                        let p = [qx[j], qy[j], qz[j]];
                        near[j] = box_dist2(p, &node.lo, &node.hi) <= cuts[j];
                    }
                    for j in 0..nq {
                        if near[j] {
                            let q = &mut qs[j];
                            self.scan_leaf(node, b0 + j, [qx[j], qy[j], qz[j]], q);
                            cuts[j] = q.cut;
                        }
                    }
                    bound = worst(&cuts);
                }
                continue;
            }
            let (a, b) = (node.left, node.left + 1);
            let da = box_box_dist2(&l, &self.nodes[a as usize]);
            let db = box_box_dist2(&l, &self.nodes[b as usize]);
            // Nearer child on top of the stack.
            let (near, far) = if da <= db {
                ((a, da), (b, db))
            } else {
                ((b, db), (a, da))
            };
            if far.1 <= bound {
                stack.push(far);
            }
            if near.1 <= bound {
                stack.push(near);
            }
        }
        for q in qs.iter_mut() {
            if q.need > 0 {
                q.finish();
            }
        }
    }

    /// The k nearest other points of chunk point `i`, ordered by (distance, id), into
    /// `out`, given the finished search `q` of its unique position.
    fn expand(&self, chunk: &Points, i: usize, k: usize, q: &Query, out: &mut Vec<Cand>) {
        out.clear();
        let t = self.of_point[i] as usize;
        for &j in self.members_of(t) {
            if j as usize != i {
                out.push((0.0, chunk.id[j as usize].0, j));
                if out.len() == k {
                    return;
                }
            }
        }
        let base = out.len();
        for &(d, u, _) in &q.best {
            for &j in self.members_of(u as usize) {
                out.push((d, chunk.id[j as usize].0, j));
            }
        }
        // Already in distance order; only equal distances may need their ids ordered.
        let tail = &mut out[base..];
        if !tail.is_sorted_by(|a, b| a.0 < b.0 || (a.0 == b.0 && a.1 <= b.1)) {
            tail.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        }
        out.truncate(k);
    }

    /// Unique positions with squared distance ≤ `r2` from `q`, with their distances.
    fn within(&self, q: [f64; 3], r2: f64, out: &mut Vec<(f64, u32)>, stack: &mut Vec<u32>) {
        out.clear();
        if self.nodes.is_empty() {
            return;
        }
        stack.clear();
        stack.push(0);
        while let Some(n) = stack.pop() {
            let node = &self.nodes[n as usize];
            if box_dist2(q, &node.lo, &node.hi) > r2 {
                continue;
            }
            if node.left == 0 {
                for s in node.begin as usize..node.end as usize {
                    let d = dist2(q, self.upos(s));
                    if d <= r2 {
                        out.push((d, s as u32));
                    }
                }
            } else {
                stack.push(node.left);
                stack.push(node.left + 1);
            }
        }
    }

    /// Number of other points within distance `r` of chunk point `i` (inclusive).
    pub fn count_within(&self, i: usize, r: f64, tmp: &mut Vec<(f64, u32)>) -> usize {
        let t = self.of_point[i] as usize;
        let mut stack = Vec::new();
        self.within(self.upos(t), r * r, tmp, &mut stack);
        tmp.iter()
            .map(|&(_, u)| self.mult(u as usize))
            .sum::<usize>()
            - 1
    }
}

/// The chunk's points sorted by Morton code, then exact position, then id: identical
/// positions end up adjacent (and ordered by id) for deduplication.
fn morton_order(chunk: &Points) -> Vec<u32> {
    let n = chunk.len();
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for i in 0..n {
        let p = chunk.pos(i);
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let scale = [0, 1, 2].map(|a| {
        let e = hi[a] - lo[a];
        if e > 0.0 { 2097151.0 / e } else { 0.0 }
    });
    // (code, index) pairs sort as plain integers (one u128 comparison each); only runs of
    // equal codes, rare beyond duplicates, need the full comparison.
    let mut keyed: Vec<u128> = (0..n)
        .map(|i| {
            let p = chunk.pos(i);
            let code = morton3([0, 1, 2].map(|a| ((p[a] - lo[a]) * scale[a]) as u64));
            ((code as u128) << 32) | i as u128
        })
        .collect();
    // Serial: the index is built on the chunk loader, a thread outside the run's pool,
    // where a parallel sort would start rayon's global pool and ignore `--threads`. It
    // overlaps the previous chunk's queries instead.
    keyed.sort_unstable();
    let mut order: Vec<u32> = keyed.iter().map(|&kc| kc as u32).collect();
    let mut run = 0;
    while run < n {
        let code = keyed[run] >> 32;
        let mut end = run + 1;
        while end < n && keyed[end] >> 32 == code {
            end += 1;
        }
        if end - run > 1 {
            order[run..end].sort_unstable_by(|&a, &b| {
                let (a, b) = (a as usize, b as usize);
                chunk.x[a]
                    .total_cmp(&chunk.x[b])
                    .then(chunk.y[a].total_cmp(&chunk.y[b]))
                    .then(chunk.z[a].total_cmp(&chunk.z[b]))
                    .then(chunk.id[a].cmp(&chunk.id[b]))
            });
        }
        run = end;
    }
    order
}

/// The unique positions of `order` (in its order) and where each one's members start in
/// it (one more entry: the end).
fn unique_positions(chunk: &Points, order: &[u32]) -> (Vec<[f64; 3]>, Vec<u32>) {
    let mut uniq: Vec<[f64; 3]> = Vec::new();
    let mut first: Vec<u32> = Vec::new();
    for (at, &i) in order.iter().enumerate() {
        let p = chunk.pos(i as usize);
        if uniq.last() != Some(&p) {
            uniq.push(p);
            first.push(at as u32);
        }
    }
    first.push(order.len() as u32);
    (uniq, first)
}

/// Splits node `at` (whose range is set) recursively; computes its tight box.
fn build_node(nodes: &mut Vec<Node>, perm: &mut [u32], pos: &[[f64; 3]], at: usize) {
    let (begin, end) = (nodes[at].begin as usize, nodes[at].end as usize);
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for &u in &perm[begin..end] {
        let p = pos[u as usize];
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    nodes[at].lo = lo;
    nodes[at].hi = hi;
    if end - begin <= LEAF {
        return;
    }
    let axis = (0..3)
        .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
        .unwrap();
    let mid = (end - begin) / 2;
    perm[begin..end].select_nth_unstable_by(mid, |&a, &b| {
        pos[a as usize][axis]
            .total_cmp(&pos[b as usize][axis])
            .then(a.cmp(&b))
    });
    let left = nodes.len();
    let child = |b: usize, e: usize| Node {
        lo: [0.0; 3],
        hi: [0.0; 3],
        begin: b as u32,
        end: e as u32,
        left: 0,
    };
    nodes.push(child(begin, begin + mid));
    nodes.push(child(begin + mid, end));
    nodes[at].left = left as u32;
    build_node(nodes, perm, pos, left);
    build_node(nodes, perm, pos, left + 1);
}

/// k-NN lists of the selected points of a chunk, flat: point i owns slots `i*k..i*k+len[i]`.
#[derive(Debug, Clone, Default)]
pub struct Knn {
    /// Neighbours per point (the k asked for).
    pub k: usize,
    /// Points indices of the neighbours, ordered by (distance, id).
    pub idx: Vec<u32>,
    /// Distances (not squared) to the neighbours.
    pub dist: Vec<f64>,
    /// How many neighbours point i has (k, fewer in tiny chunks, 0 if not selected).
    pub len: Vec<u32>,
    /// True where the list is certainly the global k-NN (fully inside the loaded region).
    pub certified: Vec<bool>,
}

impl Knn {
    /// Neighbour indices of point i.
    #[inline]
    pub fn of(&self, i: usize) -> &[u32] {
        &self.idx[i * self.k..i * self.k + self.len[i] as usize]
    }

    /// Neighbour distances of point i.
    #[inline]
    pub fn dists(&self, i: usize) -> &[f64] {
        &self.dist[i * self.k..i * self.k + self.len[i] as usize]
    }

    /// Distance to the farthest (k-th) neighbour, if point i has k neighbours.
    #[inline]
    pub fn kth(&self, i: usize) -> Option<f64> {
        (self.len[i] as usize == self.k && self.k > 0).then(|| self.dist[i * self.k + self.k - 1])
    }
}

/// One task's answers: the points, their list lengths, (neighbour, distance) pairs and
/// certified flags.
type TaskResult = (Vec<u32>, Vec<u32>, Vec<(u32, f64)>, Vec<bool>);

/// Runs the k-NN search of every unique position holding a chunk point with
/// `select[i]`, in parallel tasks of [`TASK_LEAVES`] leaves; each task folds the
/// finished searches into an accumulator made by `init` with `each(acc, t, q)` (unique
/// position `t`, its search `q`). Returns the accumulators in task order.
fn for_each_search<R: Send>(
    index: &Index,
    k: usize,
    select: &[bool],
    init: impl Fn() -> R + Sync,
    each: impl Fn(&mut R, usize, &Query) + Sync,
) -> Vec<R> {
    index
        .leaves
        .par_chunks(TASK_LEAVES)
        .map(|leaves| {
            let mut qs: Vec<Query> = (0..LEAF)
                .map(|_| Query {
                    best: Vec::with_capacity(k + slack(k) + LEAF),
                    total: 0,
                    cut: f64::INFINITY,
                    need: 0,
                })
                .collect();
            let mut stack = Vec::with_capacity(64);
            let mut acc = init();
            for &leaf in leaves {
                let l = index.nodes[leaf as usize];
                let mut any = false;
                for (t, q) in (l.begin as usize..l.end as usize).zip(qs.iter_mut()) {
                    let wanted = index.members_of(t).iter().any(|&i| select[i as usize]);
                    q.best.clear();
                    q.total = 0;
                    q.cut = f64::INFINITY;
                    q.need = if wanted {
                        k.saturating_sub(index.mult(t) - 1)
                    } else {
                        0
                    };
                    any |= q.need > 0;
                }
                if any {
                    index.search_leaf(leaf as usize, &mut qs, &mut stack);
                }
                for (t, q) in (l.begin as usize..l.end as usize).zip(qs.iter()) {
                    each(&mut acc, t, q);
                }
            }
            acc
        })
        .collect()
}

/// True when the list of chunk point `i`, whose k-th neighbour (if it has k) is at
/// squared distance `kth2`, is certainly its global k-NN: the k-th neighbour lies
/// strictly inside the completely loaded region (so no unloaded point can be nearer),
/// or the point is pinned, or the chunk holds the whole cloud.
#[inline]
fn certified(chunk: &Points, i: usize, kth2: Option<f64>) -> bool {
    chunk.region.is_everything()
        || chunk.pinned[i]
        || kth2.is_some_and(|d| d.sqrt() < chunk.region.clearance(chunk.pos(i)))
}

/// Runs the k-NN search of every chunk point with `select[i]`, in parallel tasks of
/// [`TASK_LEAVES`] leaves; each task folds its points' lists into an accumulator made
/// by `init` with `each(acc, point, list, certified)`. Returns the accumulators in
/// task order. Certified as [`certified`] says.
fn for_each_list<R: Send>(
    chunk: &Points,
    index: &Index,
    k: usize,
    select: &[bool],
    init: impl Fn() -> (R, Vec<Cand>) + Sync,
    each: impl Fn(&mut R, usize, &[Cand], bool) + Sync,
) -> Vec<R> {
    for_each_search(index, k, select, init, |(acc, out), t, q| {
        for &i in index.members_of(t) {
            let i = i as usize;
            if !select[i] {
                continue;
            }
            index.expand(chunk, i, k, q, out);
            let kth2 = (out.len() == k && k > 0).then(|| out[k - 1].0);
            each(acc, i, out, certified(chunk, i, kth2));
        }
    })
    .into_iter()
    .map(|(acc, _)| acc)
    .collect()
}

/// Computes the k-NN of every chunk point with `select[i]`, in parallel.
///
/// A list is certified when its k-th neighbour lies strictly inside the completely
/// loaded region (so no unloaded point can be nearer), when the point is pinned, or
/// when the chunk holds the whole cloud.
pub fn knn(chunk: &Points, index: &Index, k: usize, select: &[bool]) -> Knn {
    let n = chunk.len();
    let results: Vec<TaskResult> = for_each_list(
        chunk,
        index,
        k,
        select,
        || {
            (
                (Vec::new(), Vec::new(), Vec::new(), Vec::new()),
                Vec::with_capacity(k + 8),
            )
        },
        |(pts, lens, nb, cert): &mut TaskResult, i, out, c| {
            pts.push(i as u32);
            lens.push(out.len() as u32);
            nb.extend(out.iter().map(|c| (c.2, c.0.sqrt())));
            cert.push(c);
        },
    );
    let mut idx = vec![0u32; n * k];
    let mut dist = vec![0f64; n * k];
    let mut len = vec![0u32; n];
    let mut certified = vec![false; n];
    for (pts, lens, nb, cert) in results {
        let mut at = 0;
        for ((&i, &l), &c) in pts.iter().zip(&lens).zip(&cert) {
            let i = i as usize;
            len[i] = l;
            certified[i] = c;
            for s in 0..l as usize {
                idx[i * k + s] = nb[at + s].0;
                dist[i * k + s] = nb[at + s].1;
            }
            at += l as usize;
        }
    }
    Knn {
        k,
        idx,
        dist,
        len,
        certified,
    }
}

/// The k-NN list of every chunk point with `select[i]`, folded without keeping the
/// lists: in parallel tasks, each with an accumulator made by `init`, `each(acc, i,
/// list, certified)` gets point i's list as [`knn`] orders it ((squared distance, id,
/// chunk index) by (distance, id)) and whether it is certified. Returns the
/// accumulators in task order.
pub fn knn_fold<R: Send>(
    chunk: &Points,
    index: &Index,
    k: usize,
    select: &[bool],
    init: impl Fn() -> R + Sync,
    each: impl Fn(&mut R, usize, &[(f64, u64, u32)], bool) + Sync,
) -> Vec<R> {
    for_each_list(
        chunk,
        index,
        k,
        select,
        || (init(), Vec::with_capacity(k + 8)),
        each,
    )
}

/// What SOR needs of each k-NN list, without keeping the lists.
#[derive(Debug, Clone, Default)]
pub struct KnnSummary {
    /// Mean distance to the neighbours (0 without neighbours).
    pub mean: Vec<f64>,
    /// Distance to the k-th neighbour, if the point has k neighbours, else infinity.
    pub kth: Vec<f64>,
    /// How many neighbours point i has (0 if not selected).
    pub len: Vec<u32>,
    /// As [`Knn::certified`].
    pub certified: Vec<bool>,
}

/// The mean and k-th neighbour distances of every chunk point with `select[i]`: what
/// [`knn`] followed by a mean over each list gives, bit for bit (same summation
/// order), without the n × k arrays.
///
/// The sum is taken straight from the search, once per unique position: a list's
/// distances are its position's other members (at 0) followed by the search's
/// distances in order, each as often as its multiplicity, and the (distance, id) order
/// of [`knn`] sorts only ids among equal distances, which leaves the sequence of
/// values, and so the sum, as it is.
pub fn knn_summary(chunk: &Points, index: &Index, k: usize, select: &[bool]) -> KnnSummary {
    let n = chunk.len();
    type Row = (u32, f64, f64, u32, bool);
    let results: Vec<Vec<Row>> = for_each_search(index, k, select, Vec::new, |rows, t, q| {
        let members = index.members_of(t);
        if !members.iter().any(|&i| select[i as usize]) {
            return;
        }
        let mut len = (members.len() - 1).min(k);
        let mut sum = 0.0;
        let mut last2 = 0.0;
        for &(d, _, m) in &q.best {
            if len == k {
                break;
            }
            let r = d.sqrt();
            for _ in 0..(m as usize).min(k - len) {
                sum += r;
            }
            len += (m as usize).min(k - len);
            last2 = d;
        }
        let mean = if len > 0 { sum / len as f64 } else { 0.0 };
        let full = len == k && k > 0;
        let kth = if full { last2.sqrt() } else { f64::INFINITY };
        for &i in members {
            let i = i as usize;
            if select[i] {
                let c = certified(chunk, i, full.then_some(last2));
                rows.push((i as u32, mean, kth, len as u32, c));
            }
        }
    });
    let mut s = KnnSummary {
        mean: vec![0.0; n],
        kth: vec![f64::INFINITY; n],
        len: vec![0; n],
        certified: vec![false; n],
    };
    for (i, mean, kth, len, c) in results.into_iter().flatten() {
        let i = i as usize;
        s.mean[i] = mean;
        s.kth[i] = kth;
        s.len[i] = len;
        s.certified[i] = c;
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ids::PointId;

    fn lcg(s: &mut u64) -> f64 {
        *s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (*s >> 11) as f64 / (1u64 << 53) as f64
    }

    fn brute(chunk: &Points, i: usize, k: usize) -> Vec<(f64, u64)> {
        let mut all: Vec<(f64, u64)> = (0..chunk.len())
            .filter(|&j| j != i)
            .map(|j| (dist2(chunk.pos(i), chunk.pos(j)), chunk.id[j].0))
            .collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        all.truncate(k);
        all
    }

    /// Random cloud on a coarse lattice: many duplicates and many equal distances.
    fn lattice_cloud(n: usize, seed: u64, grid: f64) -> Points {
        let mut s = seed;
        let mut c = Points::with_region(crate::points::Region::everything());
        let mut ids: Vec<u64> = (0..n as u64).map(|i| i * 7 + 3).collect();
        // Ids not in coordinate order, so the tie-break is actually exercised.
        for i in (1..n).rev() {
            let j = (lcg(&mut s) * (i + 1) as f64) as usize;
            ids.swap(i, j);
        }
        for &id in &ids {
            let p = [
                (lcg(&mut s) * grid).floor(),
                (lcg(&mut s) * grid).floor(),
                (lcg(&mut s) * 2.0).floor(),
            ];
            c.push(p, PointId(id), true);
        }
        c
    }

    #[test]
    fn knn_matches_brute_force_with_duplicates_and_ties() {
        for (n, grid, k) in [(300, 6.0, 10), (500, 20.0, 16), (50, 2.0, 30), (8, 3.0, 10)] {
            let c = lattice_cloud(n, n as u64, grid);
            let index = Index::build(&c);
            let sel = vec![true; c.len()];
            let knn = knn(&c, &index, k, &sel);
            for i in 0..c.len() {
                let want = brute(&c, i, k);
                let got: Vec<(f64, u64)> = knn
                    .of(i)
                    .iter()
                    .zip(knn.dists(i))
                    .map(|(&j, &d)| (d * d, c.id[j as usize].0))
                    .collect();
                assert_eq!(got.len(), want.len());
                for (g, w) in got.iter().zip(&want) {
                    assert_eq!(g.1, w.1, "point {i}: got {got:?} want {want:?}");
                    assert!((g.0 - w.0).abs() <= 1e-12 * (1.0 + w.0));
                }
                assert!(knn.certified[i]);
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        /// The tree against brute force on random clouds: sizes around the leaf size
        /// and far above it, lattices coarse enough for many duplicates and ties, any
        /// k, a random selection of query points.
        #[test]
        fn knn_equals_brute_force(
            n in 1usize..1500,
            seed in 0u64..1_000_000,
            grid in 1.0f64..60.0,
            k in 1usize..40,
            every in 1usize..4,
        ) {
            let c = lattice_cloud(n, seed, grid.floor());
            let index = Index::build(&c);
            let sel: Vec<bool> = (0..c.len()).map(|i| i % every == 0).collect();
            let knn = knn(&c, &index, k, &sel);
            for i in 0..c.len() {
                if !sel[i] {
                    proptest::prop_assert_eq!(knn.len[i], 0);
                    continue;
                }
                let want: Vec<u64> = brute(&c, i, k).iter().map(|w| w.1).collect();
                let got: Vec<u64> = knn.of(i).iter().map(|&j| c.id[j as usize].0).collect();
                proptest::prop_assert_eq!(got, want, "point {}", i);
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]
        /// The summary, taken straight from the searches, against the lists on random
        /// lattices: many duplicates (more than k at a position on the coarse ones),
        /// ties at the k-th distance, any k, a random selection, a bounded region.
        #[test]
        fn summary_equals_the_lists_on_random_clouds(
            n in 1usize..1200,
            seed in 0u64..1_000_000,
            grid in 1.0f64..40.0,
            k in 1usize..40,
            every in 1usize..4,
        ) {
            let mut c = lattice_cloud(n, seed, grid.floor());
            let g = grid.floor();
            c.region = crate::points::Region::new(
                [1.0, 1.0, -1.0],
                [g - 1.0, g - 1.0, 2.0],
                [0.0; 3],
                [g, g, 2.0],
            );
            let index = Index::build(&c);
            let sel: Vec<bool> = (0..c.len()).map(|i| i % every == 0).collect();
            let lists = knn(&c, &index, k, &sel);
            let s = knn_summary(&c, &index, k, &sel);
            for i in 0..c.len() {
                let d = lists.dists(i);
                let mean = if d.is_empty() { 0.0 } else { d.iter().sum::<f64>() / d.len() as f64 };
                proptest::prop_assert_eq!(s.mean[i].to_bits(), mean.to_bits(), "point {}", i);
                proptest::prop_assert_eq!(s.kth[i].to_bits(), lists.kth(i).unwrap_or(f64::INFINITY).to_bits());
                proptest::prop_assert_eq!(s.len[i], lists.len[i]);
                proptest::prop_assert_eq!(s.certified[i], lists.certified[i]);
            }
        }
    }

    #[test]
    fn summary_equals_the_lists_bit_for_bit() {
        for (n, grid, k) in [(500, 20.0, 16), (300, 6.0, 10), (12, 3.0, 30)] {
            let c = lattice_cloud(n, 7 + n as u64, grid);
            let index = Index::build(&c);
            let sel: Vec<bool> = (0..c.len()).map(|i| i % 3 != 0).collect();
            let lists = knn(&c, &index, k, &sel);
            let s = knn_summary(&c, &index, k, &sel);
            for i in 0..c.len() {
                let d = lists.dists(i);
                let mean = if d.is_empty() {
                    0.0
                } else {
                    d.iter().sum::<f64>() / d.len() as f64
                };
                assert_eq!(s.mean[i].to_bits(), mean.to_bits(), "point {i}");
                assert_eq!(s.kth[i], lists.kth(i).unwrap_or(f64::INFINITY));
                assert_eq!(s.len[i], lists.len[i]);
                assert_eq!(s.certified[i], lists.certified[i]);
            }
        }
    }

    #[test]
    fn all_identical_points_are_fast_and_ordered_by_id() {
        let mut c = Points::with_region(crate::points::Region::everything());
        for i in 0..200_000u64 {
            c.push([1.0, 2.0, 3.0], PointId(199_999 - i), true);
        }
        let index = Index::build(&c);
        let knn = knn(&c, &index, 10, &vec![true; c.len()]);
        // Point with id 0 is the last pushed; its neighbours are ids 1..=10.
        let i = c.len() - 1;
        let ids: Vec<u64> = knn.of(i).iter().map(|&j| c.id[j as usize].0).collect();
        assert_eq!(ids, (1..=10).collect::<Vec<u64>>());
        assert_eq!(knn.kth(i), Some(0.0));
    }

    #[test]
    fn certification_uses_the_region() {
        let mut c = Points::with_region(crate::points::Region::new(
            [0.0; 3],
            [10.0, 10.0, 10.0],
            [-100.0; 3],
            [100.0; 3],
        ));
        for a in 0..10 {
            for b in 0..10 {
                c.push(
                    [a as f64 + 0.5, b as f64 + 0.5, 5.0],
                    PointId((a * 10 + b) as u64),
                    true,
                );
            }
        }
        let index = Index::build(&c);
        let knn = knn(&c, &index, 4, &vec![true; c.len()]);
        // Centre point: 4 neighbours at distance 1, clearance 4.5: certified.
        assert!(knn.certified[55]);
        // Corner point: clearance 0.5 < 1: not certified.
        assert!(!knn.certified[0]);
    }

    #[test]
    fn count_within_counts_duplicates() {
        let mut c = Points::with_region(crate::points::Region::everything());
        for i in 0..5 {
            c.push([0.0, 0.0, 0.0], PointId(i), true);
        }
        c.push([1.0, 0.0, 0.0], PointId(9), true);
        c.push([3.0, 0.0, 0.0], PointId(10), true);
        let index = Index::build(&c);
        let mut tmp = Vec::new();
        assert_eq!(index.count_within(0, 1.0, &mut tmp), 5);
        assert_eq!(index.count_within(6, 1.0, &mut tmp), 0);
    }
}
