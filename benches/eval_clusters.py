#!/usr/bin/env python3
"""Cluster-detection evaluation for issue 29: clusters near surfaces, on clouds the
cluster rule was not tuned on.

    python benches/eval_clusters.py --bin PATH/pointsieve [--base PATH/older-pointsieve]
        [--split tune|report] [--work /tmp/pointsieve-clusters] [--data /work/shared/data]
        [--families gen,object,airborne,terrestrial] [--out FILE.md]

Every cloud gets clusters injected over a grid of cells (each cluster's cell is drawn
round-robin, its parameters uniformly inside the cell, log-uniform for the spread):
  size      10-24 | 25-49 | 50-100 points
  spread    0.3-1 | 1-3 local spacings (the radius of the cluster's ball)
  distance  2-5 | 5-10 | 10-30 local spacings: the measured gap from the cluster's nearest
            point to the nearest point of the cloud (the cell is taken from the measured
            gap, not the drawn one; a draw whose gap falls outside 2-30 is redrawn)
The local spacing is the mean nearest-neighbour distance of the 16 cloud points nearest
the anchor (a random point of the cloud the cluster is placed off, along its PCA normal
tilted by up to 60 degrees, either side). A cluster is uniform in a ball or Gaussian
(sd r/2, cut at r), stretched by 1-2.5 along a random axis. Plus uniform outliers (0.3 %
of the points in the box) and, on generated clouds, ghost layers (a copy of a surface
patch at its own density offset 0.3-1.5 spacings along the normal) and surface-attached
noise (a third of a patch's points moved 3-10 noise sd along the normal).

Families (seeds: --split tune uses 1-3, report 101-103; the real clouds get the same
split by the injection seed):
  gen          a generated scene with randomised scale, noise, terrain, boxes, poles and
               tree crowns (volumetric shells: vegetation that is not noise), ~130k points
  object       generated scanned objects (a bumpy closed surface and a torus), ~60k points
  airborne     autzen_trim.laz + injected noise             (real, 110k)
  terrestrial  lone-star.laz + injected noise               (real, 519k)
  clean        the gen scene without any noise (removed fraction only)

Each binary runs with default flags and `--mode score` (sieve_pass > 0 = removed). SOR is
PCL's definition tuned per cloud with the truth over k in {8..64} x std in {0.5..3}
(benches/eval_quality.py's sor_masks). Reported per cloud: precision, recall, F1 against
all injected noise, the tuned SOR's F1 and the margin; recall per kind; and per family the
cluster recall (points removed / cluster points) in every cell of the grid.
Needs numpy, scipy, laspy, lazrs.
"""
import argparse, os, sys, subprocess, time
import numpy as np
import laspy
from scipy.spatial import cKDTree

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from eval_quality import sor_masks, prf, xyz  # noqa: E402

SIZES = [(10, 24), (25, 49), (50, 100)]
SPREADS = [(0.3, 1.0), (1.0, 3.0)]
DISTS = [(2.0, 5.0), (5.0, 10.0), (10.0, 30.0)]
CELLS = [(a, b, c) for a in range(3) for b in range(2) for c in range(3)]
KIND = {0: "surface", 1: "outliers", 2: "clusters", 3: "ghosts", 4: "surface noise"}
SEEDS = {"tune": [1, 2, 3], "report": [101, 102, 103]}


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def normals_at(X, tree, idx, k=16):
    _, nb = tree.query(X[idx], k=k)
    P = X[nb] - X[nb].mean(1, keepdims=True)
    C = np.einsum("nki,nkj->nij", P, P)
    return np.linalg.eigh(C)[1][:, :, 0]


# ------------------------------------------------------------------ generated clouds

def sample_box(rng, lo, hi, s, dens, top_only=False):
    """Walls and roof of a box, ~dens points per s^2."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    out = []
    faces = [("z", z1)] + ([] if top_only else [("x", x0), ("x", x1), ("y", y0), ("y", y1)])
    for ax, v in faces:
        if ax == "z":
            a = (x1 - x0) * (y1 - y0); n = int(a / s**2)
            P = np.c_[rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), np.full(n, v)]
        elif ax == "x":
            a = (y1 - y0) * (z1 - z0); n = int(dens * a / s**2)
            P = np.c_[np.full(n, v), rng.uniform(y0, y1, n), rng.uniform(z0, z1, n)]
        else:
            a = (x1 - x0) * (z1 - z0); n = int(dens * a / s**2)
            P = np.c_[rng.uniform(x0, x1, n), np.full(n, v), rng.uniform(z0, z1, n)]
        out.append(P)
    return np.vstack(out)


def gen_scene(rng, n_target=130000):
    s = float(np.exp(rng.uniform(np.log(0.05), np.log(1.0))))  # point spacing, m
    sig = rng.uniform(0.05, 0.25) * s  # sensor noise sd
    W = np.sqrt(0.7 * n_target) * s
    amp = rng.uniform(0.0, 0.08) * W
    fr = rng.uniform(0.5, 3.0, (3, 2)) * 2 * np.pi / W
    ph = rng.uniform(0, 2 * np.pi, 3)

    def h(x, y):
        return amp * sum(np.sin(fr[i, 0] * x + ph[i]) * np.cos(fr[i, 1] * y) for i in range(3)) / 3

    ng = int(0.7 * n_target)
    x, y = rng.uniform(0, W, ng), rng.uniform(0, W, ng)
    parts = [np.c_[x, y, h(x, y)]]
    for _ in range(rng.integers(1, 5)):  # buildings
        w = rng.uniform(0.08, 0.2, 2) * W
        c = rng.uniform(0.15, 0.85, 2) * W
        z0 = h(c[0], c[1]); ht = rng.uniform(0.03, 0.1) * W
        lo, hi = np.r_[c - w / 2, z0 - 0.5 * ht], np.r_[c + w / 2, z0 + ht]
        B = sample_box(rng, lo, hi, s, rng.uniform(0.2, 1.0))
        g = parts[0]
        inside = (g[:, 0] > lo[0]) & (g[:, 0] < hi[0]) & (g[:, 1] > lo[1]) & (g[:, 1] < hi[1])
        parts[0] = g[~inside]
        parts.append(B[B[:, 2] >= h(B[:, 0], B[:, 1])])
    for _ in range(rng.integers(2, 8)):  # poles
        c = rng.uniform(0.05, 0.95, 2) * W; r = rng.uniform(1.0, 4.0) * s
        ht = rng.uniform(0.02, 0.08) * W; z0 = h(c[0], c[1])
        n = int(2 * np.pi * r * ht / s**2 * rng.uniform(0.3, 1.0))
        t, z = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, ht, n)
        parts.append(np.c_[c[0] + r * np.cos(t), c[1] + r * np.sin(t), z0 + z])
    for _ in range(rng.integers(3, 15)):  # tree crowns: thick, partly volumetric shells
        c = rng.uniform(0.05, 0.95, 2) * W; R = rng.uniform(5, 25) * s
        z0 = h(c[0], c[1]) + rng.uniform(1.0, 2.5) * R
        n = int(4 * np.pi * R**2 / s**2 * rng.uniform(0.2, 0.8))
        v = unit(rng.normal(size=(n, 3)))
        rad = R * (1 - rng.uniform(0, 0.35, n) ** rng.uniform(1, 2))
        P = np.c_[c[0], c[1], z0] + v * rad[:, None] * np.r_[1, 1, rng.uniform(0.6, 1.2)]
        parts.append(P[P[:, 2] > z0 - 0.3 * R])  # seen from above: mostly the top
    X = np.vstack(parts)
    X = X + rng.normal(0, sig, X.shape)
    return X, s, sig


def gen_object(rng, n_target=60000):
    s = float(np.exp(rng.uniform(np.log(0.001), np.log(0.01))))  # a scanned object, mm
    sig = rng.uniform(0.05, 0.2) * s
    R = np.sqrt(0.6 * n_target / (4 * np.pi)) * s  # area ~ 0.6 n s^2
    n1 = int(0.6 * n_target)
    v = unit(rng.normal(size=(n1, 3)))
    lm = rng.integers(2, 6, 3); a = rng.uniform(0.02, 0.12, 3)
    th, phi = np.arccos(v[:, 2]), np.arctan2(v[:, 1], v[:, 0])
    rr = R * (1 + sum(a[i] * np.sin(lm[i] * th) * np.cos(lm[i] * phi + i) for i in range(3)))
    A = v * rr[:, None]
    n2 = n_target - n1
    Rt, rt = 0.8 * R, rng.uniform(0.15, 0.3) * R
    u, w = rng.uniform(0, 2 * np.pi, (2, n2))
    T = np.c_[(Rt + rt * np.cos(w)) * np.cos(u), (Rt + rt * np.cos(w)) * np.sin(u), rt * np.sin(w)]
    T += np.r_[2.6 * R, 0, 0]
    X = np.vstack([A, T])
    return X + rng.normal(0, sig, X.shape), s, sig


# ------------------------------------------------------------------ injection

def local_spacing(tree, X, nn1, p):
    _, nb = tree.query(p, k=16)
    return float(nn1[nb].mean())


def inject_clusters(rng, X, per_cell=4):
    """Clusters over the grid; returns points, cluster id per point, per-cluster rows."""
    tree = cKDTree(X)
    nn1 = tree.query(X, k=2)[0][:, 1]
    nn1 = np.where(nn1 > 0, nn1, np.median(nn1[nn1 > 0]))
    pts, cid, rows, centres = [], [], [], []
    order = [c for _ in range(per_cell) for c in CELLS]
    for ci, cell in enumerate(order):
        for _attempt in range(200):
            a = int(rng.integers(len(X)))
            s = local_spacing(tree, X, nn1, X[a])
            n = unit(normals_at(X, tree, np.array([a]))[0])
            t = unit(rng.normal(size=3)); t = unit(t - n * (t @ n))
            ang = rng.uniform(0, np.pi / 3)
            d = (np.cos(ang) * n + np.sin(ang) * t) * rng.choice([-1, 1])
            m = int(rng.integers(SIZES[cell[0]][0], SIZES[cell[0]][1] + 1))
            lo, hi = SPREADS[cell[1]]
            r = float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) * s
            gap = rng.uniform(*DISTS[cell[2]]) * s
            c = X[a] + d * (gap + r)
            if rng.random() < 0.5:
                P = unit(rng.normal(size=(m, 3))) * (r * rng.random((m, 1)) ** (1 / 3))
            else:
                P = rng.normal(0, r / 2, (m, 3))
                P *= np.minimum(1, r / np.linalg.norm(P, axis=1))[:, None]
            e = unit(rng.normal(size=3)); st = rng.uniform(1, 2.5)
            P = P + (st - 1) * np.outer(P @ e, e)  # stretched along e, volume kept below
            P = P / st ** (1 / 3) + c
            g = tree.query(P)[0].min() / s
            if not (DISTS[cell[2]][0] <= g < DISTS[cell[2]][1]):
                continue
            if centres and min(np.linalg.norm(np.array(centres)[:, :3] - c, axis=1) - np.array(centres)[:, 3] - r) < 4 * s + gap:
                continue
            centres.append(np.r_[c, r])
            pts.append(P); cid.append(np.full(m, ci))
            rows.append((ci, cell, m, r / s, g, s))
            break
    return np.vstack(pts), np.concatenate(cid), rows


def inject_layers(rng, X, sig, npatch=3):
    """Ghost layers (new points) and surface-attached noise (moved points)."""
    tree = cKDTree(X)
    nn1 = tree.query(X, k=2)[0][:, 1]
    ghosts, moved = [], np.zeros(len(X), bool)
    Y = X.copy()
    for _ in range(npatch):
        a = int(rng.integers(len(X)))
        s = local_spacing(tree, X, nn1, X[a])
        n = normals_at(X, tree, np.array([a]))[0]
        idx = np.array(tree.query_ball_point(X[a], rng.uniform(5, 15) * s))
        keep = idx[rng.random(len(idx)) < rng.uniform(0.5, 1.0)]
        ghosts.append(X[keep] + n * rng.choice([-1, 1]) * rng.uniform(0.3, 1.5) * s)
    for _ in range(npatch):
        a = int(rng.integers(len(X)))
        s = local_spacing(tree, X, nn1, X[a])
        idx = np.array(tree.query_ball_point(X[a], rng.uniform(5, 15) * s))
        idx = idx[(rng.random(len(idx)) < 0.33) & ~moved[idx]]
        nrm = normals_at(X, tree, idx)
        Y[idx] += nrm * (rng.choice([-1, 1], len(idx)) * rng.uniform(3, 10, len(idx)) * sig)[:, None]
        moved[idx] = True
    return Y, moved, (np.vstack(ghosts) if ghosts else np.zeros((0, 3)))


def write_las(path, X, kind, scale):
    h = laspy.LasHeader(point_format=1, version="1.2")
    h.scales = [scale] * 3
    h.offsets = X.min(0)
    o = laspy.LasData(h)
    o.x, o.y, o.z = X[:, 0], X[:, 1], X[:, 2]
    o.classification = np.where(kind > 0, 7, 1).astype(np.uint8)
    o.user_data = kind.astype(np.uint8)
    o.gps_time = np.arange(len(X), dtype=float)
    o.write(path)


def build_cloud(family, seed, data, work):
    """Writes the cloud; returns (path, truth kind per point, cluster id per point, rows)."""
    path = os.path.join(work, f"{family}-{seed}.las")
    meta = path + ".npz"
    if os.path.exists(path) and os.path.exists(meta):
        z = np.load(meta, allow_pickle=True)
        return path, z["kind"], z["cid"], list(z["rows"])
    rng = np.random.default_rng(seed * 7919 + {"gen": 1, "object": 2, "airborne": 3, "terrestrial": 4, "clean": 1}[family])
    sig = None
    if family in ("gen", "clean"):
        X, s, sig = gen_scene(rng)
    elif family == "object":
        X, s, sig = gen_object(rng)
    else:
        f = {"airborne": "autzen_trim.laz", "terrestrial": "lone-star.laz"}[family]
        X = xyz(laspy.read(os.path.join(data, f)))
        s = None
    kind = np.zeros(len(X), np.uint8)
    cid = np.full(len(X), -1)
    rows = []
    if family != "clean":
        if sig is not None:
            X, moved, G = inject_layers(rng, X, sig)
            kind[moved] = 4
            X = np.vstack([X, G]); kind = np.r_[kind, np.full(len(G), 3, np.uint8)]
            cid = np.r_[cid, np.full(len(G), -1)]
        C, ci, rows = inject_clusters(rng, X[kind != 4] if sig is not None else X)
        lo, hi = X.min(0), X.max(0)
        no = int(0.003 * len(X))
        O = lo + rng.random((no, 3)) * (hi - lo)
        X = np.vstack([X, C, O])
        kind = np.r_[kind, np.full(len(C), 2, np.uint8), np.ones(no, np.uint8)]
        cid = np.r_[cid, ci, np.full(no, -1)]
    p = rng.permutation(len(X))
    X, kind, cid = X[p], kind[p], cid[p]
    scale = 0.00025 if family in ("airborne", "terrestrial") else max(1e-6, 10 ** np.floor(np.log10((s or 1) / 200)))
    if family == "airborne":
        scale = 0.01
    write_las(path, X, kind, scale)
    np.savez(meta, kind=kind, cid=cid, rows=np.array(rows, dtype=object))
    return path, kind, cid, rows


# ------------------------------------------------------------------ evaluation

def run_ps(binp, path, work):
    out = os.path.join(work, "score-out.las")
    t0 = time.time()
    p = subprocess.run([binp, "denoise", path, "-o", out, "--mode", "score", "-q"],
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    dt = time.time() - t0
    if p.returncode:
        sys.exit(f"{binp} failed on {path}: {p.stderr[-1500:]}")
    rm = np.asarray(laspy.read(out).sieve_pass) > 0
    os.remove(out)
    return rm, dt


def tuned_sor(X, t):
    best = None
    for k, s, m in sor_masks(X - X.min(0)):
        f = prf(m, t)[2]
        if best is None or f > best[0]:
            best = (f, k, s, m)
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", required=True)
    ap.add_argument("--base", help="a second binary (the baseline), run on the same clouds")
    ap.add_argument("--split", default="tune", choices=list(SEEDS))
    ap.add_argument("--work", default="/tmp/pointsieve-clusters")
    ap.add_argument("--data", default="/work/shared/data")
    ap.add_argument("--families", default="gen,object,airborne,terrestrial,clean")
    ap.add_argument("--no-sor", action="store_true")
    ap.add_argument("--out")
    a = ap.parse_args()
    os.makedirs(a.work, exist_ok=True)
    bins = [("new", a.bin)] + ([("base", a.base)] if a.base else [])
    fams = a.families.split(",")
    md = [f"split `{a.split}` (seeds {SEEDS[a.split]}); new = `{a.bin}`" + (f", base = `{a.base}`" if a.base else ""), "",
          "| cloud | points | binary | removed | precision | recall | F1 | tuned SOR F1 | margin | recall: outliers / clusters / ghosts / surface noise | s |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    grid = {}  # (family, binary) -> cell -> [removed, total, clusters found (>= half), clusters]
    for fam in fams:
        for seed in SEEDS[a.split]:
            path, kind, cid, rows = build_cloud(fam, seed, a.data, a.work)
            t = kind > 0
            X = xyz(laspy.read(path))
            sor = None if (a.no_sor or fam == "clean") else tuned_sor(X, t)
            for tag, b in bins:
                rm, dt = run_ps(b, path, a.work)
                name = f"{fam}-{seed}"
                if fam == "clean":
                    md.append(f"| {name} | {len(X)} | {tag} | {100 * rm.mean():.2f} % | | | | | | clean: goal <= 1 % | {dt:.1f} |")
                    continue
                p, r, f = prf(rm, t)
                rk = " / ".join(f"{rm[kind == k].mean():.2f}" if (kind == k).any() else "-" for k in (1, 2, 3, 4))
                sf = f"{sor[0]:.3f} (k{sor[1]} std{sor[2]})" if sor else ""
                mg = f"{f - sor[0]:+.3f}" if sor else ""
                md.append(f"| {name} | {len(X)} | {tag} | {100 * rm.mean():.2f} % | {p:.3f} | {r:.3f} | {f:.3f} | {sf} | {mg} | {rk} | {dt:.1f} |")
                g = grid.setdefault((fam, tag), {})
                for (ci, cell, m, spread, gap, s) in rows:
                    sel = cid == ci
                    frac = rm[sel].mean()
                    e = g.setdefault(tuple(cell), [0, 0, 0, 0])
                    e[0] += int(rm[sel].sum()); e[1] += int(sel.sum()); e[2] += int(frac >= 0.5); e[3] += 1
                print(f"{name} {tag}: F1 {f:.3f} clusters {rm[kind == 2].mean():.2f} ({dt:.1f} s)", file=sys.stderr)
    md += ["", "Cluster recall per cell (cluster points removed / cluster points; in brackets clusters "
           "with at least half their points removed / clusters), size x spread (local spacings) "
           "by distance to the nearest surface (local spacings):"]
    for (fam, tag), g in grid.items():
        md += ["", f"**{fam}, {tag}**", "", "| size | spread | " + " | ".join(f"gap {lo:g}-{hi:g}" for lo, hi in DISTS) + " |",
               "|---|---|---|---|---|"]
        for si, (a0, a1) in enumerate(SIZES):
            for pi, (b0, b1) in enumerate(SPREADS):
                cs = []
                for di in range(3):
                    e = g.get((si, pi, di))
                    cs.append("–" if not e else f"{e[0] / e[1]:.2f} ({e[2]}/{e[3]})")
                md.append(f"| {a0}-{a1} | {b0:g}-{b1:g} | " + " | ".join(cs) + " |")
    text = "\n".join(md) + "\n"
    print(text)
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(text)


if __name__ == "__main__":
    main()
