//! PCA normals: a closed-form 3×3 symmetric eigen-solver for the smallest eigenpair,
//! with a robust fallback (cyclic Jacobi rotations).
//!
//! The closed form (the trigonometric solution of the characteristic cubic, and the
//! eigenvector as the largest cross product of two rows of A − λI) is about four
//! times faster than Jacobi, but it loses accuracy when the smallest eigenvalue is
//! nearly repeated. Those matrices (collinear points, coincident points, lines and
//! isotropic blobs) go to Jacobi, which is unconditionally stable: repeated
//! eigenvalues give an orthonormal basis instead of NaN. Both are deterministic
//! functions of the six input numbers.

/// A symmetric 3×3 matrix stored as its upper triangle `[xx, xy, xz, yy, yz, zz]`.
pub type Sym3 = [f64; 6];

/// Eigen-decomposition of a symmetric 3×3 matrix.
///
/// Returns the eigenvalues in ascending order and the matching unit eigenvectors
/// (`vectors[i]` belongs to `values[i]`).
pub fn eigen_sym3(m: &Sym3) -> ([f64; 3], [[f64; 3]; 3]) {
    let mut a = [[m[0], m[1], m[2]], [m[1], m[3], m[4]], [m[2], m[4], m[5]]];
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _sweep in 0..50 {
        let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
        let diag = a[0][0].abs() + a[1][1].abs() + a[2][2].abs();
        if off == 0.0 || off <= diag * 1e-300 || off <= f64::EPSILON * 1e-3 * diag {
            break;
        }
        for (p, q) in [(0usize, 1usize), (0, 2), (1, 2)] {
            let apq = a[p][q];
            if apq == 0.0 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * apq);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            // A' = Jᵀ A J with the rotation J in the (p, q) plane.
            for r in 0..3 {
                let arp = a[r][p];
                let arq = a[r][q];
                a[r][p] = c * arp - s * arq;
                a[r][q] = s * arp + c * arq;
            }
            for r in 0..3 {
                let apr = a[p][r];
                let aqr = a[q][r];
                a[p][r] = c * apr - s * aqr;
                a[q][r] = s * apr + c * aqr;
            }
            for row in v.iter_mut() {
                let vp = row[p];
                let vq = row[q];
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let vals = [a[0][0], a[1][1], a[2][2]];
    let mut order = [0usize, 1, 2];
    // Stable order: ascending value, ties by column index, so the result is deterministic.
    order.sort_by(|&i, &j| vals[i].total_cmp(&vals[j]).then(i.cmp(&j)));
    let mut values = [0.0; 3];
    let mut vectors = [[0.0; 3]; 3];
    for (slot, &col) in order.iter().enumerate() {
        values[slot] = vals[col];
        let mut e = [v[0][col], v[1][col], v[2][col]];
        let n = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
        if n > 0.0 {
            e = [e[0] / n, e[1] / n, e[2] / n];
        }
        vectors[slot] = e;
    }
    (values, vectors)
}

/// Relative gap (λ₁ − λ₀)/(λ₂ − λ₀) below which [`smallest_eigen`] leaves the
/// closed form for Jacobi: the closed-form eigenvector's error grows as the inverse of
/// the gap (about 1e-16/gap radians), so at 1e-4 it stays below 1e-12.
pub const CLOSED_FORM_GAP: f64 = 1e-4;

/// The eigenvalues (ascending) of a symmetric 3×3 matrix and the unit eigenvector of
/// the smallest one: in closed form where the smallest eigenvalue is well separated
/// (see [`CLOSED_FORM_GAP`]), else by [`eigen_sym3`]. λ₀ and the eigenvector match
/// Jacobi's to about 1e-12; λ₁ and λ₂ lose up to half their digits where they nearly
/// coincide (ample for the collinear rule, which compares them at 1e-9).
pub fn smallest_eigen(m: &Sym3) -> ([f64; 3], [f64; 3]) {
    match closed_form(m) {
        Some(r) => r,
        None => {
            let (vals, vecs) = eigen_sym3(m);
            (vals, vecs[0])
        }
    }
}

/// The closed form of [`smallest_eigen`]; `None` where it is not accurate enough.
fn closed_form(m: &Sym3) -> Option<([f64; 3], [f64; 3])> {
    // Scaled to entries of at most 1: no overflow in the cubes, no underflow to zero.
    let scale = m.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    let inv = 1.0 / scale;
    let [a00, a01, a02, a11, a12, a22] = m.map(|v| v * inv);
    let q = (a00 + a11 + a22) / 3.0;
    let (b00, b11, b22) = (a00 - q, a11 - q, a22 - q);
    let p1 = a01 * a01 + a02 * a02 + a12 * a12;
    let p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1;
    // (NaN input: every comparison below is false, and NaN goes to Jacobi's answer.)
    if p2.is_nan() || p2 <= 0.0 {
        return None; // a multiple of the identity
    }
    let p = (p2 / 6.0).sqrt();
    // det(B) / 2 with B = (A − qI) / p.
    let det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02)
        + a02 * (a01 * a12 - b11 * a02);
    let r = (det / (2.0 * p * p * p)).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let l2 = q + 2.0 * p * phi.cos();
    let l0 = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let l1 = (3.0 * q - l2 - l0).clamp(l0, l2);
    let gap = l1 - l0;
    if gap.is_nan() || gap <= CLOSED_FORM_GAP * (l2 - l0) {
        return None;
    }
    // Rows of A − λ₀I span the plane orthogonal to the eigenvector: their largest
    // cross product is the best-conditioned direction of it.
    let r0 = [a00 - l0, a01, a02];
    let r1 = [a01, a11 - l0, a12];
    let r2 = [a02, a12, a22 - l0];
    let cross = |u: [f64; 3], v: [f64; 3]| {
        [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ]
    };
    let norm2 = |v: [f64; 3]| v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    let mut best = cross(r0, r1);
    let mut bn = norm2(best);
    for c in [cross(r0, r2), cross(r1, r2)] {
        let n = norm2(c);
        if n > bn {
            best = c;
            bn = n;
        }
    }
    // The rows have norm of order 1 and the gap is at least 1e-4 of the spread: a
    // product this small means rounding dominates.
    if bn.is_nan() || bn <= 1e-24 {
        return None;
    }
    let n = 1.0 / bn.sqrt();
    Some((
        [l0 * scale, l1 * scale, l2 * scale],
        [best[0] * n, best[1] * n, best[2] * n],
    ))
}

/// Below this ratio of middle to largest eigenvalue the points lie on a line (or on one
/// spot): every direction across the line is an eigenvector of eigenvalue 0, so the
/// "normal" would be an accident of rounding. Such sets have no normal.
pub const COLLINEAR: f64 = 1e-9;

/// The unit normal of a set of positions: the eigenvector of the smallest eigenvalue
/// of their covariance about their mean. `None` for fewer than three points, and for
/// collinear (or coincident) points, whose normal is undefined (see [`COLLINEAR`]).
///
/// `pos(i)` yields the i-th position for `i in 0..count`; the summation order is the
/// index order, so the result does not depend on who calls it.
pub fn pca_normal(count: usize, pos: impl Fn(usize) -> [f64; 3]) -> Option<[f64; 3]> {
    if count < 3 {
        return None;
    }
    let mut mean = [0.0; 3];
    for i in 0..count {
        let p = pos(i);
        mean[0] += p[0];
        mean[1] += p[1];
        mean[2] += p[2];
    }
    let inv = 1.0 / count as f64;
    mean = [mean[0] * inv, mean[1] * inv, mean[2] * inv];
    let mut c = [0.0; 6];
    for i in 0..count {
        let p = pos(i);
        let d = [p[0] - mean[0], p[1] - mean[1], p[2] - mean[2]];
        c[0] += d[0] * d[0];
        c[1] += d[0] * d[1];
        c[2] += d[0] * d[2];
        c[3] += d[1] * d[1];
        c[4] += d[1] * d[2];
        c[5] += d[2] * d[2];
    }
    let (vals, normal) = smallest_eigen(&c);
    if vals[1] <= COLLINEAR * vals[2] {
        return None;
    }
    Some(normal)
}

/// Mean and population covariance of `count` positions, summed in index order.
pub fn covariance(count: usize, pos: impl Fn(usize) -> [f64; 3]) -> ([f64; 3], Sym3) {
    let mut mean = [0.0; 3];
    for i in 0..count {
        let p = pos(i);
        for a in 0..3 {
            mean[a] += p[a];
        }
    }
    let inv = 1.0 / count.max(1) as f64;
    mean = mean.map(|v| v * inv);
    let mut c = [0.0; 6];
    for i in 0..count {
        let p = pos(i);
        let d = [p[0] - mean[0], p[1] - mean[1], p[2] - mean[2]];
        c[0] += d[0] * d[0];
        c[1] += d[0] * d[1];
        c[2] += d[0] * d[2];
        c[3] += d[1] * d[1];
        c[4] += d[1] * d[2];
        c[5] += d[2] * d[2];
    }
    (mean, c.map(|v| v * inv))
}

/// How far `x` lies off the plane of its neighbours, in units of their own spread
/// across that plane: |(x − c)·n| / max(√λ₀, `floor`), with c, λ₀ and n the mean, the
/// smallest eigenvalue and its eigenvector of the neighbours' covariance (x excluded).
/// A scale-free score: large for a point hovering beside a surface, whatever the
/// surface's roughness or the sampling density.
pub fn plane_z(x: [f64; 3], count: usize, pos: impl Fn(usize) -> [f64; 3], floor: f64) -> f64 {
    let (off, spread) = plane_parts(x, count, pos);
    off / spread.max(floor)
}

/// The two parts of [`plane_z`] before the floor: (|(x − c)·n|, √λ₀), so that the score
/// can be formed later, when the floor is known, as `off / spread.max(floor)`, with the
/// same bits as [`plane_z`]. Fewer than 3 neighbours give (0, 1): a score of 0.
pub fn plane_parts(x: [f64; 3], count: usize, pos: impl Fn(usize) -> [f64; 3]) -> (f64, f64) {
    if count < 3 {
        return (0.0, 1.0);
    }
    let (c, cov) = covariance(count, pos);
    let (vals, n) = smallest_eigen(&cov);
    let d = (x[0] - c[0]) * n[0] + (x[1] - c[1]) * n[1] + (x[2] - c[2]) * n[2];
    (d.abs(), vals[0].max(0.0).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rot(axis: [f64; 3], ang: f64) -> [[f64; 3]; 3] {
        let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
        let (x, y, z) = (axis[0] / n, axis[1] / n, axis[2] / n);
        let (s, c) = ang.sin_cos();
        let t = 1.0 - c;
        [
            [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
            [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
            [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
        ]
    }

    /// M = R diag(l) Rᵀ: the columns of R are the eigenvectors.
    fn build(r: &[[f64; 3]; 3], l: [f64; 3]) -> Sym3 {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|k| r[i][k] * l[k] * r[j][k]).sum();
            }
        }
        [m[0][0], m[0][1], m[0][2], m[1][1], m[1][2], m[2][2]]
    }

    fn check(m: &Sym3, l: [f64; 3]) {
        let (vals, vecs) = eigen_sym3(m);
        let mut sorted = l;
        sorted.sort_by(f64::total_cmp);
        let scale = l.iter().fold(1.0f64, |a, b| a.max(b.abs()));
        for i in 0..3 {
            assert!(
                (vals[i] - sorted[i]).abs() < 1e-12 * scale,
                "{vals:?} vs {sorted:?}"
            );
            // A v = λ v
            let v = vecs[i];
            let full = [[m[0], m[1], m[2]], [m[1], m[3], m[4]], [m[2], m[4], m[5]]];
            for (r, row) in full.iter().enumerate() {
                let av: f64 = (0..3).map(|c| row[c] * v[c]).sum();
                assert!((av - vals[i] * v[r]).abs() < 1e-10 * scale);
            }
            let n: f64 = v.iter().map(|a| a * a).sum();
            assert!((n - 1.0).abs() < 1e-12);
        }
        // Orthogonality, also for repeated eigenvalues.
        for i in 0..3 {
            for j in (i + 1)..3 {
                let d: f64 = (0..3).map(|c| vecs[i][c] * vecs[j][c]).sum();
                assert!(d.abs() < 1e-10, "not orthogonal: {d}");
            }
        }
    }

    #[test]
    fn known_eigenvectors() {
        let r = rot([1.0, 2.0, 3.0], 0.7);
        let m = build(&r, [0.5, 2.0, 7.0]);
        check(&m, [0.5, 2.0, 7.0]);
        let (_, vecs) = eigen_sym3(&m);
        // Smallest eigenvector is the first column of R, up to sign.
        let dot: f64 = (0..3).map(|i| vecs[0][i] * r[i][0]).sum();
        assert!((dot.abs() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn repeated_and_degenerate_eigenvalues() {
        let r = rot([0.3, -1.0, 0.2], 1.3);
        check(&build(&r, [1.0, 1.0, 5.0]), [1.0, 1.0, 5.0]);
        check(&build(&r, [0.0, 3.0, 3.0]), [0.0, 3.0, 3.0]);
        check(&build(&r, [2.0, 2.0, 2.0]), [2.0, 2.0, 2.0]);
        check(&build(&r, [0.0, 0.0, 1.0]), [0.0, 0.0, 1.0]);
        check(&[0.0; 6], [0.0, 0.0, 0.0]);
        check(&build(&r, [1e-12, 1.0, 1e6]), [1e-12, 1.0, 1e6]);
    }

    #[test]
    fn plane_normal() {
        let pts = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.5, 0.2, 0.0],
        ];
        let n = pca_normal(pts.len(), |i| pts[i]).unwrap();
        assert!((n[2].abs() - 1.0).abs() < 1e-12);
        assert!(pca_normal(2, |i| pts[i]).is_none());
        let line = [
            [0.0, 0.0, 0.0],
            [1.0, 2.0, 3.0],
            [2.0, 4.0, 6.0],
            [3.0, 6.0, 9.0],
        ];
        assert!(
            pca_normal(line.len(), |i| line[i]).is_none(),
            "collinear: no normal"
        );
        assert!(
            pca_normal(3, |_| [1.0, 1.0, 1.0]).is_none(),
            "coincident: no normal"
        );
    }

    /// The closed form agrees with Jacobi: the same eigenvalues (λ₀ to 1e-12),
    /// the same smallest eigenvector up to sign to 1e-9, on random rotations of
    /// spectra from isotropic to flat, and on the degenerate ones (which fall back).
    #[test]
    fn closed_form_matches_jacobi() {
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut rnd = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut closed = 0;
        for t in 0..20_000i32 {
            let axis = [rnd() - 0.5, rnd() - 0.5, rnd() - 0.5];
            let r = rot(axis, rnd() * 6.3);
            let e = 10f64.powf(rnd() * 12.0 - 6.0);
            let l = match t % 5 {
                0 => [rnd() * e, 1.0 + rnd(), 2.0 + rnd() * 100.0],
                1 => [0.0, rnd() * e, 1.0],
                2 => [1.0, 1.0 + rnd() * e, 2.0],
                3 => [rnd() * 1e-3, 1.0, 1.0 + rnd() * 1e-3],
                _ => [rnd(), rnd(), rnd()],
            };
            let m = build(&r, l.map(|v| v * 10f64.powi(t % 7 - 3)));
            let (vj, ej) = eigen_sym3(&m);
            let (vc, nc) = smallest_eigen(&m);
            let spread = (vj[2] - vj[0]).abs().max(vj[2].abs() * 1e-300);
            // λ₀ (the plane test's spread) to 1e-12; λ₁ and λ₂ (only compared with
            // each other, in the collinear rule at 1e-9) lose half their digits to the
            // arc cosine when they nearly coincide: to 1e-7.
            for (i, tol) in [(0, 1e-12), (1, 1e-7), (2, 1e-7)] {
                assert!(
                    (vc[i] - vj[i]).abs() <= tol * vj[2].abs().max(spread),
                    "{m:?}: {vc:?} vs {vj:?}"
                );
            }
            let n: f64 = nc.iter().map(|a| a * a).sum();
            assert!((n - 1.0).abs() < 1e-12);
            if closed_form(&m).is_some() {
                closed += 1;
                let dot: f64 = (0..3).map(|i| nc[i] * ej[0][i]).sum();
                assert!(
                    (dot.abs() - 1.0).abs() < 1e-9,
                    "{m:?}: {nc:?} vs {:?}",
                    ej[0]
                );
            } else {
                assert_eq!(nc, ej[0], "the fallback is Jacobi itself");
            }
        }
        // Most matrices take the closed form; the near-repeated ones fall back.
        assert!(
            closed > 12_000 && closed < 20_000,
            "closed form taken {closed} times"
        );
        for m in [
            [0.0; 6],
            [2.0, 0.0, 0.0, 2.0, 0.0, 2.0],
            build(&rot([1.0, 2.0, 3.0], 0.4), [0.0, 0.0, 1.0]),
        ] {
            assert!(closed_form(&m).is_none(), "{m:?} must fall back");
        }
    }
}
