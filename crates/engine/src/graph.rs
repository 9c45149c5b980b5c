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

/// Slots handled per parallel task (a multiple of 64: whole words of a bit set).
pub(crate) const BLOCK: usize = 4096;

/// Bit `s` of a bit set by slot (bit s % 64 of word s / 64): an eighth of a byte array.
#[inline]
pub fn is_set(bits: &[u64], s: usize) -> bool {
    (bits[s / 64] >> (s % 64)) & 1 != 0
}

/// k-NN lists by store slot, ordered by (distance, global id).
///
/// A row holds k slots; a list shorter than k ends at the first [`Slot::NONE`] of its
/// row (no length array: 2 bytes a point less). Slots are below `u32::MAX`, so the
/// sentinel is never a neighbour.
pub struct Graph {
    /// Neighbours per list.
    pub k: usize,
    points: usize,
    nbr: ScratchVec<Slot>,
}

/// The lists of a [`Graph`], borrowed once for a loop over many of them.
#[derive(Clone, Copy)]
pub struct Lists<'a> {
    nbr: &'a [Slot],
    k: usize,
}

impl<'a> Lists<'a> {
    /// The neighbour slots of slot `s`.
    #[inline]
    pub fn of(&self, s: usize) -> &'a [Slot] {
        let row = &self.nbr[s * self.k..(s + 1) * self.k];
        match row.last() {
            // A full list (nearly all of them): one comparison.
            Some(&last) if last != Slot::NONE => row,
            _ => &row[..row.iter().position(|&j| j == Slot::NONE).unwrap_or(0)],
        }
    }

    /// The stride-k rows (entries past a list's end are [`Slot::NONE`]).
    pub fn rows(&self) -> &'a [Slot] {
        self.nbr
    }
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
        let mut nbr = scratch.alloc::<Slot>(slots, "graph-nbr.bin")?;
        nbr.as_mut_slice()
            .par_chunks_mut(BLOCK * k.max(1))
            .for_each(|rows| rows.fill(Slot::NONE));
        Ok(Graph { k, points, nbr })
    }

    /// Number of slots.
    pub fn points(&self) -> usize {
        self.points
    }

    /// Sets the list of slot `s` (at most k entries, nearest first).
    pub fn set(&mut self, s: usize, list: impl IntoIterator<Item = Slot>) {
        let k = self.k;
        let row = &mut self.nbr.as_mut_slice()[s * k..s * k + k];
        let mut n = 0;
        for (slot, v) in row.iter_mut().zip(list) {
            debug_assert!(v != Slot::NONE, "a list holds a point outside the store");
            *slot = v;
            n += 1;
        }
        row[n..].fill(Slot::NONE);
    }

    /// The neighbour slots of slot `s`.
    #[inline]
    pub fn of(&self, s: usize) -> &[Slot] {
        self.lists().of(s)
    }

    /// Every list, for loops over many of them.
    pub fn lists(&self) -> Lists<'_> {
        Lists {
            nbr: self.nbr.as_slice(),
            k: self.k,
        }
    }

    /// Marks in the bit set `stale` (one bit a slot, [`is_set`]; `alive.len()`
    /// bits) the alive slots whose list must be computed again: shorter than k, or
    /// holding a point that is no longer alive. Returns their count.
    pub fn mark_stale(&self, alive: &[u8], stale: &mut [u64]) -> u64 {
        let lists = self.lists();
        let k = self.k;
        debug_assert_eq!(stale.len(), alive.len().div_ceil(64));
        stale
            .par_chunks_mut(BLOCK / 64)
            .enumerate()
            .map(|(b, words)| {
                let mut n = 0;
                for (w, word) in words.iter_mut().enumerate() {
                    let base = (b * (BLOCK / 64) + w) * 64;
                    let mut bits = 0u64;
                    for s in base..(base + 64).min(alive.len()) {
                        let list = lists.of(s);
                        let bad = alive[s] != 0
                            && (list.len() < k || list.iter().any(|&j| alive[j.index()] == 0));
                        bits |= (bad as u64) << (s - base);
                        n += bad as u64;
                    }
                    *word = bits;
                }
                n
            })
            .sum()
    }

    /// Exact moments of the k-th neighbour distance over the alive slots (for ε).
    pub fn kth_moments(&self, pos: [&[f64]; 3], alive: &[u8], fp: &FixedPoint) -> Moments {
        let lists = self.lists();
        let k = self.k;
        let [x, y, z] = pos;
        (0..alive.len().div_ceil(BLOCK))
            .into_par_iter()
            .map(|b| {
                let mut m = Moments::default();
                for s in b * BLOCK..((b + 1) * BLOCK).min(alive.len()) {
                    let list = lists.of(s);
                    if alive[s] == 0 || list.len() != k || k == 0 {
                        continue;
                    }
                    let j = list[k - 1].index();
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

#[cfg(test)]
mod tests {
    use super::*;

    fn slots(v: &[u32]) -> Vec<Slot> {
        v.iter().map(|&s| Slot(s)).collect()
    }

    /// Lists end at the sentinel: a new graph's lists are empty, a list may be shorter
    /// than k, and a shorter list set over a longer one leaves none of the old entries.
    #[test]
    fn lists_shorter_than_k_end_at_the_sentinel() {
        let mut g = Graph::new(4, 3, &Scratch::heap()).unwrap();
        assert_eq!(g.points(), 4);
        assert!((0..4).all(|s| g.of(s).is_empty()));
        g.set(0, slots(&[1, 2, 3]));
        g.set(1, slots(&[0]));
        g.set(2, slots(&[3, 1, 0, 1])); // beyond k: cut at k
        assert_eq!(g.of(0), &slots(&[1, 2, 3])[..]);
        assert_eq!(g.of(1), &slots(&[0])[..]);
        assert_eq!(g.of(2), &slots(&[3, 1, 0])[..]);
        assert!(g.of(3).is_empty());
        g.set(0, slots(&[2, 0]));
        assert_eq!(g.of(0), &slots(&[2, 0])[..]);
        g.set(1, []);
        assert!(g.of(1).is_empty());
        assert_eq!(g.lists().rows().len(), 12);
        // Stale: alive and shorter than k (0, 1, 3), or holding a dead point (2 holds 1).
        let alive = [1, 0, 1, 1];
        let mut stale = [u64::MAX];
        let bits = |st: &[u64]| (0..4).map(|s| is_set(st, s) as u8).collect::<Vec<_>>();
        assert_eq!(g.mark_stale(&alive, &mut stale), 3);
        assert_eq!(bits(&stale), [1, 0, 1, 1]);
        assert_eq!(stale, [0b1101]);
        g.set(2, slots(&[3, 0, 1]));
        g.set(3, slots(&[0, 2, 1]));
        let alive = [1, 1, 1, 1];
        assert_eq!(g.mark_stale(&alive, &mut stale), 2);
        assert_eq!(bits(&stale), [1, 1, 0, 0]);
    }

    /// The stale bits over several words and parallel blocks: bit s is slot s's.
    #[test]
    fn stale_bits_span_words_and_blocks() {
        let n = 2 * BLOCK + 70;
        let mut g = Graph::new(n, 2, &Scratch::heap()).unwrap();
        // Slot s lists its two successors; every third slot is dead; slot 5's list is
        // left empty.
        for s in (0..n).filter(|&s| s != 5) {
            g.set(s, [Slot(((s + 1) % n) as u32), Slot(((s + 2) % n) as u32)]);
        }
        let alive: Vec<u8> = (0..n).map(|s| (s % 3 != 0) as u8).collect();
        let want: Vec<bool> = (0..n)
            .map(|s| {
                alive[s] != 0 && (s == 5 || alive[(s + 1) % n] == 0 || alive[(s + 2) % n] == 0)
            })
            .collect();
        let mut stale = vec![u64::MAX; n.div_ceil(64)];
        let count = g.mark_stale(&alive, &mut stale);
        assert_eq!(count, want.iter().filter(|&&w| w).count() as u64);
        assert!((0..n).all(|s| is_set(&stale, s) == want[s]));
        // The bits past the last slot are clear.
        assert_eq!(stale[n / 64] >> (n % 64), 0);
    }

    /// k = 1 and k = 0: a one-entry row and an empty one.
    #[test]
    fn tiny_k_rows() {
        let mut g = Graph::new(3, 1, &Scratch::heap()).unwrap();
        g.set(2, slots(&[0]));
        assert_eq!(g.of(2), &slots(&[0])[..]);
        assert!(g.of(0).is_empty() && g.of(1).is_empty());
        let g = Graph::new(3, 0, &Scratch::heap()).unwrap();
        assert_eq!(g.points(), 3);
        assert!(g.of(1).is_empty());
    }
}
