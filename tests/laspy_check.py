"""Independent check of a pointsieve output with laspy: prints JSON facts about a file."""
import json
import sys

import laspy
import numpy as np

f = laspy.read(sys.argv[1])
h = f.header
out = {
    "points": int(h.point_count),
    "len": len(f.points),
    "format": int(h.point_format.id),
    "version": f"{h.version.major}.{h.version.minor}",
    "scales": [float(s) for s in h.scales],
    "offsets": [float(o) for o in h.offsets],
    "mins": [float(v) for v in h.mins],
    "maxs": [float(v) for v in h.maxs],
    "data_mins": [float(np.min(f.x)), float(np.min(f.y)), float(np.min(f.z))] if len(f.points) else None,
    "data_maxs": [float(np.max(f.x)), float(np.max(f.y)), float(np.max(f.z))] if len(f.points) else None,
    "classes": {int(c): int(n) for c, n in zip(*np.unique(np.asarray(f.classification), return_counts=True))},
    "vlrs": len(h.vlrs),
    "extra_dims": list(f.point_format.extra_dimension_names),
}
print(json.dumps(out))
