//! Low-pass smoothers over fixed weights: λ/μ (Taubin) and plain Laplacian.
//!
//! Smoothing is only a probe: it moves copies of the positions, never the output.
//! Each step also propagates a validity flag: a point's new position is exact only
//! if its own neighbourhood was exact and every neighbour's previous position was,
//! so the engine learns precisely which results a partial load got right.

use rayon::prelude::*;

/// Flat neighbourhoods with weights: point i owns slots `i*stride..i*stride+len[i]`.
#[derive(Debug, Clone, Default)]
pub struct Weights {
    /// Slots per point.
    pub stride: usize,
    /// Neighbourhood size per point.
    pub len: Vec<u32>,
    /// Chunk indices of the neighbours.
    pub idx: Vec<u32>,
    /// Normalised weights w_ij (sum to 1 over a neighbourhood).
    pub w: Vec<f64>,
}

impl Weights {
    /// Neighbours of point i.
    #[inline]
    pub fn of(&self, i: usize) -> &[u32] {
        &self.idx[i * self.stride..i * self.stride + self.len[i] as usize]
    }

    /// Weights of point i.
    #[inline]
    pub fn weights(&self, i: usize) -> &[f64] {
        &self.w[i * self.stride..i * self.stride + self.len[i] as usize]
    }
}

/// Positions being smoothed, arrays per axis, with a validity flag per point.
#[derive(Debug, Clone)]
pub struct Positions {
    /// x.
    pub x: Vec<f64>,
    /// y.
    pub y: Vec<f64>,
    /// z.
    pub z: Vec<f64>,
    /// Whether the position equals what an in-core run would compute.
    pub valid: Vec<bool>,
}

/// Applies one umbrella step x ← x + f·Δx per factor in `factors`, in order.
/// Δx_i = Σ_j w_ij (x_j − x_i), summed in neighbour order so results are bitwise stable.
pub fn smooth(pos: &mut Positions, wts: &Weights, factors: &[f64]) {
    let n = pos.x.len();
    let mut next = Positions {
        x: vec![0.0; n],
        y: vec![0.0; n],
        z: vec![0.0; n],
        valid: vec![false; n],
    };
    for &f in factors {
        let cur = &*pos;
        next.x
            .par_iter_mut()
            .zip(next.y.par_iter_mut())
            .zip(next.z.par_iter_mut())
            .zip(next.valid.par_iter_mut())
            .enumerate()
            .with_min_len(512)
            .for_each(|(i, (((nx, ny), nz), nv))| {
                let (xi, yi, zi) = (cur.x[i], cur.y[i], cur.z[i]);
                let mut d = [0.0f64; 3];
                let mut ok = cur.valid[i];
                for (&j, &w) in wts.of(i).iter().zip(wts.weights(i)) {
                    let j = j as usize;
                    d[0] += w * (cur.x[j] - xi);
                    d[1] += w * (cur.y[j] - yi);
                    d[2] += w * (cur.z[j] - zi);
                    ok &= cur.valid[j];
                }
                *nx = xi + f * d[0];
                *ny = yi + f * d[1];
                *nz = zi + f * d[2];
                *nv = ok;
            });
        std::mem::swap(pos, &mut next);
    }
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
    fn laplacian_on_a_line_and_validity_spreads() {
        // Three points on a line, middle one displaced; neighbours: each other.
        let wts = Weights {
            stride: 2,
            len: vec![1, 2, 1],
            idx: vec![1, 0, 0, 2, 1, 0],
            w: vec![1.0, 0.0, 0.5, 0.5, 1.0, 0.0],
        };
        let mut p = Positions {
            x: vec![0.0, 1.0, 2.0],
            y: vec![0.0, 1.0, 0.0],
            z: vec![0.0; 3],
            valid: vec![true, true, false],
        };
        smooth(&mut p, &wts, &[0.5]);
        assert_eq!(p.x, vec![0.5, 1.0, 1.5]);
        assert_eq!(p.y, vec![0.5, 0.5, 0.5]);
        assert_eq!(p.valid, vec![true, false, false]);
        smooth(&mut p, &wts, &[0.5]);
        assert_eq!(p.valid, vec![false, false, false]);
    }

    #[test]
    fn taubin_factors() {
        assert_eq!(factors(true, 0.5, -0.53, 2), vec![0.5, -0.53, 0.5, -0.53]);
        assert_eq!(factors(false, 0.5, -0.53, 2), vec![0.5, 0.5]);
    }
}
