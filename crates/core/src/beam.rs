//! The scanner's view of noise: mixed pixels found along each point's own beam.
//!
//! A terrestrial scanner's beam that straddles a foreground edge and the background
//! returns a range in between (a "mixed pixel"); such points hang in the empty space
//! behind every edge, a sparse curtain that SOR and the shift see as a thin line. Seen
//! from the station they are plain: among the point's angular neighbours (the beams
//! next to its own) some are nearer and some farther, and the point lies on neither the
//! near surface nor the far one.
//!
//! The test for a point p at range r from its station (`docs/method.md`, scanner view):
//! - its angular neighbours are the points of the same station whose directions are
//!   within `window` (a multiple of the scan's angular step, estimated from the data);
//! - those nearer than r − δ form the near group, those farther than r + δ the far
//!   group, δ = `tol_abs + tol_rel · r` (the range noise one allows);
//! - p is a mixed pixel when both groups exist, at most `max_same` neighbours lie
//!   within δ of its range (a surface point has its own surface's beams beside it),
//!   and p lies more than δ off the plane of
//!   each (a least-squares plane through the group, refitted once without its worst
//!   quarter so that other mixed pixels among the group do not tilt it; a group of fewer
//!   than three points, or of points in a line, has no surface, and the point is kept).
//!
//! A grazing surface (a floor far from the station) has nearer and farther neighbours
//! too, but p lies on their plane, so it is kept. The arithmetic here knows no files and
//! no engine; it works on one station's points held in memory.

use crate::normal::{covariance, smallest_eigen};

/// Parameters of the mixed-pixel test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeamParams {
    /// The angular window, in multiples of the scan's angular step.
    pub window_steps: f64,
    /// The range tolerance's fixed part, in coordinate units.
    pub tol_abs: f64,
    /// The range tolerance's part proportional to the range.
    pub tol_rel: f64,
    /// The most neighbours within δ of a point's range that a mixed pixel may have: a
    /// point with more lies on a surface of its own (a wall's foot beside a floor,
    /// where the nearer and farther groups mix two surfaces and fit neither).
    pub max_same: usize,
    /// Rounds of judging again without the points the round before flagged (at least
    /// 1): a curtain of mixed pixels behind an edge hides its members' surfaces from
    /// each other, and each round clears some of it.
    pub rounds: usize,
}

impl Default for BeamParams {
    fn default() -> Self {
        BeamParams {
            window_steps: 2.5,
            tol_abs: 0.03,
            tol_rel: 0.003,
            max_same: 2,
            rounds: 4,
        }
    }
}

impl BeamParams {
    /// Refuses a window or tolerances that are not positive finite numbers.
    pub fn validate(&self) -> Result<(), String> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if !(self.window_steps.is_finite() && self.window_steps >= 1.0) {
            return Err(format!(
                "window {} must be at least 1 step",
                self.window_steps
            ));
        }
        if !ok(self.tol_abs) || !ok(self.tol_rel) || self.tol_abs + self.tol_rel == 0.0 {
            return Err("range tolerances must be non-negative and not both 0".into());
        }
        if !(1..=16).contains(&self.rounds) {
            return Err(format!("rounds {} must be within 1..=16", self.rounds));
        }
        Ok(())
    }
}

/// Unit directions and ranges of one station's points, with a grid over the unit
/// sphere for angular neighbour searches.
pub struct BeamIndex {
    dir: Vec<[f64; 3]>,
    range: Vec<f64>,
    cell: f64,
    /// (cell key, point) sorted by key.
    keys: Vec<(i64, u32)>,
    /// Each occupied cell once: (cell key, its first entry in `keys`), sorted by key,
    /// with a sentinel (`i64::MAX`, `keys.len()`) at the end.
    cells: Vec<(i64, u32)>,
}

fn key(c: [i64; 3]) -> i64 {
    // Cells of a unit sphere: coordinates within ±(1/cell + 1) < 2^20 for cell > 1e-6.
    ((c[0] + (1 << 20)) << 42) | ((c[1] + (1 << 20)) << 21) | (c[2] + (1 << 20))
}

fn cell_of(d: [f64; 3], cell: f64) -> [i64; 3] {
    d.map(|v| (v / cell).floor() as i64)
}

impl BeamIndex {
    /// Indexes `points` (world coordinates) seen from `station`, with grid cells of
    /// chord `cell` (the search window). Points at the station itself get range 0 and
    /// are never judged.
    pub fn build(station: [f64; 3], points: &[[f64; 3]], cell: f64) -> BeamIndex {
        let mut dir = Vec::with_capacity(points.len());
        let mut range = Vec::with_capacity(points.len());
        for p in points {
            let v = [p[0] - station[0], p[1] - station[1], p[2] - station[2]];
            let r = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            range.push(r);
            dir.push(if r > 0.0 { v.map(|c| c / r) } else { [0.0; 3] });
        }
        let cell = cell.max(1e-6);
        let mut keys: Vec<(i64, u32)> = dir
            .iter()
            .enumerate()
            .map(|(i, &d)| (key(cell_of(d, cell)), i as u32))
            .collect();
        keys.sort_unstable();
        let mut cells: Vec<(i64, u32)> = Vec::new();
        for (at, &(k, _)) in keys.iter().enumerate() {
            if cells.last().is_none_or(|c| c.0 != k) {
                cells.push((k, at as u32));
            }
        }
        cells.push((i64::MAX, keys.len() as u32));
        BeamIndex {
            dir,
            range,
            cell,
            keys,
            cells,
        }
    }

    /// The points whose directions lie within chord `w` (≤ the cell) of point i's,
    /// i excluded, appended to `out` in the order of the grid walk. The relation is
    /// symmetric: j is in i's list exactly when i is in j's.
    pub fn within(&self, i: usize, w: f64, out: &mut Vec<u32>) {
        self.within_around(i, w, out, &mut Around::default());
    }

    /// [`BeamIndex::within`], the grid search kept in `memo` for the next point of the
    /// same cell (points asked for in cell order search the grid once a cell).
    pub fn within_around(&self, i: usize, w: f64, out: &mut Vec<u32>, memo: &mut Around) {
        out.clear();
        let d = self.dir[i];
        let c = cell_of(d, self.cell);
        if memo.cell != Some(c) {
            memo.cell = Some(c);
            memo.spans = self.spans(c);
        }
        for &(a, b) in &memo.spans {
            for &(_, j) in &self.keys[a as usize..b as usize] {
                if j as usize != i && chord2(d, self.dir[j as usize]) <= w * w {
                    out.push(j);
                }
            }
        }
    }

    /// The entries of `keys` in each of the 3 × 3 columns of cells around cell `c`
    /// (dz = -1, 0, 1: consecutive keys, so one search finds a column's first cell).
    fn spans(&self, c: [i64; 3]) -> [(u32, u32); 9] {
        let mut out = [(0, 0); 9];
        for (n, o) in out.iter_mut().enumerate() {
            let (dx, dy) = (n as i64 / 3 - 1, n as i64 % 3 - 1);
            let lo = key([c[0] + dx, c[1] + dy, c[2] - 1]);
            let hi = key([c[0] + dx, c[1] + dy, c[2] + 1]);
            let first = self.cells.partition_point(|e| e.0 < lo);
            let last = first + self.cells[first..].partition_point(|e| e.0 <= hi);
            *o = (self.cells[first].1, self.cells[last].1);
        }
        out
    }

    /// The points in grid order (by cell), the order in which [`Around`] pays off.
    pub fn in_cell_order(&self) -> impl Iterator<Item = usize> + '_ {
        self.keys.iter().map(|&(_, j)| j as usize)
    }
}

/// The grid search of the last cell [`BeamIndex::within_around`] was asked about.
#[derive(Debug, Clone, Default)]
pub struct Around {
    cell: Option<[i64; 3]>,
    spans: [(u32, u32); 9],
}

fn chord2(a: [f64; 3], b: [f64; 3]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

/// The scan's angular step: the median, over up to 4096 evenly spread points, of the
/// chord to the nearest other direction (found in a coarse grid of chord `coarse`).
/// `None` when fewer than two points have a neighbour within `coarse`.
pub fn angular_step(station: [f64; 3], points: &[[f64; 3]], coarse: f64) -> Option<f64> {
    // A nearest direction found within a fine cell is the nearest within the coarse
    // one too (every direction that near is in the fine search), so the coarse grid,
    // whose cells hold thousands of points of a dense scan, is searched only for the
    // points without one.
    let fine = BeamIndex::build(station, points, coarse / 16.0);
    let mut idx = None;
    let stride = (points.len() / 4096).max(1);
    let (mut near, mut best) = (Vec::new(), Vec::new());
    let nearest = |idx: &BeamIndex, i: usize, w: f64, near: &mut Vec<u32>| {
        idx.within(i, w, near);
        near.iter()
            .map(|&j| chord2(idx.dir[i], idx.dir[j as usize]))
            .filter(|&c| c > 0.0)
            .fold(f64::INFINITY, f64::min)
    };
    for i in (0..points.len()).step_by(stride) {
        let mut m = nearest(&fine, i, fine.cell, &mut near);
        if !m.is_finite() {
            let coarse_idx = idx.get_or_insert_with(|| BeamIndex::build(station, points, coarse));
            m = nearest(coarse_idx, i, coarse, &mut near);
        }
        if m.is_finite() {
            best.push(m.sqrt());
        }
    }
    if best.len() < 2 {
        return None;
    }
    best.sort_by(f64::total_cmp);
    Some(best[best.len() / 2])
}

/// Distance of `x` from the plane of the points `g` (least squares, refitted up to three
/// times without the points far off the last fit); `None` for fewer than three points or a degenerate
/// (collinear) group, whose surface is unknown. `res` is a working list.
fn off_group(x: [f64; 3], g: &[u32], pts: &[[f64; 3]], res: &mut Vec<(f64, u32)>) -> Option<f64> {
    if g.len() < 3 {
        return None;
    }
    let plane = |n: usize, at: &dyn Fn(usize) -> u32| {
        let (c, m) = covariance(n, |k| pts[at(k) as usize]);
        let (vals, nrm) = smallest_eigen(&m);
        (vals[1] > 1e-12 * vals[2].max(1e-300)).then_some((c, nrm))
    };
    let dist = |c: [f64; 3], n: [f64; 3], p: [f64; 3]| {
        ((p[0] - c[0]) * n[0] + (p[1] - c[1]) * n[1] + (p[2] - c[2]) * n[2]).abs()
    };
    let (mut c, mut n) = plane(g.len(), &|k| g[k])?;
    // Refits without the points far off the last fit (other mixed pixels of the same
    // edge among the group tilt a least-squares plane; a few refits find the surface
    // most of the group lies on). The first refit drops at least the worst quarter.
    for round in 0..3 {
        res.clear();
        res.extend(g.iter().map(|&j| (dist(c, n, pts[j as usize]), j)));
        res.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let cut = 3.0 * res[res.len() / 2].0;
        let mut keep = res.partition_point(|e| e.0 <= cut);
        if round == 0 {
            keep = keep.min(g.len() - g.len() / 4);
        }
        let keep = keep.max(3);
        // A trimmed group that turns degenerate keeps the last fit.
        match plane(keep, &|k| res[k].1) {
            Some(f) => (c, n) = f,
            None => break,
        }
    }
    Some(dist(c, n, x))
}

/// What the test saw of one point: the sizes of its nearer and farther groups and its
/// distances off their surfaces (0 where a group is empty), and its tolerance δ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Judged {
    /// Points in the nearer group.
    pub fore: usize,
    /// Points in the farther group.
    pub back: usize,
    /// Neighbours within δ of the point's range (its own surface, if it has one).
    pub same: usize,
    /// Distance off the nearer group's surface.
    pub off_fore: f64,
    /// Distance off the farther group's surface.
    pub off_back: f64,
    /// The range tolerance δ at the point's range.
    pub tol: f64,
    /// [`BeamParams::max_same`].
    pub max_same: usize,
}

impl Judged {
    /// Whether the point is a mixed pixel.
    pub fn mixed(&self) -> bool {
        self.fore > 0
            && self.back > 0
            && self.same <= self.max_same
            && self.off_fore > self.tol
            && self.off_back > self.tol
    }
}

/// Working lists of [`judge`], reused from point to point.
#[derive(Default)]
pub struct Work {
    near: Vec<u32>,
    fore: Vec<u32>,
    back: Vec<u32>,
    res: Vec<(f64, u32)>,
    around: Around,
}

/// Judges point i of `idx` (built over `points` with cell ≥ the window `w`), its
/// neighbours flagged in `skip` (if given) left out.
pub fn judge(
    idx: &BeamIndex,
    points: &[[f64; 3]],
    i: usize,
    w: f64,
    p: &BeamParams,
    skip: Option<&[bool]>,
    wk: &mut Work,
) -> Judged {
    let r = idx.range[i];
    let tol = p.tol_abs + p.tol_rel * r;
    let mut j = Judged {
        fore: 0,
        back: 0,
        same: 0,
        off_fore: 0.0,
        off_back: 0.0,
        tol,
        max_same: p.max_same,
    };
    if r <= 0.0 {
        return j;
    }
    idx.within_around(i, w, &mut wk.near, &mut wk.around);
    wk.near.sort_unstable();
    wk.fore.clear();
    wk.back.clear();
    for &n in &wk.near {
        if skip.is_some_and(|s| s[n as usize]) {
            continue;
        }
        let rn = idx.range[n as usize];
        if rn < r - tol {
            wk.fore.push(n);
        } else if rn > r + tol {
            wk.back.push(n);
        } else {
            j.same += 1;
        }
    }
    j.fore = wk.fore.len();
    j.back = wk.back.len();
    if j.fore > 0 && j.back > 0 {
        extreme_half(&mut wk.fore, &idx.range, false);
        extreme_half(&mut wk.back, &idx.range, true);
        // A group without a surface (fewer than three points, or in a line) cannot
        // show that the point is off it: the point is kept.
        j.off_fore = off_group(points[i], &wk.fore, points, &mut wk.res).unwrap_or(0.0);
        j.off_back = off_group(points[i], &wk.back, points, &mut wk.res).unwrap_or(0.0);
    }
    j
}

/// Keeps the half of group `g` (at least three) farthest from the point's range: the
/// nearest of the nearer group, the farthest of the farther one. Other mixed pixels of
/// the same edge have ranges between the two surfaces, so they are the half dropped.
fn extreme_half(g: &mut Vec<u32>, range: &[f64], far: bool) {
    let key = |j: &u32| range[*j as usize];
    g.sort_by(|a, b| {
        let o = key(a).total_cmp(&key(b)).then(a.cmp(b));
        if far { o.reverse() } else { o }
    });
    g.truncate(g.len().div_ceil(2).max(3).min(g.len()));
}

/// Flags the mixed pixels among one station's points (world coordinates): `true` for
/// a point that lies between a nearer and a farther group of its angular neighbours and
/// off both their surfaces. `step` is the scan's angular step (chord, radians for small
/// angles), e.g. from [`angular_step`]. The result does not depend on the order of
/// `points` (each point is judged on its neighbours' values alone).
///
/// In rounds ([`BeamParams::rounds`]): each judges every point again without the
/// points the round before flagged as neighbours, so that a curtain of mixed pixels
/// behind an edge neither hides the surfaces of its members' neighbours nor makes the
/// edge's own surface points look stranded; the last round's flags are the answer. A
/// point's flags depend only on the points within `rounds` windows of its direction
/// (what a caller working in angular tiles must load around a tile).
pub fn mixed_pixels(
    station: [f64; 3],
    points: &[[f64; 3]],
    step: f64,
    p: &BeamParams,
) -> Vec<bool> {
    let w = step * p.window_steps;
    let idx = BeamIndex::build(station, points, w);
    let mut wk = Work::default();
    let mut flags = vec![false; points.len()];
    for i in idx.in_cell_order() {
        flags[i] = judge(&idx, points, i, w, p, None, &mut wk).mixed();
    }
    // A round judges a point on its neighbours' flags of the round before, so a point
    // none of whose neighbours changed flag since then gets the same answer again: only
    // the neighbours of changed points are judged anew (the neighbour relation is
    // symmetric). Round 1 judged on no flags at all.
    let mut changed: Vec<u32> = (0..points.len() as u32)
        .filter(|&i| flags[i as usize])
        .collect();
    let mut dirty = vec![false; points.len()];
    let mut todo: Vec<u32> = Vec::new();
    let mut next: Vec<(u32, bool)> = Vec::new();
    let (mut near, mut around) = (Vec::new(), Around::default());
    for _ in 1..p.rounds.max(1) {
        todo.clear();
        for &c in &changed {
            idx.within_around(c as usize, w, &mut near, &mut around);
            for &j in &near {
                if !std::mem::replace(&mut dirty[j as usize], true) {
                    todo.push(j);
                }
            }
        }
        next.clear();
        for &i in &todo {
            dirty[i as usize] = false;
            let f = judge(&idx, points, i as usize, w, p, Some(&flags), &mut wk).mixed();
            next.push((i, f));
        }
        changed.clear();
        for &(i, f) in &next {
            if flags[i as usize] != f {
                flags[i as usize] = f;
                changed.push(i);
            }
        }
        if changed.is_empty() {
            break;
        }
    }
    flags
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wall at range 5 over the left half of a fan of beams, a wall at range 10
    /// behind, one beam at the edge returning 7.5.
    fn fan(mixed: f64) -> Vec<[f64; 3]> {
        let step = 0.002;
        let mut pts = Vec::new();
        for row in -10..=10 {
            for col in -10..=10 {
                let (a, e) = (col as f64 * step, row as f64 * step);
                let d = [e.cos() * a.cos(), e.cos() * a.sin(), e.sin()];
                let r = if col == 0 && row == 0 {
                    mixed
                } else if col < 0 || (col == 0 && row < 0) {
                    5.0 / d[0]
                } else {
                    10.0 / d[0]
                };
                pts.push(d.map(|c| c * r));
            }
        }
        pts
    }

    #[test]
    fn a_point_between_two_walls_is_flagged_and_the_walls_are_not() {
        let pts = fan(7.5);
        let step = angular_step([0.0; 3], &pts, 0.02).unwrap();
        assert!((step - 0.002).abs() < 1e-4, "{step}");
        let f = mixed_pixels([0.0; 3], &pts, step, &BeamParams::default());
        let centre = pts.len() / 2;
        assert!(f[centre]);
        assert_eq!(f.iter().filter(|&&b| b).count(), 1);
    }

    #[test]
    fn a_point_on_the_wall_at_the_edge_is_kept() {
        let pts = fan(5.0 / (0.0f64).cos());
        let f = mixed_pixels([0.0; 3], &pts, 0.002, &BeamParams::default());
        assert!(!f.iter().any(|&b| b));
    }

    #[test]
    fn a_grazing_floor_is_kept() {
        // A floor 1.5 below the station seen from 10 to 40 m away: ranges jump by
        // decimetres from beam to beam, but every point lies on its neighbours' plane.
        let step = 0.001;
        let mut pts = Vec::new();
        for row in 0..60 {
            for col in -20..=20 {
                let e = -0.0375 - row as f64 * step * 1.2;
                let a = col as f64 * step;
                let d = [e.cos() * a.cos(), e.cos() * a.sin(), e.sin()];
                let r = -1.5 / d[2];
                pts.push(d.map(|c| c * r));
            }
        }
        let f = mixed_pixels([0.0; 3], &pts, step, &BeamParams::default());
        assert_eq!(f.iter().filter(|&&b| b).count(), 0);
    }

    /// The rounds as first written: every point judged again each round.
    fn mixed_pixels_plain(
        station: [f64; 3],
        points: &[[f64; 3]],
        step: f64,
        p: &BeamParams,
    ) -> Vec<bool> {
        let w = step * p.window_steps;
        let idx = BeamIndex::build(station, points, w);
        let mut wk = Work::default();
        let mut flags: Vec<bool> = (0..points.len())
            .map(|i| judge(&idx, points, i, w, p, None, &mut wk).mixed())
            .collect();
        for _ in 1..p.rounds.max(1) {
            let next: Vec<bool> = (0..points.len())
                .map(|i| judge(&idx, points, i, w, p, Some(&flags), &mut wk).mixed())
                .collect();
            flags = next;
        }
        flags
    }

    /// A fan of beams over a random staircase of walls, with random mixed ranges at
    /// some edges and random range noise.
    fn random_scan(seed: u64) -> Vec<[f64; 3]> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut rnd = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let step = 0.002;
        let walls: Vec<f64> = (0..6).map(|_| 4.0 + 8.0 * rnd()).collect();
        let mut pts = Vec::new();
        for row in -15..=15 {
            for col in -40..=40 {
                let (a, e) = (col as f64 * step, row as f64 * step);
                let d = [e.cos() * a.cos(), e.cos() * a.sin(), e.sin()];
                let band = ((col + 40) / 14) as usize;
                let mut r = walls[band] / d[0] + 0.005 * (rnd() - 0.5);
                if (col + 40) % 14 == 0 && band > 0 && rnd() < 0.6 {
                    let t = rnd();
                    r = (walls[band - 1] * t + walls[band] * (1.0 - t)) / d[0];
                }
                pts.push(d.map(|c| c * r));
            }
        }
        pts
    }

    #[test]
    fn rounds_on_changed_neighbours_give_the_flags_of_full_rounds() {
        let (mut some, mut differs) = (0, 0);
        for seed in 1..=12 {
            let pts = random_scan(seed);
            let once = mixed_pixels_plain([0.0; 3], &pts, 0.002, &BeamParams::default());
            for rounds in [1, 2, 4, 6] {
                let p = BeamParams {
                    rounds,
                    ..BeamParams::default()
                };
                let a = mixed_pixels([0.0; 3], &pts, 0.002, &p);
                let b = mixed_pixels_plain([0.0; 3], &pts, 0.002, &p);
                assert_eq!(a, b, "seed {seed} rounds {rounds}");
                some += a.iter().filter(|&&f| f).count();
                differs += (rounds == 1 && a != once) as usize;
            }
        }
        // The scans have mixed pixels, and later rounds change flags of the first.
        assert!(some > 0 && differs > 0, "{some} flagged, {differs} differ");
    }

    #[test]
    fn within_is_the_brute_force_set() {
        let pts = random_scan(3);
        let w = 0.005;
        let idx = BeamIndex::build([0.0; 3], &pts, w);
        let mut got = Vec::new();
        for i in (0..pts.len()).step_by(7) {
            idx.within(i, w, &mut got);
            got.sort_unstable();
            let want: Vec<u32> = (0..pts.len())
                .filter(|&j| j != i && chord2(idx.dir[i], idx.dir[j]) <= w * w)
                .map(|j| j as u32)
                .collect();
            assert_eq!(got, want, "point {i}");
        }
    }

    /// The step as first written: every nearest direction in the coarse grid.
    fn angular_step_coarse(station: [f64; 3], points: &[[f64; 3]], coarse: f64) -> Option<f64> {
        let idx = BeamIndex::build(station, points, coarse);
        let stride = (points.len() / 4096).max(1);
        let (mut near, mut best) = (Vec::new(), Vec::new());
        for i in (0..points.len()).step_by(stride) {
            idx.within(i, coarse, &mut near);
            let m = near
                .iter()
                .map(|&j| chord2(idx.dir[i], idx.dir[j as usize]))
                .filter(|&c| c > 0.0)
                .fold(f64::INFINITY, f64::min);
            if m.is_finite() {
                best.push(m.sqrt());
            }
        }
        (best.len() >= 2).then(|| {
            best.sort_by(f64::total_cmp);
            best[best.len() / 2]
        })
    }

    #[test]
    fn the_fine_grid_gives_the_coarse_step() {
        for seed in 1..=4 {
            let pts = random_scan(seed);
            // Steps below and above the fine cell (coarse / 16), and none at all.
            for coarse in [0.05, 0.02, 0.004, 0.0015] {
                let a = angular_step([0.0; 3], &pts, coarse);
                assert_eq!(
                    a,
                    angular_step_coarse([0.0; 3], &pts, coarse),
                    "{seed} {coarse}"
                );
            }
        }
        assert_eq!(angular_step([0.0; 3], &random_scan(1), 0.0015), None);
    }

    #[test]
    fn params_are_checked() {
        assert!(BeamParams::default().validate().is_ok());
        let bad = BeamParams {
            window_steps: 0.5,
            ..BeamParams::default()
        };
        assert!(bad.validate().is_err());
    }
}
