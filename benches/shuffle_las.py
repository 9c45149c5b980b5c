"""Shuffles a LAS file's records uniformly, out of core (for generated scenes above the
50M points that `pointsieve synth` shuffles in memory: issue 15 measures shuffled inputs).

Usage: shuffle_las.py IN.las OUT.las SEED      (needs numpy; IN must hold no EVLRs)

Each record goes to one of 64 bucket files chosen at random; each bucket is then permuted
in memory and appended to OUT after IN's header and VLRs (copied as they are: the points'
count and bounds do not change). Peak memory: one bucket (1/64 of the records) and a
10M-record block; disk: twice IN's size while it runs."""
import sys, os, numpy as np
src, dst, seed = sys.argv[1], sys.argv[2], int(sys.argv[3])
rng = np.random.default_rng(seed)
with open(src, "rb") as f:
    hdr = f.read(375)
off = int.from_bytes(hdr[96:100], "little"); rl = int.from_bytes(hdr[105:107], "little")
n = int.from_bytes(hdr[107:111], "little")
assert os.path.getsize(src) == off + n * rl, "unexpected trailing data"
B = 64; tmp = dst + ".buckets"; os.makedirs(tmp, exist_ok=True)
bf = [open(f"{tmp}/{b}", "wb") for b in range(B)]
mm = np.memmap(src, dtype=np.uint8, mode="r", offset=off, shape=(n, rl))
step = 10_000_000
for s in range(0, n, step):
    a = np.asarray(mm[s:s + step]); b = rng.integers(0, B, len(a), dtype=np.uint8)
    o = np.argsort(b, kind="stable"); a = a[o]; cnt = np.bincount(b, minlength=B)
    e = np.concatenate([[0], np.cumsum(cnt)])
    for k in range(B):
        bf[k].write(a[e[k]:e[k + 1]].tobytes())
for f in bf: f.close()
with open(src, "rb") as f: head = f.read(off)
with open(dst + ".tmp", "wb") as out:
    out.write(head)
    for k in range(B):
        a = np.fromfile(f"{tmp}/{k}", dtype=np.uint8).reshape(-1, rl)
        out.write(a[rng.permutation(len(a))].tobytes()); os.remove(f"{tmp}/{k}")
os.rmdir(tmp); os.replace(dst + ".tmp", dst)
print("shuffled", n, "records of", rl, "bytes")
