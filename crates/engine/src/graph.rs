//! The global neighbour graph: every participating point's k-NN list, by store slot.
//!
//! Each pass's first sweep fills it chunk by chunk (certified lists from the chunk,
//! the rest from exact searches over the store), so every list is the in-core one.
//! Smoothing, normals and shifts then run over the whole cloud with no halo at all
//! (see [`crate::detect::shift`]). A list stays valid from one pass to the next unless one of
//! its points was removed: removing candidates cannot change which of the remaining
//! ones are the k nearest, so later passes query only the stale lists.

use crate::Slot;
use crate::scratch::{Scratch, ScratchVec};
use pointsieve_core::points::dist2;
use pointsieve_core::stats::{FixedPoint, Moments};
use pointsieve_core::{Error, Result};
use rayon::prelude::*;

/// Slots handled per parallel task.
pub(crate) const BLOCK: usize = 4096;

/// k-NN lists by store slot, ordered by (distance, global id).
pub struct Graph {
    /// Neighbours per list.
    pub k: usize,
    nbr: ScratchVec<Slot>,
    len: ScratchVec<u16>,
}

impl Graph {
    /// An empty graph over `points` slots (every list stale).
    pub fn new(points: usize, k: usize, scratch: &Scratch) -> Result<Graph> {
        if points > u32::MAX as usize {
            return Err(Error::Config(format!(
                "{points} points take part; the shift method handles at most {} at once",
                u32::MAX
            )));
        }
        if k > u16::MAX as usize {
            return Err(Error::Config(format!("k = {k} is too large")));
        }
        let slots = points
            .checked_mul(k)
            .ok_or_else(|| Error::Internal("graph size overflow".into()))?;
        Ok(Graph {
            k,
            nbr: scratch.alloc::<Slot>(slots, "graph-nbr.bin")?,
            len: scratch.alloc::<u16>(points, "graph-len.bin")?,
        })
    }

    /// Number of slots.
    pub fn points(&self) -> usize {
        self.len.len()
    }

    /// Sets the list of slot `s` (at most k entries, nearest first).
    pub fn set(&mut self, s: usize, list: impl IntoIterator<Item = Slot>) {
        let k = self.k;
        let row = &mut self.nbr.as_mut_slice()[s * k..s * k + k];
        let mut n = 0;
        for (slot, v) in row.iter_mut().zip(list) {
            *slot = v;
            n += 1;
        }
        self.len.as_mut_slice()[s] = n as u16;
    }

    /// The neighbour slots of slot `s`.
    #[inline]
    pub fn of(&self, s: usize) -> &[Slot] {
        &self.nbr.as_slice()[s * self.k..s * self.k + self.len.as_slice()[s] as usize]
    }

    /// The raw arrays: stride-k neighbour slots and list lengths.
    pub fn arrays(&self) -> (&[Slot], &[u16]) {
        (self.nbr.as_slice(), self.len.as_slice())
    }

    /// Marks in `stale` (by slot) the alive slots whose list must be computed again:
    /// shorter than k, or holding a point that is no longer alive. Returns their count.
    pub fn mark_stale(&self, alive: &[u8], stale: &mut [u8]) -> u64 {
        let (nbr, len) = self.arrays();
        let k = self.k;
        stale
            .par_chunks_mut(BLOCK)
            .enumerate()
            .map(|(b, out)| {
                let mut n = 0;
                for (t, o) in out.iter_mut().enumerate() {
                    let s = b * BLOCK + t;
                    let l = len[s] as usize;
                    let bad = alive[s] != 0
                        && (l < k || nbr[s * k..s * k + l].iter().any(|&j| alive[j.index()] == 0));
                    *o = bad as u8;
                    n += bad as u64;
                }
                n
            })
            .sum()
    }

    /// Exact moments of the k-th neighbour distance over the alive slots (for ε).
    pub fn kth_moments(&self, pos: [&[f64]; 3], alive: &[u8], fp: &FixedPoint) -> Moments {
        let (nbr, len) = self.arrays();
        let k = self.k;
        let [x, y, z] = pos;
        (0..alive.len().div_ceil(BLOCK))
            .into_par_iter()
            .map(|b| {
                let mut m = Moments::default();
                for s in b * BLOCK..((b + 1) * BLOCK).min(alive.len()) {
                    if alive[s] == 0 || len[s] as usize != k || k == 0 {
                        continue;
                    }
                    let j = nbr[s * k + k - 1].index();
                    let d = dist2([x[s], y[s], z[s]], [x[j], y[j], z[j]]).sqrt();
                    m.push(fp.quantise(d));
                }
                m
            })
            .reduce(Moments::default, |mut a, b| {
                a.merge(&b);
                a
            })
    }
}
