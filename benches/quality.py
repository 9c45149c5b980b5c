#!/usr/bin/env python3
"""Quality benchmark of pointsieve: regenerates every number from scratch.

    .venv/bin/python benches/quality.py [--bin target/release/pointsieve]
        [--work /tmp/pointsieve-quality] [--data /work/shared/data] [--out FILE.md]

1. The paper's Table 1: least-squares cylinder fits to a generated noisy cylinder
   (raw / lambda-mu smoothed / denoised, N = 10, 35, 100; and SOR).
2. Removed fraction, precision, recall, F1 (overall and per truth kind) of the shift,
   SOR and radius methods on generated plane, cylinder, sphere, scene (200k, seed 1) and
   scene at 1M; a --sigma x --passes sweep of the shift method on the scene.
3. Real files: removed fraction, and precision/recall/F1 where points are labelled
   (IGN class 65, norway class 7), with a small parameter sweep and a threshold-free
   ranking analysis of the labelled points (shift scores from the reference
   implementation in benches/reference/sieve_ref.py).

Prints markdown on stdout (and to --out if given). Needs numpy, scipy, laspy, lazrs.
Every output file pointsieve writes is re-read with laspy and checked: header count ==
records == the report's count, kept records byte-identical to input records, and the
report's truth counts == counts recomputed from the kept records.

Cost: about 10 min of CPU on 2 cores (1M-point scene, 697k IGN tile with a 9-setting sweep
and a reference-implementation pass); wall time grows if the machine is shared.
"""

import argparse
import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from collections import Counter

import numpy as np
import laspy
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(HERE, "reference"))

KINDS = {0: "surface", 1: "outliers", 2: "clusters", 3: "ghosts", 4: "surface noise"}

COMMANDS = []   # every pointsieve command line, in order
PROBLEMS = []   # anything that looks like a pointsieve bug


def problem(msg):
    PROBLEMS.append(msg)
    print("PROBLEM: " + msg, file=sys.stderr)


# ---------------------------------------------------------------- running pointsieve

class Runner:
    def __init__(self, binary, work):
        self.bin = binary
        self.work = work

    def path(self, name):
        return os.path.join(self.work, name)

    def run(self, args):
        cmd = [self.bin] + [str(a) for a in args]
        shown = " ".join(shlex.quote(os.path.basename(c) if i == 0 else c.replace(self.work + "/", ""))
                         for i, c in enumerate(cmd))
        COMMANDS.append(shown)
        print("$ " + shown, file=sys.stderr)
        t0 = time.time()
        p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        dt = time.time() - t0
        if p.returncode != 0:
            problem(f"exit {p.returncode}: {shown}: {p.stderr.strip()[-500:]}")
        return p, dt

    def synth(self, kind, name, points, seed=1):
        out = self.path(name)
        if not os.path.exists(out):
            self.run(["synth", kind, "-o", out, "--points", points, "--seed", seed])
        return out

    def denoise(self, inp, tag, flags, mode="remove", truth=None):
        """Runs a denoise; returns dict(report, seconds, out, stderr)."""
        out = self.path(tag + ".las")
        rep = self.path(tag + ".json")
        for f in (out, rep):
            if os.path.exists(f):
                os.remove(f)
        args = ["denoise", inp, "-o", out] + list(flags)
        if mode != "remove":
            args += ["--mode", mode]
        if truth is not None:
            args += ["--truth-class", truth]
        args += ["--report", rep]
        p, dt = self.run(args)
        r = None
        if p.returncode == 0:
            try:
                with open(rep) as fh:
                    r = json.load(fh)
            except Exception as e:  # noqa: BLE001
                problem(f"{tag}: report unreadable: {e}")
        return {"report": r, "seconds": dt, "out": out, "stderr": p.stderr, "ok": p.returncode == 0}


# ---------------------------------------------------------------- checking outputs

def read_las(path):
    try:
        return laspy.read(path)
    except Exception as e:  # noqa: BLE001
        problem(f"laspy cannot read {path}: {e}")
        return None


def check_output(tag, res, inp_las, expect_all=False):
    """Reads the output; checks counts. Returns the laspy object or None."""
    if not res["ok"]:
        return None
    out = read_las(res["out"])
    if out is None:
        return None
    n = len(out.points)
    if out.header.point_count != n:
        problem(f"{tag}: header count {out.header.point_count} != {n} records")
    rep = res["report"]
    if rep is not None:
        outs = rep.get("outputs") or []
        if outs and outs[0][1] != n:
            problem(f"{tag}: report says {outs[0][1]} points written, file has {n}")
        if not expect_all and rep.get("removed") is not None and len(inp_las.points) - rep["removed"] != n:
            problem(f"{tag}: input {len(inp_las.points)} - removed {rep['removed']} != {n} written")
    if expect_all and n != len(inp_las.points):
        problem(f"{tag}: mode should keep every point, wrote {n} of {len(inp_las.points)}")
    # bounds in header must contain the records
    if n:
        mins = np.array([out.x.min(), out.y.min(), out.z.min()])
        maxs = np.array([out.x.max(), out.y.max(), out.z.max()])
        sc = np.asarray(out.header.scales)
        if np.any(np.abs(mins - np.asarray(out.header.mins)) > sc) or np.any(np.abs(maxs - np.asarray(out.header.maxs)) > sc):
            problem(f"{tag}: header bounds {out.header.mins}..{out.header.maxs} != data {mins}..{maxs}")
    return out


def removed_mask_by_gps(inp, out):
    """Synthetic clouds: gps_time is the generation index, unique per record."""
    gin = np.asarray(inp.gps_time)
    gout = np.asarray(out.gps_time)
    return ~np.isin(gin, gout)


def removed_mask_by_bytes(inp, out, tag):
    """Real files: a record is kept if an identical record is in the output (multiset)."""
    a = inp.points.array
    b = out.points.array
    if a.dtype.itemsize != b.dtype.itemsize:
        problem(f"{tag}: record size changed {a.dtype.itemsize} -> {b.dtype.itemsize}")
        return None
    ra = a.view(np.dtype((np.void, a.dtype.itemsize))).ravel()
    rb = b.view(np.dtype((np.void, b.dtype.itemsize))).ravel()
    cb = Counter(x.tobytes() for x in rb)
    removed = np.ones(len(ra), dtype=bool)
    for i, x in enumerate(ra):
        key = x.tobytes()
        c = cb.get(key, 0)
        if c:
            cb[key] = c - 1
            removed[i] = False
    left = sum(cb.values())
    if left:
        problem(f"{tag}: {left} output records are not byte-identical to any input record")
    return removed


def prf(tp, fp, fn):
    p = tp / (tp + fp) if tp + fp else float("nan")
    r = tp / (tp + fn) if tp + fn else float("nan")
    f = 2 * p * r / (p + r) if (tp + fp) and (tp + fn) and (p + r) > 0 else 0.0
    return p, r, f


def check_truth(tag, rep, removed, truth):
    """Compares the report's truth counts with ours."""
    tp = int((removed & truth).sum())
    fp = int((removed & ~truth).sum())
    fn = int((~removed & truth).sum())
    if rep is not None and "truth" in rep:
        o = rep["truth"]["overall"]
        if (o["true_positives"], o["false_positives"], o["false_negatives"]) != (tp, fp, fn):
            problem(f"{tag}: report truth tp/fp/fn {o['true_positives']}/{o['false_positives']}/"
                    f"{o['false_negatives']} != recomputed {tp}/{fp}/{fn}")
    return tp, fp, fn


# ---------------------------------------------------------------- cylinder fitting

def fit_cylinder(xyz):
    """Least squares: minimise sum (dist-to-axis - r)^2. Start from PCA."""
    c0 = xyz.mean(axis=0)
    w, v = np.linalg.eigh(np.cov((xyz - c0).T))
    e3 = v[:, 2]
    if e3[2] < 0:
        e3 = -e3
    e1, e2 = v[:, 0], v[:, 1]

    def geom(q):
        a, b, u, s, r = q
        d = e3 + a * e1 + b * e2
        d = d / np.linalg.norm(d)
        c = c0 + u * e1 + s * e2
        return d, c, r

    def resid(q):
        d, c, r = geom(q)
        rel = xyz - c
        return np.linalg.norm(np.cross(rel, d), axis=1) - r

    rel = xyz - c0
    r0 = np.linalg.norm(np.cross(rel, e3), axis=1).mean()
    sol = least_squares(resid, np.array([0.0, 0.0, 0.0, 0.0, r0]), x_scale="jac",
                        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=2000)
    d, c, r = geom(sol.x)
    if d[2] < 0:
        d = -d
    return d, c, abs(r), np.abs(resid(sol.x))


def cyl_metrics(xyz):
    d, c, r, res = fit_cylinder(xyz)
    angle = np.degrees(np.arccos(min(1.0, abs(d[2]))))
    t = (2.0 - c[2]) / d[2]
    p = c + t * d
    off = float(np.hypot(p[0], p[1]))
    true_d = np.abs(np.hypot(xyz[:, 0], xyz[:, 1]) - 1.0)
    return {"n": len(xyz), "angle": angle, "offset": off, "r": r, "rerr": abs(r - 1.0),
            "mad_fit": float(res.mean()), "mad_true": float(true_d.mean())}


def xyz_of(las):
    return np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])


# ---------------------------------------------------------------- sections

def fmt(x, nd=4):
    if x is None:
        return "—"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, float) and np.isnan(x):
        return "—"
    return f"{x:.{nd}f}"


def section_table1(R, md):
    md.append("## 1. The paper's Table 1: least-squares cylinder fits\n")
    inp = R.synth("cylinder", "cyl10k.las", 10000)
    raw = read_las(inp)
    if raw is None:
        return
    kind = np.asarray(raw.user_data)
    rows = []
    rows.append(("raw (all points)", "—", cyl_metrics(xyz_of(raw))))
    rows.append(("raw, true surface points only (ideal)", "—", cyl_metrics(xyz_of(raw)[kind == 0])))
    shrink = []
    rin = np.hypot(np.asarray(raw.x), np.asarray(raw.y))
    for N in (10, 35, 100):
        s = R.denoise(inp, f"cyl10k_smooth_N{N}", ["--iterations", N], mode="smooth")
        so = check_output(f"smooth N={N}", s, raw, expect_all=True)
        if so is not None:
            # records must be the same records, in order
            if not np.array_equal(np.asarray(so.gps_time), np.asarray(raw.gps_time)):
                problem(f"smooth N={N}: records reordered or changed (gps_time differs)")
            xs = xyz_of(so)
            surf = kind == 0
            rows.append((f"λ/μ smoothed (all points)", N, cyl_metrics(xs)))
            rows.append((f"λ/μ smoothed, true surface points only", N, cyl_metrics(xs[surf])))
            rs = np.hypot(xs[:, 0], xs[:, 1])
            shrink.append(("λ/μ", N, rin[surf].mean(), rs[surf].mean(), np.median(rs[surf]),
                           np.ptp(xyz_of(raw)[surf, 2]), np.ptp(xs[surf, 2]),
                           np.abs(rs[surf] - rin[surf]).mean()))
        g = R.denoise(inp, f"cyl10k_lapsmooth_N{N}", ["--iterations", N, "--smoother", "laplacian"], mode="smooth")
        go = check_output(f"laplacian smooth N={N}", g, raw, expect_all=True)
        if go is not None:
            xs = xyz_of(go)
            surf = kind == 0
            rows.append((f"Laplacian (μ = 0) smoothed (all points)", N, cyl_metrics(xs)))
            rows.append((f"Laplacian smoothed, true surface points only", N, cyl_metrics(xs[surf])))
            rs = np.hypot(xs[:, 0], xs[:, 1])
            shrink.append(("Laplacian", N, rin[surf].mean(), rs[surf].mean(), np.median(rs[surf]),
                           np.ptp(xyz_of(raw)[surf, 2]), np.ptp(xs[surf, 2]),
                           np.abs(rs[surf] - rin[surf]).mean()))
        d = R.denoise(inp, f"cyl10k_shift_N{N}", ["--iterations", N], truth=7)
        do = check_output(f"shift N={N}", d, raw)
        if do is not None:
            rm = removed_mask_by_gps(raw, do)
            check_truth(f"cyl10k shift N={N}", d["report"], rm, kind != 0)
            rows.append((f"denoised, shift (kept points)", N, cyl_metrics(xyz_of(do))))
    # score mode: sieve_pass must match the per-pass counts of the report, and of remove mode
    sc = R.denoise(inp, "cyl10k_score", [], mode="score")
    sco = check_output("score", sc, raw, expect_all=True)
    if sco is not None and sc["report"] is not None:
        try:
            sp = np.bincount(np.asarray(sco.sieve_pass), minlength=len(sc["report"]["passes"]) + 1)
            want = [p["removed"] for p in sc["report"]["passes"]]
            if list(sp[1:len(want) + 1]) != want:
                problem(f"score mode: sieve_pass counts {list(sp[1:])} != report per-pass removed {want}")
            ro = read_las(R.path("cyl10k_shift_N10.las"))
            if ro is not None and not np.array_equal(np.asarray(sco.sieve_pass) > 0, removed_mask_by_gps(raw, ro)):
                problem("score mode: sieve_pass > 0 differs from the points remove mode drops")
        except Exception as e:  # noqa: BLE001
            problem(f"score mode output lacks sieve_shift/sieve_pass: {e}")
    d = R.denoise(inp, "cyl10k_sor", ["--method", "sor", "--k", 16, "--sigma", 2], truth=7)
    do = check_output("sor", d, raw)
    if do is not None:
        rows.append(("denoised, SOR k16 σ2 (kept points)", "—", cyl_metrics(xyz_of(do))))

    md.append("`synth cylinder --points 10000 --seed 1` (radius 1, axis z, centre (0,0,2), height 4; "
              f"{int((kind == 0).sum())} surface points with Gaussian noise, "
              + ", ".join(f"{int((kind == k).sum())} {KINDS[k]}" for k in (1, 2, 3, 4) if (kind == k).any())
              + "). Fit: axis direction + point on axis + radius, minimising Σ(dist-to-axis − r)², "
              "`scipy.optimize.least_squares` from PCA. *axis angle*: angle between fitted and true axis; "
              "*axis offset*: distance of the fitted axis from the true axis at z = 2; "
              "*mean |d| fit*: mean absolute distance of the points to their own fitted cylinder (the paper's "
              "third column); *mean |d| true*: to the true cylinder (r = 1 about the z axis).\n")
    md.append("| cloud | N | points | axis angle (°) | axis offset | r fit | \\|r − 1\\| | mean \\|d\\| fit | mean \\|d\\| true |")
    md.append("|---|---|---|---|---|---|---|---|---|")
    for name, N, m in rows:
        md.append(f"| {name} | {N} | {m['n']} | {m['angle']:.4f} | {m['offset']:.5f} | {m['r']:.5f} | "
                  f"{m['rerr']:.5f} | {m['mad_fit']:.5f} | {m['mad_true']:.5f} |")
    md.append("")
    md.append("Shrinkage of smoothing (true-surface points only; radius = distance to the true axis):\n")
    md.append("| smoother | N | mean radius raw | mean radius smoothed | median radius smoothed | shrink of mean radius | z extent raw | z extent smoothed | mean \\|Δradius\\| |")
    md.append("|---|---|---|---|---|---|---|---|---|")
    for sm_, N, r0, r1, rmed, z0, z1, dr in shrink:
        md.append(f"| {sm_} | {N} | {r0:.5f} | {r1:.5f} | {rmed:.5f} | {100 * (r0 - r1) / r0:.3f} % | {z0:.3f} | {z1:.3f} | {dr:.5f} |")
    md.append("")

    # automatic verdicts
    sm = [(N, m) for name, N, m in rows if name == "λ/μ smoothed (all points)"]
    ss = [(N, m) for name, N, m in rows if name == "λ/μ smoothed, true surface points only"]
    dn = [(N, m) for name, N, m in rows if name.startswith("denoised, shift")]
    if len(sm) == 3 and len(dn) == 3:
        grows = sm[0][1]["rerr"] < sm[1][1]["rerr"] < sm[2][1]["rerr"]
        small = all(m["rerr"] < sm[i][1]["rerr"] for i, (N, m) in enumerate(dn))
        md.append(f"Verdict (automatic): smoothed radius error grows with N: **{'yes' if grows else 'no'}** "
                  f"({', '.join(fmt(m['rerr'], 5) for N, m in sm)}); denoised radius error below the smoothed one "
                  f"at every N: **{'yes' if small else 'no'}** ({', '.join(fmt(m['rerr'], 5) for N, m in dn)}).")
        if len(ss) == 3:
            g2 = ss[0][1]["rerr"] < ss[1][1]["rerr"] < ss[2][1]["rerr"]
            md.append(f"On the true surface points alone, the smoothed radius error grows with N: **{'yes' if g2 else 'no'}** "
                      f"(r fit {', '.join(fmt(m['r'], 5) for N, m in ss)}).")
        md.append("")


def spacing(xyz, k=10):
    t = cKDTree(xyz)
    d, _ = t.query(xyz, k=k + 1)
    nn = float(np.median(d[:, 1]))
    nps = float(np.median(d[:, k]) * np.sqrt(np.pi / k))  # 1/sqrt(areal density) from the k-NN disc
    return nn, nps


def detection_row(R, inp, las, cloud, method, flags, tag, md_rows, extra=None):
    res = R.denoise(inp, tag, flags, truth=7)
    out = check_output(tag, res, las)
    if out is None:
        md_rows.append(f"| {cloud} | {method} | failed | | | | | | | | | | |")
        return res
    kind = np.asarray(las.user_data)
    rm = removed_mask_by_gps(las, out)
    tp, fp, fn = check_truth(tag, res["report"], rm, kind != 0)
    p, r, f = prf(tp, fp, fn)
    rec = []
    for k in (1, 2, 3, 4):
        m = kind == k
        rec.append(f"{int((rm & m).sum())}/{int(m.sum())} ({(rm & m).sum() / m.sum():.2f})" if m.any() else "—")
    surf = kind == 0
    rep = res["report"] or {}
    per_pass = []
    for ap in (rep.get("truth") or {}).get("after_pass", []):
        per_pass.append(f"{ap['f1']:.3f}")
    npass = len(rep.get("passes", []))
    md_rows.append(f"| {cloud} | {method} | {100 * rm.mean():.2f} % | {p:.3f} | {r:.3f} | {f:.3f} | "
                   + " | ".join(rec)
                   + f" | {int((rm & surf).sum())} ({100 * (rm & surf).sum() / surf.sum():.2f} %) | "
                   f"{npass}: {' / '.join(per_pass)} | {res['seconds']:.1f} |")
    res["prf"] = (p, r, f)
    return res


DET_HEADER = ("| cloud | method | removed | precision | recall | F1 | recall outliers | recall clusters | "
              "recall ghosts | recall surface noise | surface points removed | passes run: F1 after each | wall s |\n"
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def section_synthetic(R, md, big_points):
    md.append("## 2. Detection on generated clouds (truth known)\n")
    md.append("Truth = `user_data` kind written by `synth` (noise has class 7; scored with `--truth-class 7` and "
              "recomputed from the kept records matched by `gps_time`). Recall per kind = removed/total of that kind. "
              "*surface points removed* = false positives. Radius method: *NN* = median nearest-neighbour "
              "distance; *spacing* = nominal point spacing 1/√(areal density), estimated as "
              "median(r₁₀)·√(π/10) with r₁₀ the distance to the 10th neighbour. R = 2·spacing expects ≈ 4π ≈ 12.6 "
              "neighbours on a flat surface; R = 2·NN (the literal reading of \"2× the median spacing\") expects only "
              "≈ 4·ln 2 ≈ 2.8, so M = 4 then removes most of the surface — both are shown. "
              "SOR and radius use the tool's default `--passes 3` like the shift method; the F1 after pass 1 is "
              "the single-pass (PDAL/PCL-like) result.\n")
    rows = []
    spac = []
    clouds = [("plane", 200000), ("cylinder", 200000), ("sphere", 200000), ("scene", 200000)]
    if big_points:
        clouds.append(("scene", big_points))
    for kind, n in clouds:
        name = f"{kind}_{n // 1000}k"
        inp = R.synth(kind, name + ".las", n)
        las = read_las(inp)
        if las is None:
            continue
        nn, nps = spacing(xyz_of(las))
        spac.append((name, nn, nps))
        detection_row(R, inp, las, name, "shift (defaults)", [], name + "_shift", rows)
        detection_row(R, inp, las, name, "SOR k16 σ2", ["--method", "sor", "--k", 16, "--sigma", 2], name + "_sor", rows)
        r1 = round(2 * nps, 4)
        detection_row(R, inp, las, name, f"radius R={r1} (2·spacing) M=4",
                      ["--method", "radius", "--radius", r1, "--min-neighbours", 4], name + "_radius", rows)
        if kind == "plane":
            # withheld mode must flag exactly the records that remove mode drops
            wres = R.denoise(inp, name + "_shift_withheld", [], mode="withheld")
            wo = check_output(name + " withheld", wres, las, expect_all=True)
            ro = read_las(R.path(name + "_shift.las"))
            if wo is not None and ro is not None:
                wm = np.asarray(wo.withheld).astype(bool)
                if not np.array_equal(np.asarray(wo.gps_time), np.asarray(las.gps_time)):
                    problem("withheld mode reordered records")
                elif not np.array_equal(wm, removed_mask_by_gps(las, ro)):
                    problem(f"withheld mode flags {int(wm.sum())} points, remove mode dropped a different set")
        r2 = round(2 * nn, 4)
        detection_row(R, inp, las, name, f"radius R={r2} (2·NN) M=4",
                      ["--method", "radius", "--radius", r2, "--min-neighbours", 4], name + "_radiusnn", rows)
    md.append("| cloud | median NN distance | nominal spacing |")
    md.append("|---|---|---|")
    for name, nn, nps in spac:
        md.append(f"| {name} | {nn:.4f} | {nps:.4f} |")
    md.append("")
    md.append(DET_HEADER)
    md.extend(rows)
    md.append("")


def section_sweep(R, md):
    md.append("### Sweep of --sigma and --passes (shift method, scene 200k)\n")
    md.append("One run per σ with `--passes 5`; the columns for passes 1 and 3 are read from the report's "
              "`truth.after_pass` (a pass depends only on the survivors of the previous passes, so the first p "
              "passes of a 5-pass run are the p-pass run; checked below against the default run). Per-kind "
              "recall is for the 5-pass run.\n")
    inp = R.synth("scene", "scene_200k.las", 200000)
    las = read_las(inp)
    kind = np.asarray(las.user_data)
    n = len(kind)
    md.append("| σ (c) | passes | removed | precision | recall | F1 |")
    md.append("|---|---|---|---|---|---|")
    kindrows = []
    best = None
    for c in (1.5, 2.0, 2.5, 3.0):
        res = R.denoise(inp, f"scene_200k_sweep_c{c}", ["--sigma", c, "--passes", 5], truth=7)
        rep = res["report"]
        if rep is None:
            continue
        ap = rep["truth"]["after_pass"]
        cum = np.cumsum([p["removed"] for p in rep["passes"]])
        for p in (1, 2, 3, 4, 5):
            if p <= len(ap):
                a = ap[p - 1]
                md.append(f"| {c} | {p} | {100 * cum[p - 1] / n:.2f} % | {a['precision']:.3f} | {a['recall']:.3f} | {a['f1']:.3f} |")
                if best is None or a["f1"] > best[0]:
                    best = (a["f1"], c, p)
            else:
                md.append(f"| {c} | {p} | (stopped after {len(ap)} passes: nothing more removed) | | | |")
        out = check_output(f"sweep c={c}", res, las)
        if out is not None:
            rm = removed_mask_by_gps(las, out)
            check_truth(f"sweep c={c}", rep, rm, kind != 0)
            kindrows.append(f"| {c} | " + " | ".join(
                f"{(rm & (kind == k)).sum() / (kind == k).sum():.3f}" for k in (1, 2, 3, 4))
                + f" | {int((rm & (kind == 0)).sum())} |")
        if c == 2.0:
            d = json.load(open(R.path("scene_200k_shift.json"))) if os.path.exists(R.path("scene_200k_shift.json")) else None
            if d is not None and len(ap) >= 3:
                a3, o = ap[2], d["truth"]["overall"]
                same = (a3["true_positives"], a3["false_positives"]) == (o["true_positives"], o["false_positives"])
                md.append(f"| check | | σ 2 passes 3 (default run) tp/fp {o['true_positives']}/{o['false_positives']} vs "
                          f"5-pass run after pass 3 {a3['true_positives']}/{a3['false_positives']}: "
                          f"{'identical' if same else 'DIFFERENT'} | | | |")
                if not same:
                    problem("passes 3 run differs from the first 3 passes of a passes 5 run")
    md.append("")
    md.append("| σ (c), 5 passes | recall outliers | recall clusters | recall ghosts | recall surface noise | surface points removed |")
    md.append("|---|---|---|---|---|---|")
    md.extend(kindrows)
    md.append("")
    if best:
        md.append(f"Best F1 in this grid: {best[0]:.3f} at σ = {best[1]}, passes = {best[2]}.\n")


def rank_scores(s, truth):
    """Sorts by decreasing score; best F1 of any threshold; ranks of the labelled points."""
    m, sg = float(s.mean()), float(s.std())
    order = np.argsort(-s, kind="stable")
    t = truth[order]
    tp = np.cumsum(t)
    nrem = np.arange(1, len(s) + 1)
    prec = tp / nrem
    rec = tp / truth.sum()
    f1 = np.where(tp > 0, 2 * prec * rec / (prec + rec + 1e-300), 0)
    b = int(np.argmax(f1))
    zs = (s[truth] - m) / sg
    return {"best_f1": float(f1[b]), "best_removed": b + 1, "best_tp": int(tp[b]),
            "best_c": float((s[order[b]] - m) / sg), "ranks": np.sort(np.nonzero(t)[0] + 1).tolist(),
            "z": np.sort(zs)[::-1].tolist(), "m": m, "sigma": sg, "n": len(s),
            "removed_c2": int((s > m + 2 * sg).sum())}


def reference_pass1(xyz, k=10, lam=0.5, mu=-0.53, iterations=10):
    """Pass-1 shifts of the reference implementation, and which points have a collinear
    (rank <= 1) smoothed neighbourhood, where the PCA normal is undefined."""
    from sieve_ref import one_pass, knn_exact, umbrella
    p = xyz - xyz.min(axis=0)
    _, info = one_pass(p, k, lam, mu, iterations, 2.0, "normal")
    nbr, d2, _ = knn_exact(p, k)
    dist = np.sqrt(d2)
    eps = dist[:, k - 1].mean()
    mask = dist <= eps
    mask[~mask.any(axis=1)] = True
    cnt = mask.sum(axis=1)
    phi = np.where(mask, 1.0 / np.maximum(dist, 1e-9 * eps), 0.0)
    w = phi / phi.sum(axis=1, keepdims=True)
    x = p.copy()
    for _ in range(iterations):
        x = x + lam * umbrella(x, nbr, w)
        x = x + mu * umbrella(x, nbr, w)
    m_ = mask[..., None]
    xn = x[nbr]
    tot = cnt + 1.0
    mean = (x + np.where(m_, xn, 0.0).sum(axis=1)) / tot[:, None]
    ci = x - mean
    cj = np.where(m_, xn - mean[:, None, :], 0.0)
    cov = (ci[:, :, None] * ci[:, None, :] + np.einsum("ija,ijb->iab", cj, cj)) / tot[:, None, None]
    ev = np.linalg.eigvalsh(cov)
    collinear = (ev[:, 1] <= 1e-10 * ev[:, 2]) & (cnt + 1 >= 3)
    return info["_s"], collinear


def section_real(R, md, data, only=None):
    md.append("## 3. Real files\n")
    files = [("autzen_trim.laz", None), ("ign_lidarhd_697k.laz", 65), ("lone-star.laz", None), ("norway_class7.laz", 7)]
    if only:
        files = [f for f in files if f[0] in only]
    md.append("| file | points | method | removed | removed % | truth class | labelled | TP | FP | precision | recall | F1 | wall s |")
    md.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    loaded = {}
    for fn, tc in files:
        inp = os.path.join(data, fn)
        if not os.path.exists(inp):
            md.append(f"| {fn} | missing | | | | | | | | | | | |")
            continue
        las = read_las(inp)
        if las is None:
            continue
        loaded[fn] = (inp, las, tc)
        n = len(las.points)
        for method, flags in (("shift (defaults)", []), ("SOR k16 σ2", ["--method", "sor", "--k", 16, "--sigma", 2])):
            tag = fn.split(".")[0] + ("_shift" if not flags else "_sor")
            res = R.denoise(inp, tag, flags, truth=tc)
            out = check_output(tag, res, las)
            rep = res["report"]
            if out is None or rep is None:
                md.append(f"| {fn} | {n} | {method} | failed | | | | | | | | | |")
                continue
            rm = removed_mask_by_bytes(las, out, tag)
            if rm is not None and int(rm.sum()) != rep["removed"]:
                problem(f"{tag}: report removed {rep['removed']}, records missing from output {int(rm.sum())}")
            if tc is not None:
                truth = np.asarray(las.classification) == tc
                if rm is not None:
                    check_truth(tag, rep, rm, truth)
                o = rep["truth"]["overall"]
                md.append(f"| {fn} | {n} | {method} | {rep['removed']} | {100 * rep['removed'] / n:.2f} % | {tc} | "
                          f"{rep['truth']['labelled']} | {o['true_positives']} | {o['false_positives']} | "
                          f"{o['precision']:.4f} | {o['recall']:.3f} | {o['f1']:.4f} | {res['seconds']:.1f} |")
            else:
                md.append(f"| {fn} | {n} | {method} | {rep['removed']} | {100 * rep['removed'] / n:.2f} % | — | | | | | | | {res['seconds']:.1f} |")
    md.append("")

    # sweeps on the labelled files
    for fn, settings in (
        ("ign_lidarhd_697k.laz", [["--sigma", 3], ["--sigma", 4], ["--sigma", 5], ["--sigma", 8],
                                   ["--sigma", 4, "--iterations", 35], ["--sigma", 4, "--shift", "full"],
                                   ["--sigma", 4, "--k", 20],
                                   ["--method", "sor", "--k", 16, "--sigma", 4]]),
        ("norway_class7.laz", [["--sigma", 1.5], ["--sigma", 3], ["--sigma", 4], ["--sigma", 5],
                                ["--sigma", 3, "--iterations", 35], ["--sigma", 3, "--shift", "full"],
                                ["--method", "sor", "--k", 16, "--sigma", 3],
                                ["--method", "radius", "--radius", 3, "--min-neighbours", 4]]),
    ):
        if fn not in loaded:
            continue
        inp, las, tc = loaded[fn]
        n = len(las.points)
        md.append(f"### {fn}: settings vs F1 (truth class {tc}, {int((np.asarray(las.classification) == tc).sum())} labelled)\n")
        md.append("Each run uses `--passes 3` unless set; the *passes 1* columns are read from the report's "
                  "`truth.after_pass[0]` of the same run.\n")
        md.append("| flags | removed (3 passes) | TP | precision | recall | F1 | removed after pass 1 | TP p1 | F1 p1 |")
        md.append("|---|---|---|---|---|---|---|---|---|")
        base = R.path(fn.split(".")[0] + "_shift.json")
        runs = []
        if os.path.exists(base):
            runs.append(("(defaults: --sigma 2)", json.load(open(base))))
        for i, fl in enumerate(settings):
            res = R.denoise(inp, fn.split(".")[0] + f"_sweep{i}", fl, truth=tc)
            if res["report"] is not None:
                runs.append((" ".join(str(x) for x in fl), res["report"]))
        for name, rep in runs:
            o = rep["truth"]["overall"]
            a1 = rep["truth"]["after_pass"][0] if rep["truth"].get("after_pass") else o
            r1 = rep["passes"][0]["removed"] if rep.get("passes") else rep["removed"]
            md.append(f"| `{name}` | {rep['removed']} | {o['true_positives']} | {o['precision']:.4f} | {o['recall']:.2f} | "
                      f"{o['f1']:.4f} | {r1} | {a1['true_positives']} | {a1['f1']:.4f} |")
        md.append("")
        # threshold-free ranking with the reference implementation
        truth = np.asarray(las.classification) == tc
        nl = int(truth.sum())
        md.append(f"Bound: F1 = 2·TP/(removed + {nl}), so F1 ≥ 0.85 needs TP = {nl} with at most "
                  f"{int(2 * nl / 0.85 - nl)} points removed in the whole file, or TP = {nl - 1} with at most "
                  f"{int(2 * (nl - 1) / 0.85 - nl)}.\n")
        xyz = xyz_of(las)
        t2 = cKDTree(xyz[:, :2])
        d2n, _ = t2.query(xyz[::max(1, len(xyz) // 50000), :2], k=2)
        rad = 5 * float(np.median(d2n[:, 1]))
        depth = []
        for i in np.nonzero(truth)[0]:
            nb = [j for j in t2.query_ball_point(xyz[i, :2], rad) if j != i]
            if nb:
                z = xyz[nb, 2]
                depth.append((xyz[i, 2] - np.median(z), np.std(z), len(nb)))
        if depth:
            md.append(f"Where the labelled points are: z minus the median z of the points within {rad:.2f} m "
                      f"horizontally (neighbours' z std in brackets): "
                      + ", ".join(f"{a:+.2f} ({b:.2f})" for a, b, c in sorted(depth)) + ".\n")
        try:
            tag = fn.split(".")[0] + "_score"
            sres = R.denoise(inp, tag, ["--passes", 1], mode="score")
            so = check_output(tag, sres, las, expect_all=True)
            s_rust = np.asarray(so.sieve_shift, dtype=np.float64) if so is not None else None
            s_ref, collinear = reference_pass1(xyz)
            for who, sc in (("pointsieve (`--mode score --passes 1`, f32 `sieve_shift`)", s_rust),
                            ("the reference implementation `benches/reference/sieve_ref.py`", s_ref)):
                if sc is None:
                    continue
                rk = rank_scores(sc, truth)
                md.append(f"Threshold-free view, pass-1 shift scores of {who}: m = {rk['m']:.4g}, σ = {rk['sigma']:.4g}, "
                          f"{rk['removed_c2']} points above m + 2σ. Ranks of the {nl} labelled points when all "
                          f"{rk['n']} are sorted by decreasing shift: {rk['ranks']}; in σ units above m: "
                          f"{', '.join(f'{z:.1f}' for z in rk['z'])}. Best F1 of any single-pass threshold: "
                          f"**{rk['best_f1']:.3f}** (remove the top {rk['best_removed']}, of which {rk['best_tp']} "
                          f"labelled; c ≈ {rk['best_c']:.2f}).\n")
            if s_rust is not None:
                diff = np.abs(s_rust - s_ref) > 1e-4 * max(1.0, float(np.abs(s_ref).max()))
                md.append(f"pointsieve vs reference, pass-1 shifts: {int(diff.sum())} points differ by more than 1e-4 "
                          f"(max |Δ| {np.abs(s_rust - s_ref).max():.4f}); {int(collinear.sum())} points have a collinear "
                          f"smoothed neighbourhood (rank ≤ 1 covariance: the normal, hence the shift, is undefined), "
                          f"and {int((diff & collinear).sum())} of the differing points are among them.\n")
            if tc == 65:
                d2k, i2k = cKDTree(xyz[:, :2]).query(xyz[:, :2], k=31)
                zz = xyz[i2k[:, 1:], 2]
                dep = xyz[:, 2] - np.median(zz, axis=1)
                sd = zz.std(axis=1)
                best = None
                for th in (-0.08, -0.09, -0.10, -0.12):
                    for smax in (0.03, 0.05, 0.1):
                        f = (dep < th) & (sd < smax)
                        tp = int((f & truth).sum())
                        f1 = 2 * tp / (f.sum() + nl)
                        if best is None or f1 > best[0]:
                            best = (f1, th, smax, int(f.sum()), tp)
                md.append(f"For context, a hand-made low-point rule (z more than |t| below the median z of the 30 "
                          f"horizontal neighbours, whose z std is below s; grid t ∈ {{0.08, 0.09, 0.10, 0.12}} m, "
                          f"s ∈ {{0.03, 0.05, 0.1}} m) reaches at best F1 {best[0]:.3f} (t = {best[1]}, s = {best[2]}: "
                          f"flags {best[3]}, {best[4]} labelled).\n")
        except Exception as e:  # noqa: BLE001
            md.append(f"(ranking analysis failed: {e})\n")


def machine():
    model = "?"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = "?"
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemTotal"):
                mem = f"{int(line.split()[1]) / 1048576:.1f} GiB"
    except OSError:
        pass
    return model, os.cpu_count(), mem


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bin", default=os.environ.get("POINTSIEVE", os.path.join(REPO, "target", "release", "pointsieve")))
    ap.add_argument("--work", default="/tmp/pointsieve-quality")
    ap.add_argument("--data", default="/work/shared/data")
    ap.add_argument("--out", default=None)
    ap.add_argument("--big", type=int, default=1000000, help="points of the big scene (0: skip)")
    ap.add_argument("--sections", default="1,2,sweep,3")
    ap.add_argument("--real-files", default="", help="comma list of file names for section 3 (default: all)")
    a = ap.parse_args()
    os.makedirs(a.work, exist_ok=True)
    R = Runner(os.path.abspath(a.bin), os.path.abspath(a.work))
    t0 = time.time()
    ver = subprocess.run([R.bin, "-V"], stdout=subprocess.PIPE, text=True).stdout.strip()
    import hashlib
    with open(R.bin, "rb") as fh:
        ver += ", sha256 " + hashlib.sha256(fh.read()).hexdigest()[:16]
    model, ncpu, mem = machine()
    md = ["# pointsieve quality measurements\n",
          f"Generated by `benches/quality.py` on {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M UTC}. "
          f"Binary: `{ver}` ({a.bin}). Machine: {ncpu} cores (`nproc`), {model}, {mem} RAM, "
          f"{platform.system()} {platform.release()}; Python {platform.python_version()}, numpy {np.__version__}, "
          f"laspy {laspy.__version__}. Wall times are for a shared machine (other builds ran concurrently) and are "
          "indicative only.\n"]
    secs = a.sections.split(",")
    if "1" in secs:
        section_table1(R, md)
    if "2" in secs:
        section_synthetic(R, md, a.big)
    if "sweep" in secs:
        section_sweep(R, md)
    if "3" in secs:
        section_real(R, md, a.data, a.real_files.split(",") if a.real_files else None)
    md.append("## Checks\n")
    md.append("Every output was re-read with laspy; header count, record count, report count, header bounds, "
              "byte-identity of kept records (real files) and the report's truth counts were checked.\n")
    if PROBLEMS:
        md.append("Problems found:\n")
        md.extend(f"- {p}" for p in PROBLEMS)
    else:
        md.append("No problems found.")
    md.append("")
    md.append(f"Total wall time of this script: {time.time() - t0:.0f} s.\n")
    md.append("## Command lines\n")
    md.append("Paths are relative to the work folder (`--work`, here `" + a.work + "`); inputs from `" + a.data + "`.\n")
    md.append("```")
    md.extend(c.replace(a.data + "/", "") for c in COMMANDS)
    md.append("```")
    text = "\n".join(md) + "\n"
    sys.stdout.write(text)
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as fh:
            fh.write(text)


if __name__ == "__main__":
    main()
