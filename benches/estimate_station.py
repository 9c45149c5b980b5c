#!/usr/bin/env python3
"""A terrestrial scan's station from its points in scan order, and the mixed-pixel
test run from it (BENCHMARKS.md §9, a real scan without a recorded station).

A scanner that turns about its vertical axis records each vertical profile as a run
of consecutive points; seen from above, a profile is a line through the station. The
station's x, y is the point nearest to all those lines (iteratively reweighted least
squares, so that runs that straddle two profiles count little); its height is the
one at which the elevation angles within each profile step most evenly. Error along
the lines' common direction (towards the scan) moves the station along the beams and
changes their directions little; across it, it turns them.

    benches/estimate_station.py BIN FILE.las|laz [--out DIR]

Prints the estimate, its spread over ten parts of the file, and, for the estimate
and stations moved from it, how many points the mixed-pixel test removes alone
(a detector that removes nothing else) and how many of them each variant shares
with the estimate's; then the default run's removed fraction with and without the
station. Needs laspy (with lazrs for LAZ) and numpy.
"""
import argparse, json, os, subprocess, sys, tempfile
import numpy as np
import laspy

RUN = 64  # points a profile piece: short enough to stay on one profile


def lines(x, y, lo, hi):
    """(centre, unit normal) in the plane of each run of RUN points that is straight."""
    cs, ns = [], []
    for s in range(lo, hi - RUN, RUN):
        p = np.c_[x[s:s + RUN], y[s:s + RUN]]
        c = p.mean(0)
        w, v = np.linalg.eigh((p - c).T @ (p - c))
        if w[1] < 1e-6 or w[0] / w[1] > 1e-3:
            continue
        u = v[:, 1]
        cs.append(c)
        ns.append([-u[1], u[0]])
    return np.array(cs), np.array(ns)


def nearest_to_lines(c, n):
    s = c.mean(0)
    for _ in range(50):
        r = np.abs(((s - c) * n).sum(1))
        w = 1 / np.maximum(r, 0.02)
        a = np.einsum('i,ij,ik->jk', w, n, n)
        b = np.einsum('i,ij,ik,ik->j', w, n, n, c)
        s = np.linalg.solve(a, b)
    return s, np.abs(((s - c) * n).sum(1))


def height(x, y, z, xy, starts):
    def unevenness(z0):
        out = []
        for st in starts:
            h = np.hypot(x[st:st + RUN] - xy[0], y[st:st + RUN] - xy[1])
            d = np.diff(np.arctan2(z[st:st + RUN] - z0, h))
            d = d[np.abs(d) < 0.01]
            if len(d) > 10:
                out.append(np.std(d) / (abs(np.mean(d)) + 1e-9))
        return np.median(out)
    zs = np.arange(z.min() - 5, z.max() + 5, 0.25)
    cost = [unevenness(q) for q in zs]
    return zs[int(np.argmin(cost))]


def estimate(x, y, z):
    c, n = lines(x, y, 0, len(x))
    xy, r = nearest_to_lines(c, n)
    starts = []
    for s in range(0, len(x) - RUN, RUN):
        starts.append(s)
    starts = starts[::5]
    return np.array([xy[0], xy[1], height(x, y, z, xy, starts)]), c, n, r


def run(binary, args):
    p = subprocess.run([binary, 'denoise', *args], capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"pointsieve failed: {' '.join(args)}\n{p.stderr}")


def flagged(binary, path, station, tmp):
    out = os.path.join(tmp, 'mp.las')
    run(binary, [path, '-o', out, '--mode', 'classify', '--method', 'sor', '--k', '4',
                 '--sigma', '1000', '--scanner', ','.join(f'{v:.3f}' for v in station), '-q'])
    return np.asarray(laspy.read(out).classification) == 7


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('binary')
    ap.add_argument('file')
    ap.add_argument('--out', default=None, help='folder for the default runs\' maps')
    a = ap.parse_args()
    f = laspy.read(a.file)
    x, y, z = (np.asarray(f[k], dtype=np.float64) for k in ('x', 'y', 'z'))
    st, c, n, r = estimate(x, y, z)
    print(f"station estimate: {st[0]:.2f}, {st[1]:.2f}, {st[2]:.2f} "
          f"({len(c)} profile pieces, median miss {np.median(r):.2f} m)")
    parts = []
    for k in range(10):
        lo, hi = k * len(x) // 10, (k + 1) * len(x) // 10
        cc, nn = lines(x, y, lo, hi)
        parts.append(nearest_to_lines(cc, nn)[0])
    parts = np.array(parts)
    toward = st[:2] - np.array([x.mean(), y.mean()])
    dist = np.linalg.norm(toward)
    u = toward / dist
    v = np.array([-u[1], u[0]])
    along, across = (parts - st[:2]) @ u, (parts - st[:2]) @ v
    print(f"station {dist:.1f} m from the cloud's centre; the ten parts' estimates: "
          f"along the beams ±{along.std():.2f} m (range {np.ptp(along):.2f}), "
          f"across ±{across.std():.2f} m (range {np.ptp(across):.2f})")
    with tempfile.TemporaryDirectory() as tmp:
        base = flagged(a.binary, a.file, st, tmp)
        print("\n| station | mixed pixels removed | shared with the estimate's | Jaccard |")
        print("|---|---|---|---|")
        print(f"| estimate | {base.sum()} ({100 * base.mean():.2f} %) | – | 1 |")
        moves = [('5 m along the beams', 5 * u, 0), ('5 m back along the beams', -5 * u, 0),
                 ('1 m across', 1 * v, 0), ('1 m up', np.zeros(2), 1), ('1 m down', np.zeros(2), -1)]
        for name, dxy, dz in moves:
            s2 = np.array([st[0] + dxy[0], st[1] + dxy[1], st[2] + dz])
            m = flagged(a.binary, a.file, s2, tmp)
            both = (m & base).sum()
            print(f"| {name} | {m.sum()} | {both} | {both / max((m | base).sum(), 1):.2f} |")
        print("\n| run (default rule) | removed | of which mixed pixels |")
        print("|---|---|---|")
        out = a.out or tmp
        for name, extra in [('no station', []),
                            ('estimated station', ['--scanner', ','.join(f'{q:.3f}' for q in st)])]:
            tag = 'with' if extra else 'without'
            rep = os.path.join(tmp, f'{tag}.json')
            run(a.binary, [a.file, '-o', os.path.join(tmp, f'{tag}.las'), '--report', rep,
                           '--map', os.path.join(out, f'map-{tag}-station.png'), '-q', *extra])
            d = json.load(open(rep))
            mp = (d.get('mixed_pixels') or {}).get('removed', 0)
            print(f"| {name} | {d['removed']} of {d['points']} ({100 * d['removed'] / d['points']:.2f} %) | {mp} |")


if __name__ == '__main__':
    main()
