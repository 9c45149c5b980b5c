//! The cluster pass of the adaptive shift rule: components of the mutual k-NN graph
//! (from the global graph, so the partition is the in-core one for any chunk plan),
//! judged by [`ClusterRule`] from exact statistics. Only components of judged size
//! (a few dozen points at most) need spatial queries: exact searches over the store
//! for their gap, and one box load around each for the reach test.

use crate::Slot;
use crate::engine::PassCx;
use crate::graph::Graph;
use crate::scratch::{Scratch, ScratchVec};
use crate::store::CellBox;
use pointsieve_core::clusters::{ClusterRule, Component, UnionFind};
use pointsieve_core::error::ShardStop;
use pointsieve_core::ids::PointId;
use pointsieve_core::normal::{covariance, eigen_sym3};
use pointsieve_core::points::dist2;
use pointsieve_core::{Error, Result};
use rayon::prelude::*;

/// The slots of every point in a component the rule removes, in slot order (a scratch
/// array from `scratch`, as its list of candidate members). `labels` and `sizes` are
/// working arrays of one entry per store slot.
///
/// In a shard of a sharded run ([`PassCx::is_shard`]) only the components with an owned
/// point are judged, and only their owned points are listed. The union-find then joins
/// only edges between certified lists (equal to the cloud's), so each component is part
/// of the cloud's: one of more than `max_size` members stands for a cloud's component
/// that is not judged; a smaller one is the cloud's component only if every member's
/// list and every list-neighbour's list is certified (then no edge of the cloud leaves
/// it). The gap searches and the reach test's box must lie within the completely loaded
/// box too; otherwise the pass fails with [`ShardStop::Uncertified`] (a wider reload).
pub fn find(
    cx: &PassCx,
    rule: &ClusterRule,
    labels: &mut ScratchVec<u32>,
    sizes: &mut ScratchVec<u32>,
    scratch: &Scratch,
) -> Result<ScratchVec<Slot>> {
    let (graph, alive) = cx.graph().expect("the cluster pass runs on the k-NN graph");
    let store = cx.store();
    let n = alive.len();
    // Lists that may differ from the cloud's (a shard's only).
    let bad = cx.uncertified_lists()?;
    let sure = |s: usize| bad.as_ref().is_none_or(|b| b[s] == 0);
    let labels: &[u32] = join_mutual(cx, graph, alive, sure, labels.as_mut_slice())?;
    let sz = sizes.as_mut_slice();
    sz.fill(0);
    for s in 0..n {
        if alive[s] != 0 {
            sz[labels[s] as usize] += 1;
        }
    }
    // Members of the components of at most max_size (a scratch array: they grow with
    // the cloud's noise), grouped by label, each group in global id order (the order of
    // the sums below, whatever the store's layout).
    let ids = store.ids();
    let member = |s: &usize| {
        let size = sz[labels[*s] as usize] as usize;
        // A shard checks the smaller ones too: they may be parts of judged ones.
        alive[*s] != 0 && size <= rule.max_size && (bad.is_some() || rule.judged(size))
    };
    let mut members = scratch.indices(n, member, |s| s as u32, "cluster-members.bin")?;
    members
        .as_mut_slice()
        .sort_unstable_by_key(|&s| (labels[s as usize], ids.get(s as usize).0));
    let groups = members
        .as_slice()
        .chunk_by(|&a, &b| labels[a as usize] == labels[b as usize])
        .filter(|g| g.iter().any(|&s| cx.owns(s as usize)));
    let judge = Judge {
        cx,
        rule,
        graph,
        alive,
        labels,
        axes: store.axes(),
        bad: bad.as_deref(),
    };
    judge_all(&judge, groups, sz)?;
    // Every alive slot of a removed component, in slot order.
    let gone = |s: &usize| alive[*s] != 0 && sz[labels[*s] as usize] == REMOVED && cx.owns(*s);
    scratch.indices(n, gone, |s| Slot(s as u32), "cluster-removed.bin")
}

/// The components of the mutual k-NN graph over the alive slots whose lists are `sure`
/// (certified): `labels` (one entry per slot) as the flattened union-find, each slot
/// labelled by its component's root.
fn join_mutual<'l>(
    cx: &PassCx,
    graph: &Graph,
    alive: &[u8],
    sure: impl Fn(usize) -> bool,
    labels: &'l mut [u32],
) -> Result<&'l mut [u32]> {
    // Mutual k-NN edges, joined by a union-find whose partition is order-free.
    let mut uf = UnionFind::new(labels);
    for s in 0..alive.len() {
        // Whole-cloud loops check for an interrupt between blocks of slots (at 300M
        // points the union-find alone runs for minutes; regression test below).
        if s % CANCEL_EVERY == 0 {
            cx.cancel().check()?;
        }
        if alive[s] == 0 || !sure(s) {
            continue;
        }
        let me = Slot(s as u32);
        for &j in graph.of(s) {
            if j > me
                && alive[j.index()] != 0
                && sure(j.index())
                && graph.of(j.index()).contains(&me)
            {
                uf.union(me.0, j.0);
            }
        }
    }
    Ok(uf.flatten())
}

/// The size [`judge_all`] gives a removed component.
const REMOVED: u32 = u32::MAX;

/// Judges the member groups (one per component, from [`find`]), a batch at a time (a list
/// of every group grew with the cloud), and sets a removed component's size in `sz` to
/// [`REMOVED`]. Fails with [`ShardStop::Uncertified`] if any group was uncertified.
fn judge_all<'g>(
    judge: &Judge,
    groups: impl Iterator<Item = &'g [u32]>,
    sz: &mut [u32],
) -> Result<()> {
    const GROUPS: usize = 4096;
    let mut groups = groups.peekable();
    let mut unsure = 0;
    let mut removed = Vec::new();
    let mut batch: Vec<&[u32]> = Vec::with_capacity(GROUPS);
    while groups.peek().is_some() {
        judge.cx.cancel().check()?;
        batch.clear();
        batch.extend(groups.by_ref().take(GROUPS));
        let verdicts: Vec<Verdict> = batch.par_iter().map(|g| judge.verdict(g)).collect();
        for (g, v) in batch.iter().zip(&verdicts) {
            match v {
                Verdict::Uncertified => unsure += 1,
                Verdict::Removed => removed.push(judge.labels[g[0] as usize]),
                Verdict::Kept => {}
            }
        }
        for l in removed.drain(..) {
            sz[l as usize] = REMOVED;
        }
    }
    if unsure > 0 {
        // No bound on how far the components reach: the step doubles its halo.
        return Err(Error::Shard(ShardStop::Uncertified {
            points: unsure as u64,
            need: 0.0,
            reach: Vec::new(),
        }));
    }
    Ok(())
}

/// What judging one component reads, shared by the parallel judges of a batch.
struct Judge<'a, 'c> {
    cx: &'a PassCx<'c>,
    rule: &'a ClusterRule,
    graph: &'a Graph,
    alive: &'a [u8],
    /// Component labels by slot (from [`join_mutual`]).
    labels: &'a [u32],
    axes: [&'a [f64]; 3],
    /// Lists that may differ from the cloud's (a shard's only).
    bad: Option<&'a [u8]>,
}

impl Judge<'_, '_> {
    /// True if slot `s`'s list is certified (always, outside a shard).
    fn sure(&self, s: usize) -> bool {
        self.bad.is_none_or(|b| b[s] == 0)
    }

    /// True if slot `s`'s list and the lists of its list's points are certified.
    fn sure_around(&self, t: usize) -> bool {
        self.sure(t) && self.graph.of(t).iter().all(|j| self.sure(j.index()))
    }

    /// The position of slot `s`.
    fn pos(&self, s: usize) -> [f64; 3] {
        [self.axes[0][s], self.axes[1][s], self.axes[2][s]]
    }

    /// The rule's verdict on the component of the member slots `g`.
    fn verdict(&self, g: &[u32]) -> Verdict {
        let (rule, labels) = (self.rule, self.labels);
        let label = labels[g[0] as usize];
        let slots: Vec<usize> = g.iter().map(|&s| s as usize).collect();
        if self.bad.is_some() && !slots.iter().all(|&s| self.sure_around(s)) {
            // An edge of the cloud may leave it: its true size is not known here.
            return Verdict::Uncertified;
        }
        if !rule.judged(slots.len()) {
            return Verdict::Kept;
        }
        let (spacing, kth) = self.spacing(&slots);
        let Some((gap, nearest)) = self.gap(&slots, label) else {
            return Verdict::Uncertified;
        };
        if !gap.is_finite() {
            return Verdict::Kept; // the whole cloud is this component
        }
        // The surface's spacing reads the lists of o, of its list's points and of theirs
        // (two hops): in a shard all of them must be the cloud's.
        if let Some((o, _)) = nearest
            && self.bad.is_some()
            && !(self.sure_around(o)
                && self.graph.of(o).iter().all(|j| self.sure_around(j.index())))
        {
            return Verdict::Uncertified; // the surface's spacing may not be the cloud's
        }
        let pos = |s: usize| self.pos(s);
        let surface_spacing = nearest
            .and_then(|(o, _)| {
                spacing_around(self.graph, self.alive, &pos, o, |t| labels[t] != label)
            })
            .unwrap_or(f64::INFINITY);
        let (isotropy, distinct) = self.shape(&slots);
        let c = Component {
            isotropy,
            size: slots.len(),
            distinct,
            spacing,
            gap,
            surface_spacing,
        };
        if rule.floats_dense(&c) {
            return Verdict::Removed;
        }
        if !rule.detached(&c) {
            return Verdict::Kept;
        }
        match reached(
            self.cx,
            rule,
            &slots,
            label,
            labels,
            kth * rule.reach_factor,
        ) {
            None => Verdict::Uncertified,
            Some(true) => Verdict::Kept,
            Some(false) => Verdict::Removed,
        }
    }

    /// The members' mean spacing and their largest k-th neighbour distance.
    fn spacing(&self, slots: &[usize]) -> (f64, f64) {
        let mut spacing = 0.0;
        let mut kth = 0.0f64;
        for &s in slots {
            let l = self.graph.of(s);
            // Spacing: the nearest neighbour at another position (duplicate returns
            // would make a stack of duplicates look infinitely detached).
            let d: Vec<f64> = l
                .iter()
                .map(|j| dist2(self.pos(s), self.pos(j.index())).sqrt())
                .collect();
            if let Some(&k) = d.last() {
                spacing += d.iter().copied().find(|&v| v > 0.0).unwrap_or(k);
                kth = kth.max(k);
            }
        }
        (spacing / slots.len() as f64, kth)
    }

    /// The component's gap and the nearest point outside it (slot, global id), or `None`
    /// if a search reaches past the completely loaded box.
    fn gap(&self, slots: &[usize], label: u32) -> Option<(f64, Option<(usize, PointId)>)> {
        let (store, state) = (self.cx.store(), self.cx.state());
        let ids = store.ids();
        // The gap: the nearest point outside the component, for every member (it is
        // among a member's `size` nearest, since at most size − 1 members precede it).
        let mut gap = f64::INFINITY;
        let mut nearest = None;
        for &s in slots {
            let p = self.pos(s);
            let nn = store.knn_exact(p, ids.get(s), slots.len(), state, f64::INFINITY);
            let out = nn.iter().find(|o| self.labels[o.2.index()] != label);
            // The loaded points nearer than the box's faces are all the cloud's.
            let d = out.map_or(f64::INFINITY, |o| o.0.sqrt());
            if !self.cx.holds_ball(p, d) {
                return None;
            }
            // Ties go to the smaller global id: the same point for any store layout.
            if let Some(o) = out
                && (d < gap || (d == gap && nearest.is_some_and(|(_, id)| o.1 < id)))
            {
                nearest = Some((o.2.index(), o.1));
            }
            gap = gap.min(d);
        }
        Some((gap, nearest))
    }

    /// The component's isotropy (smallest over largest covariance eigenvalue) and its
    /// number of distinct positions.
    fn shape(&self, slots: &[usize]) -> (f64, usize) {
        let mut at: Vec<[u64; 3]> = slots
            .iter()
            .map(|&s| self.pos(s).map(f64::to_bits))
            .collect();
        at.sort_unstable();
        at.dedup();
        let (_, cov) = covariance(slots.len(), |t| self.pos(slots[t]));
        let (ev, _) = eigen_sym3(&cov);
        let isotropy = if ev[2] > 0.0 {
            ev[0].max(0.0) / ev[2]
        } else {
            0.0
        };
        (isotropy, at.len())
    }
}

/// The mean distance to the nearest neighbour at another position over slot `o`, its
/// list's points and their lists' points (two hops, up to (k + 1)² samples, counted
/// with repeats), skipping the points `outside` rejects (the component's members, whose
/// lists would pull it towards the component's own spacing): the spacing of the surface
/// `o` lies on. One hop (k + 1 samples) put it 35 % off a uniform ground's (issue 29).
/// `None` if `o` has no list (it takes no part in the graph).
fn spacing_around(
    graph: &Graph,
    alive: &[u8],
    pos: &impl Fn(usize) -> [f64; 3],
    o: usize,
    outside: impl Fn(usize) -> bool,
) -> Option<f64> {
    if alive[o] == 0 {
        return None;
    }
    let first = |s: usize| {
        let p = pos(s);
        graph
            .of(s)
            .iter()
            .map(|j| dist2(p, pos(j.index())))
            .find(|&d| d > 0.0)
            .map(f64::sqrt)
    };
    let with_list = |s: usize| std::iter::once(s).chain(graph.of(s).iter().map(|j| j.index()));
    let (mut sum, mut n) = (0.0, 0usize);
    for s in with_list(o).filter(|&s| outside(s)) {
        for t in with_list(s).filter(|&t| outside(t)) {
            if let Some(d) = first(t) {
                sum += d;
                n += 1;
            }
        }
    }
    (n > 0).then(|| sum / n as f64)
}

/// Slots between two checks of the run's cancel token in the whole-cloud loops.
const CANCEL_EVERY: usize = 1 << 20;

/// What the rule made of one component.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Verdict {
    Removed,
    Kept,
    /// It may differ from the cloud's component, or its tests reach past the loaded box.
    Uncertified,
}

/// True if a point outside the component whose `reach_k`-th neighbour lies within `r`
/// has `reach_members` members among its `reach_k` nearest (a point at least about as
/// dense as the component reaches into it: it belongs to a structure, not a floating
/// blob; one member grazed by a surface point a few spacings below a blob is not that,
/// issue 29). `None`
/// in a shard whose store may not hold every point of the box the test reaches.
///
/// The candidates (alive points within `r` of a member, outside the component) get an
/// exact search each, a batch at a time, until one reaches the component. (Loading the
/// whole box with its own index made the heap grow with the density: `r` spans many
/// point spacings, and the box held 10⁵–10⁶ points at 2M–20M.) A candidate whose
/// `reach_k`-th distance is within `r` has that ball inside the 2r box, which the store
/// holds completely, so its list is the one a load of the box gave; a candidate beyond
/// `r` fails either way.
fn reached(
    cx: &PassCx,
    rule: &ClusterRule,
    slots: &[usize],
    label: u32,
    labels: &[u32],
    r: f64,
) -> Option<bool> {
    /// Candidates searched at once (the test ends at the first that reaches).
    const BATCH: usize = 4096;
    let store = cx.store();
    let axes = store.axes();
    let pos = |s: usize| [axes[0][s], axes[1][s], axes[2][s]];
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for &s in slots {
        let p = pos(s);
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    // A point within r of a member has its whole r-ball inside this box, so its k-NN
    // list is exact whenever its k-th distance is within r.
    let m = 2.0 * r * (1.0 + 1e-9) + 1e-12;
    let (blo, bhi) = (lo.map(|v| v - m), hi.map(|v| v + m));
    if !cx.holds_box(blo, bhi) {
        return None;
    }
    let (state, ids) = (cx.state(), store.ids());
    let member_pos: Vec<[f64; 3]> = slots.iter().map(|&s| pos(s)).collect();
    let r2 = r * r;
    // The cells that may hold a candidate (a little more than r around the members).
    let g = &store.grid;
    let w = r * (1.0 + 1e-9) + 1e-12;
    let cells = CellBox {
        lo: [0, 1, 2].map(|a| g.coord(a, lo[a] - w)),
        hi: [0, 1, 2].map(|a| g.coord(a, hi[a] + w) + 1),
    };
    let k = rule.reach_k;
    let reaches = |q: &u32| {
        let q = *q as usize;
        let nn = store.knn_exact(pos(q), ids.get(q), k, state, f64::INFINITY);
        nn.len() == k
            && k > 0
            && nn[k - 1].0.sqrt() <= r
            && nn.iter().filter(|o| labels[o.2.index()] == label).count() >= rule.reach_members
    };
    let mut batch: Vec<u32> = Vec::with_capacity(BATCH);
    for q in store.runs(cells).flatten() {
        let p = pos(q);
        if labels[q] == label
            || !state[ids.get(q).index()].is_alive()
            || !member_pos.iter().any(|&mp| dist2(mp, p) <= r2)
        {
            continue;
        }
        batch.push(q as u32);
        if batch.len() == BATCH {
            if batch.par_iter().any(reaches) {
                return Some(true);
            }
            batch.clear();
        }
    }
    Some(batch.par_iter().any(reaches))
}
