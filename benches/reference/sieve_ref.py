#!/usr/bin/env python3
"""Independent reference implementation of the pointsieve denoiser (numpy + scipy).

Usage:
    python sieve_ref.py INPUT.las|laz --out-mask MASK.npy
        [--k 10] [--lambda 0.5] [--mu -0.53] [--iterations 10]
        [--sigma 2.0] [--passes 3] [--shift normal|full]
        [--origin data|header|none] [--stats-json STATS.json]

Writes a uint8 array with one entry per input record: 0 = kept, p = removed in
pass p (1-based).  Prints, per pass: epsilon, m, sigma, T and the removed count.

Method (one pass, on the alive points only, recomputed from scratch):
 1. k-NN of every alive point among the OTHER alive points, ordered by
    (squared distance dx*dx+dy*dy+dz*dz in float64, record index); ties exact.
 2. eps = mean over alive points of the distance to the k-th neighbour.
 3. N_i = {j in kNN(i) : |p_i - p_j| <= eps}; if empty, N_i = kNN(i).
 4. phi_ij = 1/max(|p_i-p_j|, 1e-9*eps), w_ij = phi_ij / sum_{l in N_i} phi_il
    (from the original positions, fixed for the pass).
 5. Taubin: x = p; `iterations` times: x += lambda*D(x); x += mu*D(x), with
    D_i(x) = sum_j w_ij (x_j - x_i).
 6. n_i = eigenvector of the smallest eigenvalue of the covariance of the
    smoothed positions {x_i} U {x_j : j in N_i}; none if fewer than 3 points.
 7. s_i = |(x_i - p_i) . n_i| (or |x_i - p_i| without a normal / --shift full).
 8. m = mean(s), sigma = population std(s), T = m + c*sigma (c = --sigma).
 9. remove s_i > T.
Passes repeat until --passes is reached or a pass removes nothing; if eps == 0
or fewer than k+1 points are alive, nothing is removed and the loop stops.
"""

import argparse
import json
import sys
import time

import numpy as np
from scipy.spatial import cKDTree

# Relative slack used only to decide whether the kd-tree candidate list is
# provably complete w.r.t. the exact float64 squared distances (see knn_exact).
_REL_SLACK = 1e-9


def read_points(path, origin="data"):
    import laspy

    las = laspy.read(path)
    xyz = np.column_stack(
        [np.asarray(las.x, dtype=np.float64),
         np.asarray(las.y, dtype=np.float64),
         np.asarray(las.z, dtype=np.float64)]
    )
    if origin == "data":
        o = xyz.min(axis=0) if len(xyz) else np.zeros(3)
    elif origin == "header":
        o = np.asarray(las.header.mins, dtype=np.float64)
    else:
        o = np.zeros(3)
    return xyz - o, o


def _exact_sorted(pts, rows, cand, k):
    """For query points `rows` (local indices) and candidate index matrix `cand`
    (len(rows), C) with sentinel value len(pts) for "missing", compute exact
    squared distances, drop self/missing, and sort each row by (d2, index).
    Returns (idx_sorted, d2_sorted) with invalid entries pushed to the end as
    (inf, n)."""
    n = len(pts)
    valid = (cand < n) & (cand != rows[:, None])
    c = np.where(valid, cand, 0)
    diff = pts[c] - pts[rows][:, None, :]
    d2 = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1] + diff[..., 2] * diff[..., 2]
    d2 = np.where(valid, d2, np.inf)
    c = np.where(valid, cand, n)
    # sort by index first, then stable sort by d2 -> order (d2, index)
    o1 = np.argsort(c, axis=1, kind="stable")
    c = np.take_along_axis(c, o1, axis=1)
    d2 = np.take_along_axis(d2, o1, axis=1)
    o2 = np.argsort(d2, axis=1, kind="stable")
    c = np.take_along_axis(c, o2, axis=1)
    d2 = np.take_along_axis(d2, o2, axis=1)
    return c, d2


def knn_exact(pts, k, extra=4, max_query=64):
    """Exact k nearest OTHER points of every point, ordered by (d2, index).

    Returns (nbr (n,k) int64, d2 (n,k) float64, stats dict)."""
    n = len(pts)
    tree = cKDTree(pts)
    nbr = np.empty((n, k), dtype=np.int64)
    d2k = np.empty((n, k), dtype=np.float64)
    stats = {"requery_rows": 0, "ball_rows": 0}

    todo = np.arange(n)
    q = min(k + 1 + extra, n)
    while len(todo):
        _, cand = tree.query(pts[todo], k=q)
        cand = np.asarray(cand, dtype=np.int64).reshape(len(todo), q)
        c, d2 = _exact_sorted(pts, todo, cand, k)
        kth = d2[:, k - 1]
        # The candidate set is complete if every point outside it is provably
        # farther than the k-th distance: true when the query returned all
        # points (q == n), or when the largest exact d2 among the candidates is
        # strictly beyond kth (with slack for kd-tree rounding).
        finite = np.where(np.isfinite(d2), d2, -np.inf)
        dmax = finite.max(axis=1)
        ok = (q >= n) | (dmax > kth * (1.0 + _REL_SLACK))
        rows = todo[ok]
        nbr[rows] = c[ok, :k]
        d2k[rows] = d2[ok, :k]
        todo = todo[~ok]
        if len(todo) == 0:
            break
        stats["requery_rows"] += len(todo)
        if q * 2 <= max_query and q < n:
            q = min(q * 2, n)
            continue
        # Fall back to a ball query with radius = k-th distance (inflated) for
        # the remaining rows: gets every tied candidate exactly.
        bad_kth = kth[~ok]
        for r, t in zip(todo, bad_kth):
            rad = np.sqrt(t) * (1.0 + _REL_SLACK) + 1e-300
            cand_r = np.asarray(tree.query_ball_point(pts[r], rad), dtype=np.int64)
            cr, dr = _exact_sorted(pts, np.array([r]), cand_r[None, :], k)
            nbr[r] = cr[0, :k]
            d2k[r] = dr[0, :k]
        stats["ball_rows"] += len(todo)
        break
    return nbr, d2k, stats


def umbrella(x, nbr, w):
    """D_i = sum_j w_ij (x_j - x_i)."""
    return np.einsum("ij,ijk->ik", w, x[nbr] - x[:, None, :])


def one_pass(p, k, lam, mu, iterations, c, shift_mode):
    """p: (n,3) alive positions. Returns (remove bool (n,), info dict) or
    (None, info) if the pass must stop without removing anything."""
    n = len(p)
    info = {"alive": int(n)}
    if n < k + 1:
        info["stop"] = "fewer than k+1 alive points"
        return None, info
    t0 = time.time()
    nbr, d2, kst = knn_exact(p, k)
    info.update(kst)
    info["t_knn"] = time.time() - t0
    dist = np.sqrt(d2)
    eps = float(dist[:, k - 1].mean())
    info["epsilon"] = eps
    if eps == 0.0:
        info["stop"] = "eps == 0"
        return None, info

    mask = dist <= eps
    empty = ~mask.any(axis=1)
    mask[empty] = True
    info["empty_Ni"] = int(empty.sum())
    cnt = mask.sum(axis=1)
    info["Ni_mean_size"] = float(cnt.mean())

    delta = 1e-9 * eps
    phi = np.where(mask, 1.0 / np.maximum(dist, delta), 0.0)
    w = phi / phi.sum(axis=1, keepdims=True)

    t0 = time.time()
    x = p.copy()
    for _ in range(iterations):
        x = x + lam * umbrella(x, nbr, w)
        x = x + mu * umbrella(x, nbr, w)
    info["t_smooth"] = time.time() - t0

    disp = x - p
    full = np.sqrt((disp * disp).sum(axis=1))
    has_normal = cnt + 1 >= 3
    info["no_normal"] = int((~has_normal).sum())
    if shift_mode == "full":
        s = full
    else:
        t0 = time.time()
        # covariance of {x_i} U {x_j : j in N_i} about its mean, / count
        m_ = mask[..., None]
        xn = x[nbr]
        tot = (cnt + 1).astype(np.float64)
        mean = (x + np.where(m_, xn, 0.0).sum(axis=1)) / tot[:, None]
        ci = x - mean
        cj = np.where(m_, xn - mean[:, None, :], 0.0)
        cov = (ci[:, :, None] * ci[:, None, :]
               + np.einsum("ija,ijb->iab", cj, cj)) / tot[:, None, None]
        vals, vecs = np.linalg.eigh(cov)
        normal = vecs[:, :, 0]
        # Collinear (or coincident) neighbourhoods have no defined normal: same rule as
        # pointsieve (middle eigenvalue <= 1e-9 of the largest).
        has_normal = has_normal & (vals[:, 1] > 1e-9 * vals[:, 2])
        s = np.where(has_normal, np.abs((disp * normal).sum(axis=1)), full)
        info["t_normal"] = time.time() - t0

    info["_s"] = s
    m = float(s.mean())
    sig = float(np.sqrt(((s - m) ** 2).mean()))
    T = m + c * sig
    remove = s > T
    info.update({"m": m, "sigma": sig, "T": T, "removed": int(remove.sum())})
    # sensitivity diagnostic: points whose shift is within 1e-9 (relative) of T
    info["near_T"] = int((np.abs(s - T) <= 1e-9 * max(abs(T), 1e-300)).sum())
    return remove, info


def sieve(p, k=10, lam=0.5, mu=-0.53, iterations=10, c=2.0, passes=3,
          shift_mode="normal", verbose=True):
    n = len(p)
    if passes > 255:
        raise ValueError("passes must be <= 255 for a uint8 mask")
    out = np.zeros(n, dtype=np.uint8)
    alive = np.arange(n)
    infos = []
    for ps in range(1, passes + 1):
        t0 = time.time()
        remove, info = one_pass(p[alive], k, lam, mu, iterations, c, shift_mode)
        info.pop("_s", None)
        info["pass"] = ps
        info["t_pass"] = time.time() - t0
        infos.append(info)
        if verbose:
            if remove is None:
                eps = info.get("epsilon")
                print(f"pass {ps}: alive={info['alive']} "
                      + (f"epsilon={eps:.9g} " if eps is not None else "")
                      + f"removed=0 (stop: {info['stop']})")
            else:
                print(f"pass {ps}: alive={info['alive']} epsilon={info['epsilon']:.9g} "
                      f"m={info['m']:.9g} sigma={info['sigma']:.9g} T={info['T']:.9g} "
                      f"removed={info['removed']}  "
                      f"[empty_Ni={info['empty_Ni']} no_normal={info['no_normal']} "
                      f"near_T={info['near_T']} knn_requery={info['requery_rows']} "
                      f"ball={info['ball_rows']} time={info['t_pass']:.2f}s]")
            sys.stdout.flush()
        if remove is None or not remove.any():
            break
        out[alive[remove]] = ps
        alive = alive[~remove]
    return out, infos


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("input")
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--lambda", dest="lam", type=float, default=0.5)
    ap.add_argument("--mu", type=float, default=-0.53)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--sigma", type=float, default=2.0,
                    help="threshold multiplier c in T = m + c*sigma")
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--shift", choices=["normal", "full"], default="normal")
    ap.add_argument("--origin", choices=["data", "header", "none"], default="data",
                    help="origin subtracted from coordinates: min of the data "
                         "(default), header mins, or none")
    ap.add_argument("--out-mask", required=True)
    ap.add_argument("--stats-json", default=None)
    a = ap.parse_args(argv)
    if a.k < 1:
        ap.error("--k must be >= 1")

    t0 = time.time()
    p, origin = read_points(a.input, a.origin)
    t_read = time.time() - t0
    print(f"read {len(p)} points from {a.input} in {t_read:.2f}s; "
          f"origin=({float(origin[0])!r}, {float(origin[1])!r}, {float(origin[2])!r})")
    t0 = time.time()
    mask, infos = sieve(p, a.k, a.lam, a.mu, a.iterations, a.sigma, a.passes, a.shift)
    t_sieve = time.time() - t0
    np.save(a.out_mask, mask)
    print(f"total removed={int((mask > 0).sum())} of {len(mask)}; "
          f"sieve time {t_sieve:.2f}s; mask -> {a.out_mask}")
    if a.stats_json:
        with open(a.stats_json, "w") as f:
            json.dump({"input": a.input, "params": vars(a), "origin": origin.tolist(),
                       "n": len(p), "passes": infos, "t_read": t_read,
                       "t_sieve": t_sieve}, f, indent=1)


if __name__ == "__main__":
    main()
