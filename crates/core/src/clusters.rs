//! Small detached clusters (birds, dust, multipath blobs): components of the mutual
//! k-NN graph that are small, far from everything else compared with their own point
//! spacing, and not reached by any denser point. SOR and the shift miss them: inside a
//! blob every point has close neighbours and the blob smooths onto itself.
//!
//! "Apart" is judged against the component's own spacing and density, not a fixed
//! radius, so sparse vegetation, wires and lone genuine returns (which are reached by
//! the denser surface around them) stay.
//!
//! This module holds the arithmetic: a union-find over a caller's array, and the rule
//! that judges a component from its exact statistics.

/// Union-find over indices `0..n`, stored in a caller's `parent` array (so the engine
/// can keep it in a scratch file). The partition it ends with does not depend on the
/// order of the unions.
pub struct UnionFind<'a> {
    parent: &'a mut [u32],
}

impl<'a> UnionFind<'a> {
    /// Every index its own set.
    pub fn new(parent: &'a mut [u32]) -> UnionFind<'a> {
        for (i, p) in parent.iter_mut().enumerate() {
            *p = i as u32;
        }
        UnionFind { parent }
    }

    /// The representative of `i`'s set (the smallest index of the set once
    /// [`UnionFind::flatten`] ran; before that, some member), halving paths on the way.
    #[inline]
    pub fn find(&mut self, mut i: u32) -> u32 {
        while self.parent[i as usize] != i {
            let g = self.parent[self.parent[i as usize] as usize];
            self.parent[i as usize] = g;
            i = g;
        }
        i
    }

    /// Joins the sets of `a` and `b`; the smaller representative wins, so every set
    /// ends up represented by its smallest member whatever the order of the unions.
    #[inline]
    pub fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.parent[hi as usize] = lo;
        }
    }

    /// Points every index straight at its representative (the smallest member), so the
    /// array is a label per index.
    pub fn flatten(mut self) -> &'a mut [u32] {
        for i in 0..self.parent.len() as u32 {
            let r = self.find(i);
            self.parent[i as usize] = r;
        }
        self.parent
    }
}

/// The rule that judges a component, with its constants (measured on the evaluation
/// set: BENCHMARKS.md, quality).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClusterRule {
    /// Smallest component judged (3–4-point fragments are mostly real fine structure).
    pub min_size: usize,
    /// Largest component judged (larger ones are structures, not blobs). Swarms and dust
    /// near a surface reach 100 points (issue 29: 60 left them all in).
    pub max_size: usize,
    /// Components above this size are judged only if denser than the surface nearest to
    /// them (a small tree crown is a floating blob as sparse as the ground; a swarm or a
    /// dust cloud of as many points is denser; issue 29).
    pub sparse_max: usize,
    /// "Denser": own spacing below this many times the surface's spacing (0.7, chosen
    /// on eval_clusters.py's tune seeds 1-3: 0.5 left 50-100-point clusters of 1-3
    /// spacings in).
    pub dense_factor: f64,
    /// Removed only if its gap to the rest exceeds this many times its own spacing.
    pub gap_factor: f64,
    /// Neighbours of the "reach" test: a point outside the component that has one of
    /// its members among its this-many nearest, while being at least about as dense.
    pub reach_k: usize,
    /// "At least about as dense": that point's reach_k-th distance is at most this many
    /// times the component's largest k-th distance.
    pub reach_factor: f64,
    /// Members among that point's reach_k nearest for it to reach the component.
    pub reach_members: usize,
    /// Smallest isotropy of a blob: flat and linear detached pieces are structure.
    pub min_isotropy: f64,
    /// A component denser than the surface it is nearest to (own spacing below
    /// `dense_factor` times the surface's) is also removed, without the reach test, if
    /// its gap exceeds this many times the surface's spacing (see
    /// [`ClusterRule::floats_dense`]).
    pub near_gap: f64,
    /// ... and this many times its own spacing.
    pub near_own_gap: f64,
    /// ... and its isotropy is at least this (flat pieces of wall are still kept).
    pub near_isotropy: f64,
}

impl Default for ClusterRule {
    fn default() -> ClusterRule {
        ClusterRule {
            min_size: 5,
            max_size: 160,
            sparse_max: 60,
            dense_factor: 0.7,
            gap_factor: 6.0,
            reach_k: 16,
            reach_factor: 2.0,
            reach_members: 3,
            min_isotropy: 0.1,
            near_gap: 2.0,
            near_own_gap: 3.0,
            near_isotropy: 0.05,
        }
    }
}

/// Exact statistics of one component.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Component {
    /// Members.
    pub size: usize,
    /// Distinct positions among the members (duplicate returns count once).
    pub distinct: usize,
    /// Mean distance of a member to its nearest neighbour at another position (the
    /// component's spacing).
    pub spacing: f64,
    /// Smallest distance from a member to a point outside the component.
    pub gap: f64,
    /// Mean nearest-neighbour distance around the outside point nearest to the component
    /// (the spacing of the surface it is nearest to; infinite if unknown).
    pub surface_spacing: f64,
    /// Smallest over largest eigenvalue of the members' covariance: near 0 for flat or
    /// linear pieces (a detached patch of wall, a wire), 0.07–0.67 for blobs.
    pub isotropy: f64,
}

impl ClusterRule {
    /// True if a component of `size` members is judged at all.
    pub fn judged(&self, size: usize) -> bool {
        (self.min_size..=self.max_size).contains(&size)
    }

    /// True if the component is far enough from the rest (the reach test comes after).
    /// It needs `min_size` distinct positions: a few stacks of duplicate returns are not
    /// a blob.
    pub fn detached(&self, c: &Component) -> bool {
        self.judged(c.size)
            && (c.size <= self.sparse_max || c.spacing < self.dense_factor * c.surface_spacing)
            && c.distinct >= self.min_size
            && c.gap > self.gap_factor * c.spacing
            && c.isotropy >= self.min_isotropy
    }

    /// True if the component is a blob denser than the surface it is nearest to and
    /// apart from it by more than a couple of that surface's spacings: removed without
    /// the reach test. A small, wide cluster 2–5 surface spacings off the ground has a gap
    /// of only 3–5 of its own spacings, and the surface points below it have some of its
    /// members among their 16 nearest, so [`ClusterRule::detached`] and the reach test
    /// keep it (issue 29: recall 0.00–0.27 in that cell); fine structure that breaks off
    /// a surface as its own component is rarely denser than that surface. Chosen on
    /// `benches/eval_clusters.py`'s tune seeds 1–3: over 5 clouds it added 32 noise
    /// components (1,110 points) and 3 real ones (65 points).
    pub fn floats_dense(&self, c: &Component) -> bool {
        self.judged(c.size)
            && c.distinct >= self.min_size
            && c.spacing < self.dense_factor * c.surface_spacing
            && c.gap > self.near_gap * c.surface_spacing
            && c.gap > self.near_own_gap * c.spacing
            && c.isotropy >= self.near_isotropy
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_partition_does_not_depend_on_the_union_order() {
        let edges = [(0u32, 5u32), (5, 9), (2, 3), (7, 3), (8, 8), (1, 9)];
        let mut a = vec![0u32; 10];
        let mut uf = UnionFind::new(&mut a);
        for &(x, y) in &edges {
            uf.union(x, y);
        }
        let la = uf.flatten().to_vec();
        let mut b = vec![0u32; 10];
        let mut uf = UnionFind::new(&mut b);
        for &(x, y) in edges.iter().rev() {
            uf.union(y, x);
        }
        let lb = uf.flatten().to_vec();
        assert_eq!(la, lb);
        assert_eq!(la, vec![0, 0, 2, 2, 4, 0, 6, 2, 8, 0]);
    }

    #[test]
    fn components_are_judged_by_size_and_gap() {
        let r = ClusterRule::default();
        let c = Component {
            size: 20,
            distinct: 20,
            spacing: 0.1,
            gap: 1.0,
            surface_spacing: f64::INFINITY,
            isotropy: 0.3,
        };
        assert!(
            !r.detached(&Component {
                isotropy: 0.01,
                ..c
            }),
            "a flat piece"
        );
        assert!(r.detached(&c));
        assert!(
            !r.detached(&Component { distinct: 2, ..c }),
            "two stacks of duplicates"
        );
        assert!(!r.detached(&Component { gap: 0.5, ..c }));
        assert!(!r.detached(&Component { size: 4, ..c }));
        assert!(!r.detached(&Component { size: 161, ..c }));
    }

    #[test]
    fn a_blob_denser_than_the_surface_a_few_of_its_spacings_off_is_removed() {
        let r = ClusterRule::default();
        // 3 surface spacings off the ground, but only 5 of its own: not detached.
        let c = Component {
            size: 18,
            distinct: 18,
            spacing: 0.6,
            gap: 3.0,
            surface_spacing: 1.0,
            isotropy: 0.07,
        };
        assert!(!r.detached(&c));
        assert!(r.floats_dense(&c));
        let sparse = Component { spacing: 0.75, ..c };
        assert!(!r.floats_dense(&sparse), "not denser than the surface");
        let near = Component { gap: 1.9, ..c };
        assert!(!r.floats_dense(&near), "within two surface spacings");
        let own = Component {
            gap: 2.65,
            spacing: 0.9,
            surface_spacing: 1.3,
            ..c
        };
        assert!(!r.floats_dense(&own), "within three of its own spacings");
        let flat = Component {
            isotropy: 0.04,
            ..c
        };
        assert!(!r.floats_dense(&flat), "a flat piece");
        let unknown = Component {
            surface_spacing: f64::INFINITY,
            ..c
        };
        assert!(!r.floats_dense(&unknown), "no surface known");
        assert!(!r.floats_dense(&Component { size: 161, ..c }));
    }
}
