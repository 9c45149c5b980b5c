#!/usr/bin/env python3
"""Removed fractions on real clouds without labels (issue 29's "keep what holds").

    python benches/real_fractions.py --bin PATH/pointsieve [--base PATH/older] [--data DIR]

For each cloud: the default's removed fraction and, among multi-return points
(number_of_returns > 1: mostly vegetation on an airborne tile), its share, against
SOR k16 std2 (`--method sor --k 16`, c = 2). Goals: default <= SOR on both.
Needs numpy, laspy, lazrs.
"""
import argparse, os, subprocess, tempfile, time
import numpy as np
import laspy

CLOUDS = ["autzen_trim.laz", "lone-star.laz", "norway_class7.laz", "ign_lidarhd_697k.laz"]


def removed(binp, path, extra, tmp):
    out = os.path.join(tmp, "o.las")
    t0 = time.time()
    subprocess.run([binp, "denoise", path, "-o", out, "--mode", "score", "-q", *extra], check=True)
    dt = time.time() - t0
    rm = np.asarray(laspy.read(out).sieve_pass) > 0
    os.remove(out)
    return rm, dt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", required=True)
    ap.add_argument("--base")
    ap.add_argument("--data", default="tests/data")
    a = ap.parse_args()
    print("| cloud | points | binary | removed | multi-return share | SOR k16 std2 removed | SOR multi-return | s |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for c in CLOUDS:
            path = os.path.join(a.data, c)
            if not os.path.exists(path):
                print(f"| {c} | missing in {a.data} | | | | | | |")
                continue
            f = laspy.read(path)
            multi = np.asarray(f.number_of_returns) > 1
            sor, _ = removed(a.bin, path, ["--method", "sor", "--k", "16"], tmp)
            ms = f"{100 * sor[multi].mean():.2f} %" if multi.any() else "-"
            for tag, b in [("new", a.bin)] + ([("base", a.base)] if a.base else []):
                rm, dt = removed(b, path, [], tmp)
                mr = f"{100 * rm[multi].mean():.2f} % ({multi.sum()} pts)" if multi.any() else "-"
                print(f"| {c} | {len(rm)} | {tag} | {100 * rm.mean():.2f} % | {mr} | "
                      f"{100 * sor.mean():.2f} % | {ms} | {dt:.1f} |", flush=True)


if __name__ == "__main__":
    main()
