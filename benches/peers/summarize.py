#!/usr/bin/env python3
"""Markdown table from run_peers.sh rows (label, rep, wall_s, maxrss_kb, rssanon_kb, score, extra
[, cpu_s]). CPU seconds (user + system, median) are shown where the rows have them.

Usage: summarize.py ROWS.tsv N
"""
import statistics
import sys


def kv(s):
    return dict(w.split("=", 1) for w in s.split() if "=" in w)


def main():
    path, n = sys.argv[1], int(sys.argv[2])
    groups = {}
    for line in open(path):
        f = line.rstrip("\n").split("\t")
        if len(f) < 7:
            continue
        groups.setdefault(f[0], []).append(f)
    base = None
    if "pointsieve sor" in groups:
        ok = [float(r[2]) for r in groups["pointsieve sor"] if not r[5].startswith("FAILED")]
        base = statistics.median(ok) if ok else None
    print(f"| tool (N={n:,}) | runs | wall s (median) | points/s | CPU s (median) | peak RSS MB "
          "| peak RssAnon MB | removed | precision | recall | F1 | ratio to pointsieve sor |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for label, rows in groups.items():
        failed = [r for r in rows if r[5].startswith("FAILED")]
        ok = [r for r in rows if not r[5].startswith("FAILED")]
        rss = max(int(r[3]) for r in rows) / 1024
        anon = max(int(r[4]) for r in rows) / 1024
        if ok:
            walls = [float(r[2]) for r in ok]
            med = statistics.median(walls)
            sc = kv(ok[0][5])
            ratio = f"{med / base:.2f}" if base else "-"
            spread = f" ({min(walls):.2f}-{max(walls):.2f})" if len(walls) > 1 else ""
            cpus = [float(r[7]) for r in ok if len(r) > 7 and r[7] and float(r[7]) >= 0]
            cpu = f"{statistics.median(cpus):.2f}" if cpus else "-"
            print(f"| {label} | {len(ok)} | {med:.2f}{spread} | {n / med:,.0f} | {cpu} | {rss:.0f} | {anon:.0f} "
                  f"| {sc.get('removed', '-')} | {sc.get('precision', '-')} | {sc.get('recall', '-')} "
                  f"| {sc.get('f1', '-')} | {ratio} |")
        if failed:
            r = failed[0]
            print(f"| {label} | {r[5]} | >{float(r[2]):.0f} (stopped) | - | - | {rss:.0f} (so far) "
                  f"| {anon:.0f} (so far) | - | - | - | - | - |")


if __name__ == "__main__":
    main()
