#!/usr/bin/env python3
"""Self-checks for sieve_ref.py: exact k-NN (incl. ties/duplicates) against brute
force, and outlier removal on a generated noisy plane written to / read from LAS.

Run:  python test_sieve_ref.py      (exits nonzero on failure)
"""
import os
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import sieve_ref  # noqa: E402


def brute_knn(p, k):
    n = len(p)
    nbr = np.empty((n, k), dtype=np.int64)
    for i in range(n):
        d = p - p[i]
        d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
        d2[i] = np.inf
        order = np.lexsort((np.arange(n), d2))
        nbr[i] = order[:k]
    return nbr


def test_knn_ties():
    rng = np.random.default_rng(1)
    # integer grid: massive distance ties; plus exact duplicates
    g = np.stack(np.meshgrid(np.arange(8), np.arange(8), np.arange(3)), -1).reshape(-1, 3)
    g = g.astype(np.float64)
    dup = g[rng.choice(len(g), 40)]
    many = np.repeat(g[:1], 30, axis=0)  # 30 copies of one point: > k+extra
    p = np.concatenate([g, dup, many, rng.random((50, 3)) * 7])
    p = p[rng.permutation(len(p))]
    for k in (1, 6, 10, 26):
        nbr, _, st = sieve_ref.knn_exact(p, k)
        ref = brute_knn(p, k)
        assert np.array_equal(nbr, ref), f"knn mismatch k={k}"
        print(f"knn ties ok k={k} (requery rows {st['requery_rows']}, ball rows {st['ball_rows']})")


def loop_shifts(p, k, lam, mu, iters, shift_mode):
    """Straightforward per-point loops, written independently of the vectorised code."""
    n = len(p)
    nb = brute_knn(p, k)
    dist = [[float(np.sqrt(((p[i] - p[j]) ** 2).sum())) for j in nb[i]] for i in range(n)]
    eps = sum(d[-1] for d in dist) / n
    N, W = [], []
    for i in range(n):
        sel = [jj for jj in range(k) if dist[i][jj] <= eps] or list(range(k))
        phi = [1.0 / max(dist[i][jj], 1e-9 * eps) for jj in sel]
        tot = sum(phi)
        N.append([nb[i][jj] for jj in sel])
        W.append([f / tot for f in phi])
    x = p.copy()
    for _ in range(iters):
        for coef in (lam, mu):
            D = np.zeros_like(x)
            for i in range(n):
                for j, w in zip(N[i], W[i]):
                    D[i] += w * (x[j] - x[i])
            x = x + coef * D
    s = np.empty(n)
    for i in range(n):
        d = x[i] - p[i]
        if shift_mode == "full" or len(N[i]) + 1 < 3:
            s[i] = np.linalg.norm(d)
            continue
        Q = np.array([x[i]] + [x[j] for j in N[i]])
        C = np.cov(Q.T, bias=True)
        val, vec = np.linalg.eigh(C)
        s[i] = abs(d @ vec[:, 0])
    return eps, s


def test_vectorised_vs_loops():
    rng = np.random.default_rng(7)
    p = np.column_stack([rng.random((300, 2)) * 10, 0.05 * rng.standard_normal(300)])
    p[::37, 2] += 2.0
    p = np.concatenate([p, p[:5]])  # duplicates
    for mode in ("normal", "full"):
        eps, s_ref = loop_shifts(p, 10, 0.5, -0.53, 10, mode)
        _, info = sieve_ref.one_pass(p, 10, 0.5, -0.53, 10, 2.0, mode)
        assert abs(info["epsilon"] - eps) <= 1e-12 * eps
        err = np.abs(info["_s"] - s_ref).max()
        assert err < 1e-10, err
        print(f"vectorised == loops ({mode}): max |ds| = {err:.2e}")


def write_las(path, xyz, scale=0.001):
    import laspy
    h = laspy.LasHeader(point_format=3, version="1.2")
    h.scales = np.array([scale] * 3)
    h.offsets = np.floor(xyz.min(axis=0))
    las = laspy.LasData(h)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.write(path)


def test_plane_outliers():
    rng = np.random.default_rng(42)
    n = 4000
    xy = rng.random((n, 2)) * 50.0
    z = 0.02 * rng.standard_normal(n)
    pts = np.column_stack([xy, z])
    # far outliers above/below the plane, at random xy inside the plane area
    n_out = 8
    out_xy = 5 + rng.random((n_out, 2)) * 40.0
    out_z = np.array([3.0, -2.5, 4.0, 2.0, -3.0, 5.0, 2.5, -4.0])
    outl = np.column_stack([out_xy, out_z])
    allp = np.concatenate([pts, outl])
    perm = rng.permutation(len(allp))
    allp = allp[perm] + np.array([500000.0, 6000000.0, 100.0])  # realistic offset
    is_out = perm >= n
    with tempfile.TemporaryDirectory() as td:
        las = os.path.join(td, "plane.laz")
        write_las(las, allp)
        mask_path = os.path.join(td, "mask.npy")
        r = subprocess.run([sys.executable, os.path.join(HERE, "sieve_ref.py"), las,
                            "--out-mask", mask_path], capture_output=True, text=True)
        print(r.stdout, r.stderr)
        assert r.returncode == 0
        mask = np.load(mask_path)
    assert mask.dtype == np.uint8 and len(mask) == len(allp)
    removed = mask > 0
    assert removed[is_out].all(), f"outliers kept: {np.flatnonzero(is_out & ~removed)}"
    print(f"plane: all {n_out} outliers removed (passes {sorted(set(mask[is_out]))}); "
          f"inliers removed {int(removed[~is_out].sum())} of {n}")
    # --shift full must also catch them
    p = allp - allp.min(axis=0)
    m2, _ = sieve_ref.sieve(p, shift_mode="full", verbose=False)
    assert (m2[is_out] > 0).all()
    print("plane --shift full: outliers removed")


def test_small_stop():
    p = np.random.default_rng(0).random((10, 3))
    m, infos = sieve_ref.sieve(p, k=10, verbose=False)
    assert not m.any() and "stop" in infos[0]
    p = np.zeros((20, 3))
    m, infos = sieve_ref.sieve(p, k=10, verbose=False)
    assert not m.any() and infos[0]["stop"] == "eps == 0"
    print("stop conditions ok")


if __name__ == "__main__":
    test_knn_ties()
    test_small_stop()
    test_vectorised_vs_loops()
    test_plane_outliers()
    print("ALL OK")
