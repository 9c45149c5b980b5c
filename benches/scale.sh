#!/usr/bin/env bash
# Whole-run scaling benchmark (issue 15): generated scenes of 2M and 20M points by default,
# 100M and 300M on demand (they take long and need disk: see the README's limits), each
# with the default method (adaptive shift), the paper's rule, SOR, and the nanoflann SOR
# floor (benches/nanoflann_sor.cpp), at the default budget or MEMORY.
#
# Per run it prints wall and CPU seconds, peak RssAnon (mapped scratch and input pages are
# the kernel's cache, so they are not counted), the peak of scratch files and the heap
# share of per-point arrays (both from pointsieve's own JSON report: exact, not sampled),
# and at the end a markdown table of medians.
#
# Usage: benches/scale.sh [N...]          (default: 2000000 20000000)
#        benches/scale.sh 100000000 300000000   (on demand)
# Environment:
#   REPS=3 (runs per command; medians)   VARIANTS="shift paper sor floor"
#   MEMORY=            (a --memory value for every pointsieve run; empty: the default)
#   POINTSIEVE=target/release/pointsieve   NANOFLANN=target/nanoflann_sor
#   DATA=bench-data/scale  (inputs are deleted after each size unless KEEP_DATA=1)
#   PYTHON=python3     (with numpy: shuffles the inputs above 50M points, benches/shuffle_las.py)
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(cd "$HERE/.." && pwd)
REPS=${REPS:-3}
VARIANTS=${VARIANTS:-shift paper sor floor}
MEMORY=${MEMORY:-}
BIN=${POINTSIEVE:-$REPO/target/release/pointsieve}
NF=${NANOFLANN:-$REPO/target/nanoflann_sor}
DATA=${DATA:-$REPO/bench-data/scale}
KEEP_DATA=${KEEP_DATA:-0}
SIZES=("$@")
[ ${#SIZES[@]} -gt 0 ] || SIZES=(2000000 20000000)
[ -x "$BIN" ] || (cd "$REPO" && cargo build --release -q --bin pointsieve)
case " $VARIANTS " in *" floor "*) [ -x "$NF" ] || "$HERE/build_nanoflann.sh" "$NF" >&2 ;; esac
mkdir -p "$DATA"
mem=()
[ -z "$MEMORY" ] || mem=(--memory "$MEMORY")
echo "# pointsieve scaling benchmark, $(date -u '+%Y-%m-%d %H:%M UTC'), commit $(git -C "$REPO" rev-parse --short HEAD)$(git -C "$REPO" diff --quiet HEAD -- . || echo ' (dirty)')"
echo "# machine: nproc=$(nproc), $(lscpu | sed -n 's/^Model name: *//p'), RAM $(free -g | awk '/Mem:/{print $2}') GiB, free disk $(df -h "$DATA" | awk 'NR==2{print $4}')"
echo "# binary: $BIN ($("$BIN" --version), sha256 $(sha256sum "$BIN" | cut -c1-12)), memory ${MEMORY:-default}, load $(cut -d' ' -f1-3 /proc/loadavg)"
ROWS=$DATA/rows.tsv
: > "$ROWS"
for n in "${SIZES[@]}"; do
    in=$DATA/scene-$n.las
    if ! [ -s "$in" ]; then
        # synth shuffles the records of up to 50M points in memory; beyond, they are
        # written in generation order and shuffled out of core here (needs numpy).
        "$BIN" synth scene -o "$in.gen.las" --points "$n" --seed 1 >/dev/null
        if [ "$n" -gt 50000000 ]; then
            "${PYTHON:-python3}" "$HERE/shuffle_las.py" "$in.gen.las" "$in" 15 >&2 && rm -f "$in.gen.las"
        else
            mv "$in.gen.las" "$in"
        fi
    fi
    insize=$(stat -L -c %s "$in")
    echo "# input $in: $n points, $insize bytes"
    for v in $VARIANTS; do
        rep=$DATA/report.json
        case $v in
            shift) cmd=("$BIN" denoise "$in" -o "$DATA/out.las" --quiet --report "$rep" "${mem[@]}") ;;
            paper) cmd=("$BIN" denoise "$in" -o "$DATA/out.las" --quiet --threshold paper --report "$rep" "${mem[@]}") ;;
            sor) cmd=("$BIN" denoise "$in" -o "$DATA/out.las" --quiet --method sor --k 16 --sigma 2 --report "$rep" "${mem[@]}") ;;
            floor) cmd=("$NF" "$in" 16 2) ;;
            *) echo "unknown variant $v" >&2; exit 2 ;;
        esac
        for r in $(seq 1 "$REPS"); do
            rm -f "$DATA/out.las" "$rep"
            python3 "$HERE/peers/peakmem.py" --out "$DATA/pm.txt" -- "${cmd[@]}" > "$DATA/log.txt" 2>&1 || true
            wall=$(sed -n 's/^wall_s=//p' "$DATA/pm.txt"); cpu=$(sed -n 's/^cpu_s=//p' "$DATA/pm.txt")
            anon=$(sed -n 's/^peak_rssanon_kb=//p' "$DATA/pm.txt"); code=$(sed -n 's/^exit_code=//p' "$DATA/pm.txt")
            scratch=-1; heap=-1; removed=-1
            if [ -s "$rep" ]; then
                read -r scratch heap removed < <(python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); print(r["scratch_peak_bytes"], r["heap_arrays_bytes"], r["removed"])' "$rep")
            elif [ "$v" = floor ]; then
                removed=$(sed -n "s/.* removed \([0-9]*\)$/\1/p" "$DATA/log.txt" | head -1); removed=${removed:--1}
            fi
            echo "$n $v run $r: wall ${wall}s cpu ${cpu}s RssAnon $((anon / 1024)) MB scratch $((scratch / 1048576)) MB removed $removed exit $code (load $(cut -d' ' -f1 /proc/loadavg))"
            printf '%s\t%s\t%s\t%s\t%s\t%s\t%s\t%s\n' "$n" "$v" "$wall" "$cpu" "$anon" "$scratch" "$heap" "$insize" >> "$ROWS"
        done
    done
    [ "$KEEP_DATA" = 1 ] || rm -f "$in" "$DATA/out.las"
done
echo
echo "| points | run | median wall s | median CPU s | wall vs floor | peak RssAnon MB | peak scratch MB | scratch bytes/point | scratch / input |"
echo "|---|---|---|---|---|---|---|---|---|"
python3 - "$ROWS" <<'PY'
import sys, statistics, collections
rows = collections.OrderedDict()
for line in open(sys.argv[1]):
    n, v, w, c, a, s, h, size = line.rstrip("\n").split("\t")
    rows.setdefault((int(n), v), []).append((float(w), float(c), int(a), int(s), int(size)))
floor = {n: statistics.median(r[0] for r in rs) for (n, v), rs in rows.items() if v == "floor"}
for (n, v), rs in rows.items():
    w = statistics.median(r[0] for r in rs); c = statistics.median(r[1] for r in rs)
    a = max(r[2] for r in rs) / 1024
    s = max(r[3] for r in rs)
    ratio = f"{w / floor[n]:.2f}x" if n in floor else "-"
    sc = f"{s / 2**20:.0f}" if s >= 0 else "-"
    bpp = f"{s / n:.0f}" if s >= 0 else "-"
    rel = f"{s / rs[0][4]:.2f}x" if s >= 0 else "-"
    print(f"| {n:,} | {v} | {w:.2f} | {c:.2f} | {ratio} | {a:.1f} | {sc} | {bpp} | {rel} |")
PY
