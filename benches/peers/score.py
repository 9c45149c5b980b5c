#!/usr/bin/env python3
"""Score a peer's SOR output against the truth labels written by convert.py.

Kept points are matched back to input records by the index carried through the file
(PCD field `index`, PLY property containing `index`, or a .npy of kept indices), and the
coordinates of the matched records are checked against the input (PCD/PLY).

A pointsieve output LAS (remove mode) is scored by count instead: it keeps the input's
classification, so kept points of a truth class are the false negatives.

Usage: score.py TRUTH(.npy|.las) KEPT(.npy|.pcd|.ply|.las) [--ref-pcd IN.pcd] [--truth-class 7]
Prints: n, kept, removed, tp, fp, fn, precision, recall, f1 (key=value on one line).
"""
import argparse
import re
import sys
import numpy as np

PCD_T = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 4): "<u4", ("U", 1): "u1", ("U", 2): "<u2",
         ("I", 4): "<i4", ("I", 1): "i1", ("I", 2): "<i2", ("U", 8): "<u8", ("I", 8): "<i8"}


def lzf_decompress(src, out_len):
    out = bytearray(out_len)
    i = o = 0
    n = len(src)
    while i < n:
        ctrl = src[i]; i += 1
        if ctrl < 32:
            ln = ctrl + 1
            out[o:o + ln] = src[i:i + ln]; i += ln; o += ln
        else:
            ln = ctrl >> 5
            ref = o - ((ctrl & 0x1f) << 8) - 1
            if ln == 7:
                ln += src[i]; i += 1
            ref -= src[i]; i += 1
            ln += 2
            for _ in range(ln):  # may overlap
                out[o] = out[ref]; o += 1; ref += 1
    return bytes(out)


def read_pcd(path):
    with open(path, "rb") as f:
        hdr = {}
        while True:
            raw = f.readline()
            if not raw:
                raise SystemExit(f"{path}: no DATA line in PCD header")
            line = raw.decode("ascii", "replace").strip()
            if not line or line.startswith("#"):
                continue
            k, _, v = line.partition(" ")
            hdr[k] = v.split()
            if k == "DATA":
                break
        data = f.read()
    fields, sizes, types = hdr["FIELDS"], [int(s) for s in hdr["SIZE"]], hdr["TYPE"]
    counts = [int(c) for c in hdr.get("COUNT", ["1"] * len(fields))]
    n = int(hdr["POINTS"][0])
    dt = np.dtype([(fn if c == 1 else fn, PCD_T[(t, s)], (c,) if c > 1 else ())
                   for fn, s, t, c in zip(fields, sizes, types, counts)])
    mode = hdr["DATA"][0]
    if mode == "binary":
        return np.frombuffer(data[:n * dt.itemsize], dtype=dt)
    if mode == "binary_compressed":
        csize, usize = np.frombuffer(data[:8], dtype="<u4")
        raw = lzf_decompress(data[8:8 + int(csize)], int(usize))
        out = np.empty(n, dtype=dt)
        off = 0
        for fn in dt.names:  # column-major: each field's array in turn
            fdt = dt.fields[fn][0]
            nb = n * fdt.itemsize
            out[fn] = np.frombuffer(raw[off:off + nb], dtype=fdt)
            off += nb
        return out
    if mode == "ascii":
        rows = np.loadtxt(data.decode().splitlines(), ndmin=2)
        out = np.empty(len(rows), dtype=dt)
        for j, fn in enumerate(dt.names):
            out[fn] = rows[:, j]
        return out
    raise SystemExit(f"unsupported PCD DATA {mode}")


PLY_T = {"float": "f4", "float32": "f4", "double": "f8", "float64": "f8", "uchar": "u1",
         "uint8": "u1", "char": "i1", "int8": "i1", "ushort": "u2", "uint16": "u2", "short": "i2",
         "int16": "i2", "uint": "u4", "uint32": "u4", "int": "i4", "int32": "i4"}


def read_ply(path):
    with open(path, "rb") as f:
        fmt, props, n, cur = None, [], 0, None
        elems = []
        while True:
            raw = f.readline()
            if not raw:
                raise SystemExit(f"{path}: no end_header in PLY header")
            line = raw.decode("ascii", "replace").strip()
            if line == "end_header":
                break
            w = line.split()
            if not w:
                continue
            if w[0] == "format":
                fmt = w[1]
            elif w[0] == "element":
                cur = (w[1], int(w[2]), [])
                elems.append(cur)
            elif w[0] == "property":
                if w[1] == "list":
                    raise SystemExit("PLY list properties not supported")
                cur[2].append((w[2], PLY_T[w[1]]))
        data = f.read()
    name, n, props = elems[0]
    if name != "vertex":
        raise SystemExit(f"first PLY element is {name}")
    end = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    if end is not None:
        dt = np.dtype([(p, end + t) for p, t in props])
        return np.frombuffer(data[:n * dt.itemsize], dtype=dt)
    rows = np.loadtxt(data.decode().splitlines()[:n], ndmin=2)
    dt = np.dtype([(p, t) for p, t in props])
    out = np.empty(n, dtype=dt)
    for j, p in enumerate(dt.names):
        out[p] = rows[:, j]
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("truth")
    ap.add_argument("kept")
    ap.add_argument("--ref-pcd", help="input PCD, to check matched coordinates")
    ap.add_argument("--truth-class", default="7")
    a = ap.parse_args()
    classes = [int(c) for c in a.truth_class.split(",")]
    if a.truth.endswith((".las", ".laz")):
        import laspy
        truth = np.isin(np.asarray(laspy.read(a.truth).classification), classes)
    else:
        truth = np.load(a.truth).astype(bool)
    n = len(truth)
    rec = None
    if a.kept.endswith((".las", ".laz")):
        import laspy
        out = laspy.read(a.kept)
        kept_n = len(out.points)
        fn = int(np.isin(np.asarray(out.classification), classes).sum())
        labelled = int(truth.sum())
        tp = labelled - fn
        removed = n - kept_n
        fp = removed - tp
        report(n, kept_n, removed, tp, fp, fn, "n/a")
        return
    if a.kept.endswith(".npy"):
        kept = np.load(a.kept).astype(np.int64)
    else:
        rec = read_pcd(a.kept) if a.kept.endswith(".pcd") else read_ply(a.kept)
        names = [x for x in rec.dtype.names if re.search("index", x, re.I)]
        if not names:
            raise SystemExit(f"no index field in {a.kept}: {rec.dtype.names}")
        fidx = rec[names[0]].astype(np.float64)
        kept = np.rint(fidx).astype(np.int64)
        if np.any(np.abs(fidx - kept) > 1e-6):
            raise SystemExit("index field not integral")
    if kept.size and (kept.min() < 0 or kept.max() >= n):
        raise SystemExit("kept index out of range")
    if len(np.unique(kept)) != len(kept):
        raise SystemExit("duplicate kept indices")
    coord_check = "n/a"
    if rec is not None and a.ref_pcd:
        ref = read_pcd(a.ref_pcd)
        d = max(float(np.max(np.abs(rec[c].astype(np.float64) - ref[c][kept].astype(np.float64))))
                if len(kept) else 0.0 for c in ("x", "y", "z"))
        coord_check = f"{d:.3g}"
        if d > 1e-3:
            print(f"WARNING: matched coordinates differ by up to {d}", file=sys.stderr)
    removed = np.ones(n, dtype=bool)
    removed[kept] = False
    tp = int(np.sum(removed & truth)); fp = int(np.sum(removed & ~truth))
    fn = int(np.sum(~removed & truth))
    report(n, len(kept), int(removed.sum()), tp, fp, fn, coord_check)


def report(n, kept_n, removed_n, tp, fp, fn, coord_check):
    prec = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * prec * recall / (prec + recall) if prec + recall else 0.0
    print(f"n={n} kept={kept_n} removed={removed_n} tp={tp} fp={fp} fn={fn} "
          f"precision={prec:.4f} recall={recall:.4f} f1={f1:.4f} coord_maxdiff={coord_check}")


if __name__ == "__main__":
    main()
