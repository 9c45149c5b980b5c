"""pye57 (libE57Format) read of every scan of an E57, as pointsieve reads it: coordinates
with the pose applied, intensity and colour. Prints `points seconds`.
Usage: e57_pye57_read.py FILE.e57"""
import sys
import time

import pye57

t = time.perf_counter()
e = pye57.E57(sys.argv[1])
n = 0
for i in range(e.scan_count):
    d = e.read_scan(i, intensity=True, colors=True, transform=True, ignore_missing_fields=True)
    n += len(d["cartesianX"])
print(n, f"{time.perf_counter() - t:.3f}")
