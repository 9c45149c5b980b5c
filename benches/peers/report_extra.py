#!/usr/bin/env python3
"""One line of key=value from a pointsieve --report JSON: removed, chunks, resolved, own peak RSS, stages."""
import json
import sys

r = json.load(open(sys.argv[1]))
st = " ".join(f"{k}={v:.2f}" for k, v in r["stage_seconds"])
print(f"removed={r['removed']} chunks={r['chunks']} resolved={r['resolved']} "
      f"self_peak_rss_mb={r['peak_rss_bytes'] / 2**20:.0f} {st}")
