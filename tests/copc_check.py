"""Independent check of a pointsieve COPC output against a reference LAS/LAZ holding the
same points (the remove-mode .las of the same run): laspy's CopcReader, and copc-lib's
reader (pip package copclib, C++ with LAZperf) when it is installed. Prints JSON facts.

usage: copc_check.py OUT.copc.laz REFERENCE.las
"""
import json
import sys

import laspy
import numpy as np
from laspy.copc import Bounds, load_octree_for_query

copc_path, ref_path = sys.argv[1], sys.argv[2]


def table(p, legacy):
    """The compared fields as LAS 1.4 values, one sorted structured array."""
    n = len(p)
    zeros = np.zeros(n, dtype=np.int64)
    names = set(p.point_format.dimension_names)

    def col(name, default=zeros):
        return np.asarray(p[name]).astype(np.int64) if name in names else default

    if legacy:
        # Whole degrees to 0.006 degree steps (never a tie: rank * 500 / 3).
        angle = np.rint(np.asarray(p.scan_angle_rank).astype(np.float64) * 1000.0 / 6.0)
    else:
        angle = np.asarray(p.scan_angle).astype(np.float64)
    # GPS time by its bits: random test records hold NaNs, which compare unequal.
    gps = np.asarray(p.gps_time, dtype=np.float64) if "gps_time" in names else np.zeros(n)
    cols = [
        col("X"), col("Y"), col("Z"), col("intensity"), col("return_number"),
        col("number_of_returns"), col("classification"), col("synthetic"),
        col("key_point"), col("withheld"), col("scan_direction_flag"),
        col("edge_of_flight_line"), col("user_data"), col("point_source_id"),
        angle.astype(np.int64), gps.view(np.int64),
        col("red"), col("green"), col("blue"), col("nir"),
    ]
    return np.sort(np.rec.fromarrays(cols))


ref = laspy.read(ref_path)
ref_legacy = ref.header.point_format.id < 6
ref_table = table(ref.points, ref_legacy)

out = {}
with laspy.CopcReader.open(copc_path) as r:
    h = r.header
    allp = r.query()
    x, y, z = (np.asarray(allp[c]) for c in "xyz")
    out["points"] = int(h.point_count)
    out["query_all"] = len(allp)
    out["format"] = int(h.point_format.id)
    out["version"] = f"{h.version.major}.{h.version.minor}"
    out["wkt_bit"] = bool(h.global_encoding.wkt)
    out["wkt_vlr"] = any(v.user_id == "LASF_Projection" and v.record_id == 2112 for v in h.vlrs)
    out["extra_dims"] = list(h.point_format.extra_dimension_names)
    out["same_points"] = bool(np.array_equal(table(allp, False), ref_table))
    if len(allp):
        data_mins = [float(v.min()) for v in (x, y, z)]
        data_maxs = [float(v.max()) for v in (x, y, z)]
        out["bounds_are_data"] = bool(
            np.allclose(h.mins, data_mins, rtol=0, atol=1e-9)
            and np.allclose(h.maxs, data_maxs, rtol=0, atol=1e-9)
        )
        out["bounds_match_ref"] = bool(
            np.allclose(h.mins, ref.header.mins, rtol=0, atol=1e-9)
            and np.allclose(h.maxs, ref.header.maxs, rtol=0, atol=1e-9)
        )
    # Every node: its points lie inside its cube, the counts add up.
    nodes = load_octree_for_query(r.source, r.copc_info, r.root_page)
    inside = True
    total = 0
    biggest = 0
    for node in nodes:
        if node.point_count == 0:
            continue
        pts = r._fetch_and_decompress_points_of_nodes([node])
        b = node.bounds
        tol = 1e-9 * float(r.copc_info.halfsize)
        for a, c in enumerate("xyz"):
            v = np.asarray(pts[c])
            inside &= bool(np.all(v >= b.mins[a] - tol) and np.all(v <= b.maxs[a] + tol))
        total += len(pts)
        biggest = max(biggest, len(pts))
    out["nodes"] = len(nodes)
    out["levels"] = 1 + max((n.key.level for n in nodes), default=0)
    out["nodes_inside"] = inside
    out["node_points_sum"] = total
    out["largest_node"] = biggest
    out["root_points"] = len(r.query(level=0))
    # A spatial query (the middle 40% in x and y) against the reference filtered the
    # same way (laspy's rule: integer bounds rounded from the query's).
    if len(allp):
        lo, hi = np.asarray(h.mins), np.asarray(h.maxs)
        qmin = lo[:2] + 0.3 * (hi[:2] - lo[:2])
        qmax = lo[:2] + 0.7 * (hi[:2] - lo[:2])
        got = r.query(bounds=Bounds(mins=qmin, maxs=qmax))
        imin = np.round((qmin - h.offsets[:2]) / h.scales[:2]).astype(np.int64)
        imax = np.round((qmax - h.offsets[:2]) / h.scales[:2]).astype(np.int64)
        rx, ry = np.asarray(ref.X).astype(np.int64), np.asarray(ref.Y).astype(np.int64)
        keep = (rx >= imin[0]) & (rx <= imax[0]) & (ry >= imin[1]) & (ry <= imax[1])
        want = table(ref.points[keep], ref_legacy)
        out["box_got"] = len(got)
        out["box_expected"] = int(keep.sum())
        out["box_same"] = bool(np.array_equal(table(got, False), want))

# Read as a plain LAZ file too.
plain = laspy.read(copc_path)
out["plain_same"] = bool(np.array_equal(table(plain.points, False), ref_table))

try:
    import copclib
except ImportError:
    out["copclib"] = None
else:
    cr = copclib.FileReader(copc_path)
    ch = cr.copc_config.las_header
    pts = list(cr.GetAllPoints())
    sc = [ch.scale.x, ch.scale.y, ch.scale.z]
    off = [ch.offset.x, ch.offset.y, ch.offset.z]

    def ints(v, a):
        return np.round((np.asarray(v) - off[a]) / sc[a]).astype(np.int64)

    cols = [
        ints([p.x for p in pts], 0), ints([p.y for p in pts], 1), ints([p.z for p in pts], 2),
        np.asarray([p.intensity for p in pts], dtype=np.int64),
        np.asarray([p.classification for p in pts], dtype=np.int64),
        np.asarray([p.gps_time for p in pts], dtype=np.float64).view(np.int64),
    ]
    mine = np.sort(np.rec.fromarrays(cols))
    theirs = np.sort(np.rec.fromarrays([ref_table[f] for f in ("f0", "f1", "f2", "f3", "f6", "f15")]))
    out["copclib"] = {
        "points": int(ch.point_count),
        "read": len(pts),
        "valid_bounds": bool(cr.ValidateSpatialBounds()),
        "same_points": bool(np.array_equal(mine, theirs)),
    }
print(json.dumps(out))
