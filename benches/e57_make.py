"""Writes a big E57 for benches/e57_read.sh with pye57: S scans of N/S points each (a
wavy surface plus scattered noise, cartesian, intensity, colour), each scan with its own
pose.  Usage: e57_make.py OUT.e57 N [S]"""
import sys

import numpy as np
import pye57

out, n = sys.argv[1], int(sys.argv[2])
scans = int(sys.argv[3]) if len(sys.argv) > 3 else 4
rng = np.random.default_rng(1)
e = pye57.E57(out, mode="w")
for s in range(scans):
    m = n // scans
    u, v = rng.uniform(-50, 50, m), rng.uniform(-50, 50, m)
    w = 0.5 * np.sin(u / 7) + rng.normal(0, 0.01, m)
    k = m // 100
    w[:k] += rng.uniform(-5, 5, k)
    a = np.pi / 3 * s
    e.write_scan_raw({
        "cartesianX": u, "cartesianY": v, "cartesianZ": w,
        "intensity": rng.uniform(0, 1, m),
        "colorRed": rng.integers(0, 256, m).astype(np.uint8),
        "colorGreen": rng.integers(0, 256, m).astype(np.uint8),
        "colorBlue": rng.integers(0, 256, m).astype(np.uint8),
    }, name=f"scan {s}", rotation=np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)]),
        translation=np.array([20.0 * s, 5.0 * s, 0.0]))
e.close()
