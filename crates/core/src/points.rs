//! A point set: the points handed to the arithmetic for one unit of work, as arrays
//! per axis.
//!
//! A set holds its *core* points (the ones it reports results for) and a *halo* of
//! surrounding points. The [`Region`] says which part of space was loaded completely,
//! so neighbour queries can tell whether their answer is certainly the global one.
//! The arithmetic sees only this type: no files, no store, no other chunks.

use crate::ids::PointId;

/// An axis-aligned box that was loaded completely: every alive point of the cloud
/// inside it is in the chunk. Faces that lie beyond the cloud's bounds are open
/// (nothing exists past them), so they never limit certification.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Region {
    /// Lower corner.
    pub lo: [f64; 3],
    /// Upper corner.
    pub hi: [f64; 3],
    /// Per axis: the lower face is at or beyond the cloud's lower bound.
    pub open_lo: [bool; 3],
    /// Per axis: the upper face is at or beyond the cloud's upper bound.
    pub open_hi: [bool; 3],
}

/// Relative safety margin for certification against rounding in the box tests.
const MARGIN: f64 = 1e-9;

impl Default for Region {
    fn default() -> Region {
        Region::everything()
    }
}

impl Region {
    /// A region holding the whole cloud: every query is certified.
    pub fn everything() -> Region {
        Region {
            lo: [f64::NEG_INFINITY; 3],
            hi: [f64::INFINITY; 3],
            open_lo: [true; 3],
            open_hi: [true; 3],
        }
    }

    /// The box `[lo, hi]` inside a cloud whose bounds are `[cloud_lo, cloud_hi]`.
    pub fn new(lo: [f64; 3], hi: [f64; 3], cloud_lo: [f64; 3], cloud_hi: [f64; 3]) -> Region {
        let mut r = Region {
            lo,
            hi,
            open_lo: [false; 3],
            open_hi: [false; 3],
        };
        for a in 0..3 {
            r.open_lo[a] = lo[a] <= cloud_lo[a];
            r.open_hi[a] = hi[a] >= cloud_hi[a];
        }
        r
    }

    /// True if every face is open (the region holds the whole cloud).
    pub fn is_everything(&self) -> bool {
        self.open_lo.iter().chain(self.open_hi.iter()).all(|&o| o)
    }

    /// Whether `p` lies in the closed box.
    #[inline]
    pub fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.lo[a] && p[a] <= self.hi[a])
    }

    /// Radius around `p` within which the loaded set is certainly complete
    /// (infinite when every face is open), shrunk by a small safety margin.
    #[inline]
    pub fn clearance(&self, p: [f64; 3]) -> f64 {
        let mut c = f64::INFINITY;
        for a in 0..3 {
            if !self.open_lo[a] {
                c = c.min(p[a] - self.lo[a]);
            }
            if !self.open_hi[a] {
                c = c.min(self.hi[a] - p[a]);
            }
        }
        if c.is_finite() {
            (c - MARGIN * (1.0 + c.abs())).max(0.0)
        } else {
            c
        }
    }
}

/// Points of one unit of work, arrays per axis, coordinates in f64 about the global
/// origin. Indices into these arrays are local to the set.
#[derive(Debug, Clone, Default)]
pub struct Points {
    /// x coordinates.
    pub x: Vec<f64>,
    /// y coordinates.
    pub y: Vec<f64>,
    /// z coordinates.
    pub z: Vec<f64>,
    /// Global point ids; tie-breaks use them.
    pub id: Vec<PointId>,
    /// True for the points this chunk reports results for.
    pub core: Vec<bool>,
    /// Points whose k-NN is known to be exact whatever the region says (injected by
    /// the engine after an exact global search).
    pub pinned: Vec<bool>,
    /// The completely loaded region.
    pub region: Region,
}

impl Points {
    /// An empty set covering `region`.
    pub fn with_region(region: Region) -> Points {
        Points {
            region,
            ..Points::default()
        }
    }

    /// A set holding a whole cloud, every point core.
    pub fn whole(x: Vec<f64>, y: Vec<f64>, z: Vec<f64>, id: Vec<PointId>) -> Points {
        let n = x.len();
        Points {
            x,
            y,
            z,
            id,
            core: vec![true; n],
            pinned: vec![false; n],
            region: Region::everything(),
        }
    }

    /// Appends one point.
    #[inline]
    pub fn push(&mut self, p: [f64; 3], id: PointId, core: bool) {
        self.x.push(p[0]);
        self.y.push(p[1]);
        self.z.push(p[2]);
        self.id.push(id);
        self.core.push(core);
        self.pinned.push(false);
    }

    /// Number of loaded points (core and halo).
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True if no point is loaded.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Position of point `i`.
    #[inline]
    pub fn pos(&self, i: usize) -> [f64; 3] {
        [self.x[i], self.y[i], self.z[i]]
    }

    /// Bytes held by the arrays (for the memory budget).
    pub fn heap_bytes(&self) -> usize {
        self.x.capacity() * 8 * 3 + self.id.capacity() * 8 + self.core.capacity() * 2
    }
}

/// Squared distance, always evaluated in this order so every caller agrees bitwise.
#[inline]
pub fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    let dz = a[2] - b[2];
    dx * dx + dy * dy + dz * dz
}
