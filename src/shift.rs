//! The paper's shift score over the global graph (SPEC §1 steps 3–7).
//!
//! With every point's exact k-NN list in the [`Graph`], the rest of the method needs
//! no spatial queries: ε–k neighbourhoods and their weights come from the lists, the
//! λ/μ steps are sparse products over the whole cloud in store order (neighbours sit in
//! nearby slots, so memory access stays local), and each shift is the displacement along
//! the normal of the smoothed neighbourhood. Nothing here depends on a chunk plan.

use crate::chunk::dist2;
use crate::config::{Params, ShiftKind};
use crate::error::Result;
use crate::graph::{BLOCK, Graph};
use crate::io::mmap::ScratchVec;
use crate::normal::pca_normal;
use crate::smooth::{Hoods, smooth};
use crate::store::Scratch;
use rayon::prelude::*;

/// Working arrays of the shift method, by slot, reused from pass to pass.
pub struct ShiftWork {
    size: ScratchVec<u16>,
    w: ScratchVec<f64>,
    pos: [ScratchVec<f64>; 3],
    spare: [ScratchVec<f64>; 3],
    score: ScratchVec<f64>,
}

/// Inverse-distance weights of one ε–k neighbourhood (SPEC §1 steps 3–4), from the
/// sorted distances `d` of a k-NN list: the prefix within `eps`, or the whole list for
/// an isolated point (empty prefix). Writes the normalised weights into `w` and
/// returns the neighbourhood size.
pub fn hood_weights(d: &[f64], eps: f64, w: &mut [f64]) -> usize {
    let delta = 1e-9 * eps;
    let inside = d.iter().take_while(|&&x| x <= eps).count();
    let m = if inside == 0 { d.len() } else { inside };
    let mut total = 0.0;
    for (slot, &dist) in w[..m].iter_mut().zip(d) {
        *slot = 1.0 / dist.max(delta);
        total += *slot;
    }
    for slot in w[..m].iter_mut() {
        *slot /= total;
    }
    m
}

impl ShiftWork {
    /// Arrays for `points` slots and lists of `k`.
    pub fn new(points: usize, k: usize, scratch: &Scratch) -> Result<ShiftWork> {
        let f = |name: &str| scratch.alloc::<f64>(points, name);
        Ok(ShiftWork {
            size: scratch.alloc::<u16>(points, "hood-size.bin")?,
            w: scratch.alloc::<f64>(points * k, "hood-w.bin")?,
            pos: [
                f("smooth-a-x.bin")?,
                f("smooth-a-y.bin")?,
                f("smooth-a-z.bin")?,
            ],
            spare: [
                f("smooth-b-x.bin")?,
                f("smooth-b-y.bin")?,
                f("smooth-b-z.bin")?,
            ],
            score: f("shift.bin")?,
        })
    }

    /// Computes the shift of every alive slot from the original positions `orig`
    /// (by slot), the graph and the pass's ε. Read them with [`ShiftWork::scores`].
    pub fn run(&mut self, orig: [&[f64]; 3], graph: &Graph, alive: &[u8], eps: f64, p: &Params) {
        let k = graph.k;
        let (nbr, len) = graph.arrays();
        let [ox, oy, oz] = orig;
        // Neighbourhoods and weights.
        self.size
            .as_mut_slice()
            .par_chunks_mut(BLOCK)
            .zip(self.w.as_mut_slice().par_chunks_mut(BLOCK * k))
            .enumerate()
            .for_each(|(b, (size, w))| {
                let mut d = vec![0.0; k];
                for t in 0..size.len() {
                    let s = b * BLOCK + t;
                    if alive[s] == 0 {
                        size[t] = 0;
                        continue;
                    }
                    let l = len[s] as usize;
                    let ps = [ox[s], oy[s], oz[s]];
                    for (dj, &j) in d.iter_mut().zip(&nbr[s * k..s * k + l]) {
                        let j = j as usize;
                        *dj = dist2(ps, [ox[j], oy[j], oz[j]]).sqrt();
                    }
                    size[t] = hood_weights(&d[..l], eps, &mut w[t * k..t * k + k]) as u16;
                }
            });
        let hoods = Hoods {
            stride: k,
            size: self.size.as_slice(),
            idx: nbr,
            w: self.w.as_slice(),
        };
        // Smoothing, on copies of the positions.
        let [px, py, pz] = &mut self.pos;
        let [sx, sy, sz] = &mut self.spare;
        let (px, py, pz) = (px.as_mut_slice(), py.as_mut_slice(), pz.as_mut_slice());
        px.copy_from_slice(ox);
        py.copy_from_slice(oy);
        pz.copy_from_slice(oz);
        smooth(
            [px, py, pz],
            [sx.as_mut_slice(), sy.as_mut_slice(), sz.as_mut_slice()],
            &hoods,
            &p.factors(),
        );
        // Shifts: the displacement along the normal of the smoothed neighbourhood.
        let (px, py, pz) = (&*px, &*py, &*pz);
        let shift = p.shift;
        self.score
            .as_mut_slice()
            .par_chunks_mut(BLOCK)
            .enumerate()
            .for_each(|(b, out)| {
                for (t, o) in out.iter_mut().enumerate() {
                    let s = b * BLOCK + t;
                    if alive[s] == 0 {
                        *o = 0.0;
                        continue;
                    }
                    let disp = [px[s] - ox[s], py[s] - oy[s], pz[s] - oz[s]];
                    let full = (disp[0] * disp[0] + disp[1] * disp[1] + disp[2] * disp[2]).sqrt();
                    let normal = match shift {
                        ShiftKind::Full => None,
                        ShiftKind::Normal => {
                            let nb = hoods.of(s);
                            pca_normal(nb.len() + 1, |t| {
                                let j = if t == 0 { s } else { nb[t - 1] as usize };
                                [px[j], py[j], pz[j]]
                            })
                        }
                    };
                    *o = match normal {
                        Some(nv) => (disp[0] * nv[0] + disp[1] * nv[1] + disp[2] * nv[2]).abs(),
                        None => full,
                    };
                }
            });
    }

    /// Shift per slot (0 for slots that were not alive).
    pub fn scores(&self) -> &[f64] {
        self.score.as_slice()
    }

    /// Smoothed positions per slot.
    pub fn smoothed(&self) -> [&[f64]; 3] {
        [
            self.pos[0].as_slice(),
            self.pos[1].as_slice(),
            self.pos[2].as_slice(),
        ]
    }
}
