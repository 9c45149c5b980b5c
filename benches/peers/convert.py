#!/usr/bin/env python3
"""Convert a LAS/LAZ file to binary PCD (PCL) and binary little-endian PLY (CloudCompare).

Points are written in file order (the order pointsieve's synth wrote them, shuffled), as
float32 x, y, z relative to the LAS header mins (float32 of raw UTM-sized coordinates would
lose ~0.5 m), plus a per-point record index so that the kept points of a peer's output can be
matched back to the input exactly:
  PCD: field `index` (uint32; pcl_outlier_removal filters PCLPointCloud2, keeping every field);
  PLY: vertex property `scalar_index` (float32, as CloudCompare loads a property as a float
  scalar field; exact below 2^24 = 16.7M points).
Also writes NAME.truth.npy: uint8 per record, 1 if class is in --truth-class (default 7).

Usage: convert.py IN.las OUTBASE [--truth-class 7]  -> OUTBASE.pcd, OUTBASE.ply, OUTBASE.truth.npy
"""
import argparse
import numpy as np
import laspy


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("inp")
    ap.add_argument("outbase")
    ap.add_argument("--truth-class", default="7")
    a = ap.parse_args()
    las = laspy.read(a.inp)
    n = len(las.points)
    mins = np.array(las.header.mins)
    xyz = np.empty((n, 3), dtype=np.float32)
    xyz[:, 0] = np.asarray(las.x) - mins[0]
    xyz[:, 1] = np.asarray(las.y) - mins[1]
    xyz[:, 2] = np.asarray(las.z) - mins[2]
    classes = [int(c) for c in a.truth_class.split(",")]
    truth = np.isin(np.asarray(las.classification), classes).astype(np.uint8)
    np.save(a.outbase + ".truth.npy", truth)
    idx = np.arange(n, dtype=np.uint32)

    # PCD binary: x y z float32 + index uint32
    rec = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("index", "<u4")])
    rec["x"], rec["y"], rec["z"], rec["index"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], idx
    hdr = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
           "FIELDS x y z index\nSIZE 4 4 4 4\nTYPE F F F U\nCOUNT 1 1 1 1\n"
           f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    with open(a.outbase + ".pcd", "wb") as f:
        f.write(hdr.encode())
        f.write(rec.tobytes())

    # PLY binary little endian: x y z float32 + scalar_index float32
    if n >= (1 << 24):
        print(f"warning: {n} points: float index in PLY is not exact above 2^24")
    recp = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("idx", "<f4")])
    recp["x"], recp["y"], recp["z"], recp["idx"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], idx.astype(np.float32)
    hdr = ("ply\nformat binary_little_endian 1.0\ncomment pointsieve bench, coordinates minus LAS mins\n"
           f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
           "property float scalar_index\nend_header\n")
    with open(a.outbase + ".ply", "wb") as f:
        f.write(hdr.encode())
        f.write(recp.tobytes())
    print(f"converted {n} points ({int(truth.sum())} truth-noise) -> {a.outbase}.pcd/.ply")


if __name__ == "__main__":
    main()
