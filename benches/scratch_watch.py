#!/usr/bin/env python3
"""Run a pointsieve command; sample its RssAnon and what `du` sees of its scratch folder.

Usage: scratch_watch.py [--interval 0.05] [--du-every 1.0] --dir OUTDIR -- CMD ARGS...

OUTDIR is the folder of the run's first output (the scratch folder
`.pointsieve-scratch-PID` is made there). RssAnon is summed over the command's process
tree every `--interval` seconds; the scratch folder's allocated size (`du -sB1`, blocks
on disk, which is what a full disk refuses) every `--du-every` seconds. Prints, one
key=value a line: wall_s, exit_code, cpu_s (user + system of the child, from
os.wait4), peak_rssanon_kb and the second it was seen, peak_du_bytes and its second,
and a timeline of the du samples (`du t=SECONDS bytes=N`) so a peak can be matched to
the run's `-v` log (whose lines carry the seconds since the start), then the scratch
folder's files at the du peak (`file NAME bytes=N`, blocks on disk). Sampling can miss
short peaks: both peaks are lower bounds.
"""
import os
import subprocess
import sys
import time


def rss_anon(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("RssAnon:"):
                    return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        pass
    return 0


def du_bytes(path):
    if not os.path.isdir(path):
        return 0
    r = subprocess.run(["du", "-sB1", path], capture_output=True, text=True)
    try:
        return int(r.stdout.split()[0])
    except (IndexError, ValueError):
        return 0


def listing(path):
    out = []
    try:
        for e in os.scandir(path):
            try:
                out.append((e.name, e.stat().st_blocks * 512))
            except FileNotFoundError:
                pass
    except FileNotFoundError:
        pass
    return sorted(out, key=lambda x: -x[1])


def main():
    args = sys.argv[1:]
    interval, du_every, out_dir = 0.05, 1.0, None
    while args and args[0] != "--":
        if args[0] == "--interval":
            interval = float(args[1]); args = args[2:]
        elif args[0] == "--du-every":
            du_every = float(args[1]); args = args[2:]
        elif args[0] == "--dir":
            out_dir = args[1]; args = args[2:]
        else:
            sys.exit(f"unknown option {args[0]}")
    if not args or args[0] != "--" or len(args) < 2 or out_dir is None:
        sys.exit(__doc__)
    t0 = time.perf_counter()
    p = subprocess.Popen(args[1:])
    scratch = os.path.join(out_dir, f".pointsieve-scratch-{p.pid}")
    peak_anon = (0, 0.0)
    peak_du = (0, 0.0)
    peak_files = []
    timeline = []
    next_du = 0.0
    status = None
    while True:
        pid, st, ru = os.wait4(p.pid, os.WNOHANG)
        if pid != 0:
            status = (st, ru)
            break
        t = time.perf_counter() - t0
        a = rss_anon(p.pid)
        if a > peak_anon[0]:
            peak_anon = (a, t)
        if t >= next_du:
            d = du_bytes(scratch)
            timeline.append((t, d))
            if d > peak_du[0]:
                peak_du = (d, t)
                peak_files = listing(scratch)
            next_du = t + du_every
        time.sleep(interval)
    wall = time.perf_counter() - t0
    st, ru = status
    rc = os.waitstatus_to_exitcode(st)
    print(f"wall_s={wall:.3f}")
    print(f"exit_code={rc}")
    print(f"cpu_s={ru.ru_utime + ru.ru_stime:.2f}")
    print(f"user_s={ru.ru_utime:.2f} sys_s={ru.ru_stime:.2f}")
    print(f"peak_rssanon_kb={peak_anon[0]} at_s={peak_anon[1]:.1f}")
    print(f"peak_du_bytes={peak_du[0]} at_s={peak_du[1]:.1f}")
    for t, d in timeline:
        print(f"du t={t:.1f} bytes={d}")
    for name, b in peak_files:
        print(f"file {name} bytes={b}")
    sys.exit(0 if rc == 0 else 1)


if __name__ == "__main__":
    main()
