#!/usr/bin/env python3
"""Compare two removal masks (uint8 .npy, one entry per record, 0 = kept,
p > 0 = removed in pass p).

Usage:  python compare_masks.py A.npy B.npy [--min-jaccard 0.95]

Prints removed counts of each, their intersection, the Jaccard index of the
removed sets (|A & B| / |A | B|; 1.0 when both are empty) and how many common
removals happened in the same pass.  Exits 1 if Jaccard < --min-jaccard, 2 if
the masks have different lengths.
"""
import argparse
import sys

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--min-jaccard", type=float, default=0.95)
    a = ap.parse_args(argv)
    A = np.load(a.a).ravel()
    B = np.load(a.b).ravel()
    if A.shape != B.shape:
        print(f"length mismatch: {a.a} has {A.size}, {a.b} has {B.size}")
        return 2
    ra, rb = A > 0, B > 0
    inter = int((ra & rb).sum())
    union = int((ra | rb).sum())
    jac = 1.0 if union == 0 else inter / union
    same_pass = int((ra & rb & (A == B)).sum())
    print(f"records:      {A.size}")
    print(f"removed A:    {int(ra.sum())}  ({a.a})")
    print(f"removed B:    {int(rb.sum())}  ({a.b})")
    print(f"intersection: {inter}")
    print(f"only A:       {int((ra & ~rb).sum())}")
    print(f"only B:       {int((rb & ~ra).sum())}")
    print(f"same pass:    {same_pass} of {inter}")
    print(f"jaccard:      {jac:.6f}  (min {a.min_jaccard})")
    if jac < a.min_jaccard:
        print("FAIL: jaccard below minimum")
        return 1
    print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
