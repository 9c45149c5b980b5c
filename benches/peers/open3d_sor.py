#!/usr/bin/env python3
"""Open3D statistical outlier removal on a LAS/LAZ file, the way a user would script it.

Reads with laspy, builds an open3d PointCloud (float64, coordinates minus the header mins),
calls remove_statistical_outlier(nb_neighbors=K, std_ratio=SIGMA) and writes the kept record
indices (uint32 .npy, file order). Prints the time of each step, SOR call alone included.

Usage: open3d_sor.py IN.las KEPT.npy [--k 16] [--sigma 2.0]
"""
import argparse
import time

t_start = time.perf_counter()
import numpy as np  # noqa: E402
import laspy  # noqa: E402
import open3d as o3d  # noqa: E402
t_import = time.perf_counter()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("inp")
    ap.add_argument("kept")
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--sigma", type=float, default=2.0)
    a = ap.parse_args()
    t0 = time.perf_counter()
    las = laspy.read(a.inp)
    mins = np.array(las.header.mins)
    xyz = np.column_stack([np.asarray(las.x) - mins[0], np.asarray(las.y) - mins[1],
                           np.asarray(las.z) - mins[2]])
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    t1 = time.perf_counter()
    _, kept = pcd.remove_statistical_outlier(nb_neighbors=a.k, std_ratio=a.sigma)
    t2 = time.perf_counter()
    kept = np.asarray(kept, dtype=np.uint32)
    np.save(a.kept, kept)
    t3 = time.perf_counter()
    n = len(xyz)
    print(f"open3d {o3d.__version__}: {n} points, kept {len(kept)}, removed {n - len(kept)}")
    print(f"import_s={t_import - t_start:.3f} read_s={t1 - t0:.3f} sor_s={t2 - t1:.3f} "
          f"write_s={t3 - t2:.3f}")


if __name__ == "__main__":
    main()
