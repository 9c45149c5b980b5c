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

/// Positions as arrays per axis.
pub type Axes<'a> = [&'a mut [f64]; 3];

/// Applies one umbrella step x ← x + f·Δx per factor in `factors`, in order, to `pos`;
/// `spare` (same length) is working space. Δx_i = Σ_j w_ij (x_j − x_i), summed in
/// neighbour order so results are bitwise stable for any thread count.
pub fn smooth<I: AsIndex>(pos: Axes, spare: Axes, hoods: &Hoods<I>, factors: &[f64]) {
    let [px, py, pz] = pos;
    let [sx, sy, sz] = spare;
    let (mut cur, mut next) = ([px, py, pz], [sx, sy, sz]);
    for &f in factors {
        {
            let [cx, cy, cz] = &cur;
            step([cx, cy, cz], &mut next, hoods, f);
        }
        std::mem::swap(&mut cur, &mut next);
    }
    if factors.len() % 2 == 1 {
        // The result is in the spare arrays: copy it back.
        for a in 0..3 {
            next[a].copy_from_slice(cur[a]);
        }
    }
}

/// One umbrella step: `next[i] = cur[i] + f·Σ_j w_ij (cur[j] − cur[i])` for every i below
/// `next`'s length (which may be shorter than `cur`: the points of a region whose
/// neighbourhoods lie within `cur`). The one formula of every smoothing step.
pub fn step<I: AsIndex>(cur: [&[f64]; 3], next: &mut Axes, hoods: &Hoods<I>, f: f64) {
    const BLOCK: usize = 4096;
    let [cx, cy, cz] = cur;
    let [nx, ny, nz] = next;
    nx.par_chunks_mut(BLOCK)
        .zip(ny.par_chunks_mut(BLOCK))
        .zip(nz.par_chunks_mut(BLOCK))
        .enumerate()
        .for_each(|(b, ((ox, oy), oz))| {
            for t in 0..ox.len() {
                let i = b * BLOCK + t;
                let (xi, yi, zi) = (cx[i], cy[i], cz[i]);
                let mut d = [0.0f64; 3];
                for (&j, &w) in hoods.of(i).iter().zip(hoods.weights(i)) {
                    let j = j.at();
                    d[0] += w * (cx[j] - xi);
                    d[1] += w * (cy[j] - yi);
                    d[2] += w * (cz[j] - zi);
                }
                ox[t] = xi + f * d[0];
                oy[t] = yi + f * d[1];
                oz[t] = zi + f * d[2];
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
        let (mut x, mut y, mut z) = (vec![0.0, 1.0, 2.0], vec![0.0, 1.0, 0.0], vec![0.0; 3]);
        let mut s = [vec![9.0; 3], vec![9.0; 3], vec![9.0; 3]];
        let [s0, s1, s2] = &mut s;
        smooth([&mut x, &mut y, &mut z], [s0, s1, s2], &hoods, &[0.5]);
        assert_eq!(x, vec![0.5, 1.0, 1.5]);
        assert_eq!(y, vec![0.5, 1.0, 0.5]);
        // Two steps end in `pos` without a copy; the same as two single steps.
        let (mut x2, mut y2, mut z2) = (vec![0.0, 1.0, 2.0], vec![0.0, 1.0, 0.0], vec![0.0; 3]);
        let [s0, s1, s2] = &mut s;
        smooth(
            [&mut x2, &mut y2, &mut z2],
            [s0, s1, s2],
            &hoods,
            &[0.5, 0.5],
        );
        let [s0, s1, s2] = &mut s;
        smooth([&mut x, &mut y, &mut z], [s0, s1, s2], &hoods, &[0.5]);
        assert_eq!((x, y, z), (x2, y2, z2));
    }

    #[test]
    fn taubin_factors() {
        assert_eq!(factors(true, 0.5, -0.53, 2), vec![0.5, -0.53, 0.5, -0.53]);
        assert_eq!(factors(false, 0.5, -0.53, 2), vec![0.5, 0.5]);
    }
}
