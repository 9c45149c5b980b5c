//! Low-pass smoothers over fixed weights: λ/μ (Taubin) and plain Laplacian.
//!
//! Smoothing is only a probe: it moves copies of the positions, never the output.
//! The neighbourhoods come from the engine's global k-NN graph, so a smoothed position
//! is the in-core one by construction, whatever the chunk plan.

use rayon::prelude::*;

/// An index into the position arrays (the engine's store slot, or a plain `u32`).
pub trait AsIndex: Copy + Send + Sync {
    /// The index as a `usize`.
    fn at(self) -> usize;
}

impl AsIndex for u32 {
    #[inline]
    fn at(self) -> usize {
        self as usize
    }
}

/// Flat neighbourhoods with weights: point i owns entries `i*stride..i*stride+size[i]`.
#[derive(Debug, Clone, Copy)]
pub struct Hoods<'a, I: AsIndex = u32> {
    /// Slots per point.
    pub stride: usize,
    /// Neighbourhood size per point (0: the point does not move).
    pub size: &'a [u16],
    /// Indices of the neighbours.
    pub idx: &'a [I],
    /// Normalised weights w_ij (sum to 1 over a neighbourhood).
    pub w: &'a [f64],
}

impl<I: AsIndex> Hoods<'_, I> {
    /// Neighbours of point i.
    #[inline]
    pub fn of(&self, i: usize) -> &[I] {
        &self.idx[i * self.stride..i * self.stride + self.size[i] as usize]
    }

    /// Weights of point i.
    #[inline]
    pub fn weights(&self, i: usize) -> &[f64] {
        &self.w[i * self.stride..i * self.stride + self.size[i] as usize]
    }
}

/// A position (x, y, z). Positions are kept packed, one point per 24 bytes, so that a
/// neighbour's three coordinates come from one cache line (with one array per axis, a
/// step read three scattered lines a neighbour).
pub type Pos = [f64; 3];

/// Applies one umbrella step x ← x + f·Δx per factor in `factors`, in order, to `pos`;
/// `spare` (same length) is working space. Δx_i = Σ_j w_ij (x_j − x_i), summed in
/// neighbour order so results are bitwise stable for any thread count.
pub fn smooth<I: AsIndex>(pos: &mut [Pos], spare: &mut [Pos], hoods: &Hoods<I>, factors: &[f64]) {
    let (mut cur, mut next) = (pos, spare);
    for &f in factors {
        step(cur, next, hoods, f);
        std::mem::swap(&mut cur, &mut next);
    }
    if factors.len() % 2 == 1 {
        // The result is in the spare array: copy it back.
        next.copy_from_slice(cur);
    }
}

/// One umbrella step: `next[i] = cur[i] + f·Σ_j w_ij (cur[j] − cur[i])` for every i below
/// `next`'s length (which may be shorter than `cur`: the points of a region whose
/// neighbourhoods lie within `cur`). The one formula of every smoothing step.
pub fn step<I: AsIndex>(cur: &[Pos], next: &mut [Pos], hoods: &Hoods<I>, f: f64) {
    const BLOCK: usize = 4096;
    next.par_chunks_mut(BLOCK).enumerate().for_each(|(b, out)| {
        for (t, o) in out.iter_mut().enumerate() {
            let i = b * BLOCK + t;
            let [xi, yi, zi] = cur[i];
            let mut d = [0.0f64; 3];
            for (&j, &w) in hoods.of(i).iter().zip(hoods.weights(i)) {
                let p = cur[j.at()];
                d[0] += w * (p[0] - xi);
                d[1] += w * (p[1] - yi);
                d[2] += w * (p[2] - zi);
            }
            *o = [xi + f * d[0], yi + f * d[1], zi + f * d[2]];
        }
    });
}

/// The step factors of a smoother: `[λ, μ]` N times for Taubin, `[λ]` N times for Laplacian.
pub fn factors(taubin: bool, lambda: f64, mu: f64, iterations: usize) -> Vec<f64> {
    let mut f = Vec::with_capacity(iterations * 2);
    for _ in 0..iterations {
        f.push(lambda);
        if taubin {
            f.push(mu);
        }
    }
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn laplacian_on_a_line() {
        // Three points; neighbours: each other; the middle one has no neighbourhood.
        let size = [1u16, 0, 1];
        let idx = [1u32, 0, 0, 2, 1, 0];
        let w = [1.0, 0.0, 0.5, 0.5, 1.0, 0.0];
        let hoods = Hoods {
            stride: 2,
            size: &size,
            idx: &idx,
            w: &w,
        };
        let start = vec![[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [2.0, 0.0, 0.0]];
        let mut p = start.clone();
        let mut s = vec![[9.0; 3]; 3];
        smooth(&mut p, &mut s, &hoods, &[0.5]);
        assert_eq!(p, vec![[0.5, 0.5, 0.0], [1.0, 1.0, 0.0], [1.5, 0.5, 0.0]]);
        // Two steps end in `pos` without a copy; the same as two single steps.
        let mut p2 = start.clone();
        smooth(&mut p2, &mut s, &hoods, &[0.5, 0.5]);
        smooth(&mut p, &mut s, &hoods, &[0.5]);
        assert_eq!(p, p2);
    }

    #[test]
    fn taubin_factors() {
        assert_eq!(factors(true, 0.5, -0.53, 2), vec![0.5, -0.53, 0.5, -0.53]);
        assert_eq!(factors(false, 0.5, -0.53, 2), vec![0.5, 0.5]);
    }
}
