#!/usr/bin/env python3
"""Run a command; print wall time, peak VmHWM and peak RssAnon (sampled every ~20 ms).

Usage: peakmem.py [--interval 0.02] [--out FILE] -- CMD ARGS...

The command is run under `/usr/bin/time -v` (when present) so that the kernel's own
"Maximum resident set size" is reported too (it does not depend on sampling). RssAnon and
VmHWM are sampled from /proc/PID/status of every process in the command's tree; the tree's
RssAnon is summed per sample, VmHWM is the max over processes. Sampling can miss peaks
shorter than the interval, so peak RssAnon is a lower bound.

Output (one line each, key=value), to stdout or --out:
  wall_s, exit_code, peak_vmhwm_kb, peak_rssanon_kb, maxrss_kb and cpu_s (user + system
  seconds, from time -v; -1 without it)
"""
import os
import subprocess
import sys
import tempfile
import time


def status_fields(pid):
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(("VmHWM:", "RssAnon:", "PPid:")):
                    k, v = line.split(":", 1)
                    out[k] = int(v.split()[0])
    except (FileNotFoundError, ProcessLookupError, PermissionError, ValueError):
        pass
    return out


def descendants(root):
    # Map ppid -> children from /proc once per sample.
    kids = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                s = f.read()
            ppid = int(s[s.rindex(")") + 2:].split()[1])
        except (FileNotFoundError, ProcessLookupError, ValueError, IndexError):
            continue
        kids.setdefault(ppid, []).append(int(d))
    out, stack = [], [root]
    while stack:
        p = stack.pop()
        out.append(p)
        stack.extend(kids.get(p, []))
    return out


def main():
    args = sys.argv[1:]
    interval, out_path = 0.02, None
    while args and args[0] != "--":
        if args[0] == "--interval":
            interval = float(args[1]); args = args[2:]
        elif args[0] == "--out":
            out_path = args[1]; args = args[2:]
        else:
            sys.exit(f"unknown option {args[0]}")
    if not args or args[0] != "--" or len(args) < 2:
        sys.exit(__doc__)
    cmd = args[1:]
    tv = None
    if os.path.exists("/usr/bin/time"):
        tv = tempfile.NamedTemporaryFile(prefix="peakmem-", suffix=".txt", delete=False).name
        cmd = ["/usr/bin/time", "-v", "-o", tv] + cmd
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd)
    peak_hwm = peak_anon = 0
    while p.poll() is None:
        tree = descendants(p.pid)
        anon = 0
        for pid in tree:
            if tv is not None and pid == p.pid:
                continue  # /usr/bin/time itself
            f = status_fields(pid)
            anon += f.get("RssAnon", 0)
            peak_hwm = max(peak_hwm, f.get("VmHWM", 0))
        peak_anon = max(peak_anon, anon)
        time.sleep(interval)
    wall = time.perf_counter() - t0
    maxrss = -1
    cpu = -1.0
    if tv is not None:
        try:
            with open(tv) as f:
                for line in f:
                    if "Maximum resident set size" in line:
                        maxrss = int(line.rsplit(":", 1)[1])
                    elif "User time (seconds)" in line or "System time (seconds)" in line:
                        cpu = max(cpu, 0.0) + float(line.rsplit(":", 1)[1])
        finally:
            os.unlink(tv)
    rc = p.returncode
    text = (f"wall_s={wall:.3f}\nexit_code={rc}\npeak_vmhwm_kb={peak_hwm}\n"
            f"peak_rssanon_kb={peak_anon}\nmaxrss_kb={maxrss}\ncpu_s={cpu:.2f}\n")
    if out_path:
        with open(out_path, "w") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
    sys.exit(0 if rc == 0 else 1)


if __name__ == "__main__":
    main()
