"""E57 oracle for tests/e57.rs: files written by pye57 (libE57Format, an independent
writer) and LAS files of the same world coordinates written by laspy.

  make DIR             DIR/scans.e57 (two scans, different poses, invalid records),
                       DIR/world.las (the valid points' world coordinates, in order),
                       DIR/truth.json (counts and poses)
  compare A.las B.las  JSON: both files' points and classes, compared
  read FILE.e57        JSON: per scan, the name, pose, records and valid points
  same FILE.e57 K.las  JSON: FILE's valid world coordinates (pye57) against K.las's
"""
import json
import sys

import laspy
import numpy as np
import pye57

STEP = 1.0 / 1024  # local coordinates on this grid within +-16: exact in f32 and in LAS
# 180-degree turns (exact rotation matrices) and translations on the grid.
POSES = [
    ((0.0, 0.0, 0.0, 1.0), (100.0, -50.0, 2.0)),   # about z
    ((0.0, 1.0, 0.0, 0.0), (103.5, -47.25, 1.0)),  # about x
]


def rotate(q, p):
    w, x, y, z = q
    m = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    return p @ m.T


def scan_points(rng, i):
    """A wavy surface with scattered outliers, in the scan's own frame, on the grid."""
    n, out = 4000, 40
    u = rng.uniform(-12, 12, n)
    v = rng.uniform(-12, 12, n)
    w = 0.3 * np.sin(u / 3 + i) + rng.normal(0, 0.01, n)
    surf = np.stack([u, v, w], axis=1)
    noise = rng.uniform([-12, -12, -3], [12, 12, 3], (out, 3))
    p = np.concatenate([surf, noise])
    p = p[rng.permutation(len(p))]
    return np.round(p / STEP) * STEP


def make(d):
    rng = np.random.default_rng(57)
    e = pye57.E57(f"{d}/scans.e57", mode="w")
    world, inten, truth = [], [], []
    for i, (q, t) in enumerate(POSES):
        local = scan_points(rng, i)
        n = len(local)
        state = np.zeros(n, np.int8)
        bad = rng.choice(n, 25, replace=False)
        state[bad] = 2
        local[bad] = 1e6 * rng.uniform(-1, 1, (25, 3))  # garbage where invalid
        local = local.astype(np.float32).astype(np.float64)
        intensity = rng.uniform(0, 1, n)
        data = {
            "cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2],
            "intensity": intensity,
            "colorRed": rng.integers(0, 256, n).astype(np.uint8),
            "colorGreen": rng.integers(0, 256, n).astype(np.uint8),
            "colorBlue": rng.integers(0, 256, n).astype(np.uint8),
            "cartesianInvalidState": state,
        }
        e.write_scan_raw(data, name=f"station {i}", rotation=np.array(q), translation=np.array(t))
        ok = state == 0
        world.append(rotate(q, local[ok]) + np.array(t))
        inten.append(intensity[ok])
        truth.append({"valid": int(ok.sum()), "invalid": int((~ok).sum()),
                      "rotation": list(q), "translation": list(t)})
    e.close()
    xyz = np.concatenate(world)
    h = laspy.LasHeader(point_format=0, version="1.2")
    h.scales = [STEP] * 3
    h.offsets = [0.0, 0.0, 0.0]
    las = laspy.LasData(h)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.write(f"{d}/world.las")
    back = laspy.read(f"{d}/world.las")
    assert np.array_equal(np.stack([back.x, back.y, back.z], 1), xyz), "world not on the grid"
    json.dump({"scans": truth}, open(f"{d}/truth.json", "w"))


def compare(a, b):
    la, lb = laspy.read(a), laspy.read(b)
    pa = np.stack([la.x, la.y, la.z], 1)
    pb = np.stack([lb.x, lb.y, lb.z], 1)
    same = len(pa) == len(pb)
    print(json.dumps({
        "a": len(pa), "b": len(pb),
        "same_xyz": bool(same and np.allclose(pa, pb, rtol=0, atol=1e-6)),
        "same_class": bool(same and np.array_equal(la.classification, lb.classification)),
        "a_removed": int((la.classification == 7).sum()),
        "a_sources": sorted(set(int(s) for s in la.point_source_id)),
    }))


def valid_world(path):
    """Per scan: header, record count and the valid points in world coordinates."""
    e = pye57.E57(path)
    out = []
    for i in range(e.scan_count):
        h = e.get_header(i)
        raw = e.read_scan_raw(i)
        ok = raw.get("cartesianInvalidState", np.zeros(len(raw["cartesianX"]))) == 0
        p = np.stack([raw["cartesianX"], raw["cartesianY"], raw["cartesianZ"]], 1)
        out.append((h, len(ok), rotate(list(h.rotation), p[ok]) + np.array(h.translation)))
    return out


def same(e57, las):
    world = np.concatenate([g for _, _, g in valid_world(e57)])
    k = laspy.read(las)
    p = np.stack([k.x, k.y, k.z], 1)
    n = len(world) == len(p)
    print(json.dumps({"e57_valid": len(world), "las": len(p),
                      "max_diff": float(np.abs(world - p).max()) if n and len(p) else None}))


def read(path):
    e = pye57.E57(path)
    scans = []
    for i in range(e.scan_count):
        h = e.get_header(i)
        raw = e.read_scan_raw(i)
        ok = raw.get("cartesianInvalidState", np.zeros(len(raw["cartesianX"]))) == 0
        p = np.stack([raw["cartesianX"], raw["cartesianY"], raw["cartesianZ"]], 1)
        g = rotate(list(h.rotation), p[ok]) + np.array(h.translation)
        scans.append({"name": h["name"].value(), "rotation": list(h.rotation),
                      "translation": list(h.translation), "records": len(ok),
                      "valid": int(ok.sum())})
    print(json.dumps({"scans": scans}))


if __name__ == "__main__":
    {"make": lambda: make(sys.argv[2]), "compare": lambda: compare(sys.argv[2], sys.argv[3]),
     "read": lambda: read(sys.argv[2]), "same": lambda: same(sys.argv[2], sys.argv[3])}[sys.argv[1]]()
