#!/usr/bin/env python3
"""Detection-quality evaluation for issue 14 (pointsieve vs tuned SOR).

    python benches/eval_quality.py --bin PATH/pointsieve [--args "--k 10 ..."]
        [--work /tmp/pointsieve-eval] [--data /work/shared/data] [--no-sor] [--out FILE.md]

Builds the evaluation set deterministically in --work:
  scene      synth scene 200k seed 1 (truth class 7; kind = user_data: 1 outliers, 2 clusters
             (5-20 pts), 3 ghosts, 4 surface noise)
  lonestar+  lone-star.laz + 1 % uniform outliers in its bounding box + 30 clusters of 10-50
             points (uniform in a ball of radius 0.1-0.3 m, centre >= 1 m + radius from any scan
             point), numpy seed 14; injected points class 7, user_data 1/2
  sphere     synth sphere 20k seed 1 (scanned object with injected noise)
  cylinder   synth cylinder 10k seed 1
  norway     norway_class7.laz (truth class 7)        ign   ign_lidarhd_697k.laz (truth class 65)
  unlabelled autzen_trim.laz, lone-star.laz (removed fraction; compared with SOR k16 std 2)
  clean      synth cylinder / plane seed 3, surface points only (user_data 0), first 10,000
pointsieve runs with `--mode score` (sieve_pass > 0 = removed) plus --args. SOR is PCL's
definition (mean distance to k NN, remove > mean + std * stddev, one pass) in numpy/scipy,
tuned per cloud over k in {8,12,16,24,32,48,64} x std in {0.5,...,3} for best F1.
Needs numpy, scipy, laspy, lazrs. About 3-5 min on 2 cores.
"""
import argparse, json, os, shlex, subprocess, sys, time
import numpy as np
import laspy
from scipy.spatial import cKDTree

KN = {0: "surface", 1: "outliers", 2: "clusters", 3: "ghosts", 4: "surface noise"}
KS = [8, 12, 16, 24, 32, 48, 64]
SS = [0.5, 1, 1.5, 2, 2.5, 3]


def xyz(l):
    return np.c_[np.asarray(l.x), np.asarray(l.y), np.asarray(l.z)]


def write_like(src, X, cls, ud, path):
    h = laspy.LasHeader(point_format=src.header.point_format.id, version=src.header.version)
    h.scales = src.header.scales
    h.offsets = src.header.offsets
    o = laspy.LasData(h)
    o.x, o.y, o.z = X[:, 0], X[:, 1], X[:, 2]
    o.classification = cls.astype(np.uint8)
    o.user_data = ud.astype(np.uint8)
    if "gps_time" in o.point_format.dimension_names:
        o.gps_time = np.arange(len(X), dtype=float)
    o.write(path)


def inject(src_path, out, seed=14, frac_out=0.01, nclust=30, gap=1.0, rmin=0.1, rmax=0.3):
    l = laspy.read(src_path)
    X = xyz(l)
    n = len(X)
    rng = np.random.default_rng(seed)
    lo, hi = X.min(0), X.max(0)
    t = cKDTree(X)
    no = int(round(frac_out * n))
    O = lo + rng.random((no, 3)) * (hi - lo)
    C = []
    while len(C) < nclust:
        c = lo + rng.random(3) * (hi - lo)
        r = rng.uniform(rmin, rmax)
        if t.query(c)[0] < gap + r:
            continue
        m = rng.integers(10, 51)
        v = rng.normal(size=(m, 3))
        v /= np.linalg.norm(v, axis=1)[:, None]
        C.append(c + v * r * rng.random((m, 1)) ** (1 / 3))
    C = np.vstack(C)
    XA = np.vstack([X, O, C])
    cls = np.r_[np.asarray(l.classification), np.full(no, 7), np.full(len(C), 7)]
    ud = np.r_[np.zeros(n), np.ones(no), np.full(len(C), 2)]
    write_like(l, XA, cls, ud, out)


def sh(cmd):
    p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if p.returncode:
        sys.exit(f"failed ({p.returncode}): {' '.join(cmd)}\n{p.stderr[-2000:]}")
    return p


def build(binp, work, data):
    os.makedirs(work, exist_ok=True)
    P = lambda f: os.path.join(work, f)
    for kind, n, name in [("scene", 200000, "scene"), ("sphere", 20000, "sphere"), ("cylinder", 10000, "cylinder")]:
        if not os.path.exists(P(name + ".las")):
            sh([binp, "synth", kind, "-o", P(name + ".las"), "--points", str(n), "--seed", "1"])
    if not os.path.exists(P("lonestar_inj.las")):
        inject(os.path.join(data, "lone-star.laz"), P("lonestar_inj.las"))
    for kind, ratio in (("cylinder", 0.95), ("plane", 0.975)):
        f = P(f"clean_{kind}.las")
        if not os.path.exists(f):
            tmp = P(f"tmp_{kind}.las")
            sh([binp, "synth", kind, "-o", tmp, "--points", str(int(np.ceil(10000 / ratio)) + 5), "--seed", "3"])
            l = laspy.read(tmp)
            X = xyz(l)[np.asarray(l.user_data) == 0][:10000]
            write_like(l, X, np.ones(len(X)), np.zeros(len(X)), f)
    D = lambda f: os.path.join(data, f)
    # name -> (path, truth class or None, has kinds, role)
    return {
        "scene": (P("scene.las"), 7, True, "labelled"),
        "lonestar+inj": (P("lonestar_inj.las"), 7, True, "labelled"),
        "sphere": (P("sphere.las"), 7, True, "labelled"),
        "cylinder": (P("cylinder.las"), 7, True, "labelled"),
        "norway": (D("norway_class7.laz"), 7, False, "labelled"),
        "ign": (D("ign_lidarhd_697k.laz"), 65, False, "labelled"),
        "autzen": (D("autzen_trim.laz"), None, False, "unlabelled"),
        "lone-star": (D("lone-star.laz"), None, False, "unlabelled"),
        "clean cylinder": (P("clean_cylinder.las"), None, False, "clean"),
        "clean plane": (P("clean_plane.las"), None, False, "clean"),
    }


def prf(rm, t):
    tp = int((rm & t).sum()); fp = int((rm & ~t).sum()); fn = int((~rm & t).sum())
    p = tp / (tp + fp) if tp + fp else 0.0
    r = tp / (tp + fn) if tp + fn else 0.0
    return p, r, (2 * p * r / (p + r) if p + r else 0.0)


def run_ps(binp, path, args, work, tag):
    out = os.path.join(work, f"ps_{tag}.las")
    cmd = [binp, "denoise", path, "-o", out, "--mode", "score", "-q"] + args
    t0 = time.time()
    sh(cmd)
    dt = time.time() - t0
    l = laspy.read(out)
    rm = np.asarray(l.sieve_pass) > 0
    os.remove(out)
    return rm, dt


def sor_masks(X):
    d, _ = cKDTree(X).query(X, k=max(KS) + 1, workers=-1)
    d = d[:, 1:]
    cs = np.cumsum(d, axis=1)
    for k in KS:
        md = cs[:, k - 1] / k
        m, sd = md.mean(), md.std(ddof=1)
        for s in SS:
            yield k, s, md > m + s * sd


def cells(rm, t, kind):
    p, r, f = prf(rm, t)
    ks = ""
    if kind is not None:
        ks = " ".join(f"{KN[k]} {rm[kind == k].mean():.2f}" for k in (1, 2, 3, 4) if (kind == k).any())
        ks += f"; surface FP {int((rm & (kind == 0)).sum())}"
    return p, r, f, ks


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", required=True)
    ap.add_argument("--args", default="", help="extra denoise flags, one string")
    ap.add_argument("--work", default="/tmp/pointsieve-eval")
    ap.add_argument("--data", default="/work/shared/data")
    ap.add_argument("--no-sor", action="store_true")
    ap.add_argument("--out")
    a = ap.parse_args()
    args = shlex.split(a.args)
    clouds = build(a.bin, a.work, a.data)
    md = [f"pointsieve `{a.bin}` flags `{a.args or '(defaults)'}`; SOR = PCL definition, one pass.\n",
          "| cloud | method | removed | precision | recall | F1 | recall per kind; surface FP |",
          "|---|---|---|---|---|---|---|"]
    unl = []
    goals = []
    for name, (path, tc, haskind, role) in clouds.items():
        l = laspy.read(path)
        X = xyz(l); X -= X.min(0)
        rm, dt = run_ps(a.bin, path, args, a.work, name.replace(" ", "_").replace("+", "_"))
        if role == "labelled":
            t = np.asarray(l.classification) == tc
            kind = np.asarray(l.user_data) if haskind else None
            p, r, f, ks = cells(rm, t, kind)
            md.append(f"| {name} | pointsieve | {100 * rm.mean():.2f} % | {p:.3f} | {r:.3f} | {f:.3f} | {ks} |")
            if not a.no_sor:
                best = None
                for k, s, m in sor_masks(X):
                    ff = prf(m, t)[2]
                    if best is None or ff > best[0]:
                        best = (ff, k, s, m)
                p2, r2, f2, ks2 = cells(best[3], t, kind)
                md.append(f"| {name} | SOR tuned k{best[1]} std{best[2]} | {100 * best[3].mean():.2f} % | {p2:.3f} | {r2:.3f} | {f2:.3f} | {ks2} |")
                goals.append((name, f, f2))
            if kind is not None and (kind == 2).any():
                md.append(f"| {name} | pointsieve: cluster points found | | | {rm[kind == 2].mean():.3f} | | goal recall >= 0.8 |")
            print(f"{name}: done ({dt:.1f} s)", file=sys.stderr)
        else:
            sor16 = None
            if not a.no_sor:
                d, _ = cKDTree(X).query(X, k=17, workers=-1)
                md16 = d[:, 1:].mean(1)
                sor16 = (md16 > md16.mean() + 2 * md16.std(ddof=1)).mean()
            unl.append((name, role, rm.mean(), sor16))
    md += ["", "| cloud | role | pointsieve removed | SOR k16 std2 removed | goal |", "|---|---|---|---|---|"]
    for name, role, fr, s16 in unl:
        goal = "< 1 %" if role == "clean" else "≤ SOR k16 std2"
        ok = fr < 0.01 if role == "clean" else (s16 is not None and fr <= s16)
        md.append(f"| {name} | {role} | {100 * fr:.2f} % | {'' if s16 is None else f'{100 * s16:.2f} %'} | {goal}: {'met' if ok else 'missed'} |")
    if goals:
        md += ["", "| cloud | F1 pointsieve | F1 tuned SOR | margin (goal ≥ +0.05) |", "|---|---|---|---|"]
        for name, f, f2 in goals:
            md.append(f"| {name} | {f:.3f} | {f2:.3f} | {f - f2:+.3f} {'met' if f - f2 >= 0.05 else 'missed'} |")
    text = "\n".join(md) + "\n"
    print(text)
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(text)


if __name__ == "__main__":
    main()
