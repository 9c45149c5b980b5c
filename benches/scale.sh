#!/usr/bin/env bash
# Whole-run scaling benchmark of pointsieve alone: generated scenes of several sizes, the
# shift method and SOR, at --memory 64MiB and at the default budget, plus the k-NN floor
# (one kiddo tree, one k-query per point) on each input. Prints wall and CPU seconds,
# points per second and peak RssAnon (mapped file pages are the kernel's cache, so they
# are not counted), one line per run, and a markdown table at the end.
#
# Usage: benches/scale.sh [N...]        (default: 200000 2000000 20000000)
# Environment:
#   REPS=3           runs per command (median wall time reported)
#   VARIANTS="shift shift64 sor sor64 floor"
#   POINTSIEVE=target/release/pointsieve  FLOOR=target/release/examples/knn_floor
#   DATA=bench-data/scale  (inputs are deleted after each size unless KEEP_DATA=1)
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(cd "$HERE/.." && pwd)
REPS=${REPS:-3}
VARIANTS=${VARIANTS:-shift shift64 sor sor64 floor}
BIN=${POINTSIEVE:-$REPO/target/release/pointsieve}
FLOOR=${FLOOR:-$REPO/target/release/examples/knn_floor}
DATA=${DATA:-$REPO/bench-data/scale}
KEEP_DATA=${KEEP_DATA:-0}
SIZES=("$@")
[ ${#SIZES[@]} -gt 0 ] || SIZES=(200000 2000000 20000000)
if ! [ -x "$BIN" ] || ! [ -x "$FLOOR" ]; then
    (cd "$REPO" && cargo build --release -q && cargo build --release -q --example knn_floor)
fi
mkdir -p "$DATA"
echo "# pointsieve scaling benchmark, $(date -u '+%Y-%m-%d %H:%M UTC')"
echo "# machine: nproc=$(nproc), $(lscpu | sed -n 's/^Model name: *//p'), RAM $(free -g | awk '/Mem:/{print $2}') GiB"
echo "# binary: $BIN ($("$BIN" --version), sha256 $(sha256sum "$BIN" | cut -c1-12)), load $(cut -d' ' -f1-3 /proc/loadavg)"
ROWS=$DATA/rows.tsv
: > "$ROWS"
for n in "${SIZES[@]}"; do
    in=$DATA/scene-$n.las
    [ -s "$in" ] || "$BIN" synth scene -o "$in" --points "$n" --seed 1 >/dev/null
    for v in $VARIANTS; do
        case $v in
            shift) cmd=("$BIN" denoise "$in" -o "$DATA/out.las" --quiet) ;;
            shift64) cmd=("$BIN" denoise "$in" -o "$DATA/out.las" --quiet --memory 64MiB) ;;
            sor) cmd=("$BIN" denoise "$in" -o "$DATA/out.las" --quiet --method sor --k 16 --sigma 2) ;;
            sor64) cmd=("$BIN" denoise "$in" -o "$DATA/out.las" --quiet --method sor --k 16 --sigma 2 --memory 64MiB) ;;
            floor) cmd=("$FLOOR" "$in" 16) ;;
            *) echo "unknown variant $v" >&2; exit 2 ;;
        esac
        walls=()
        for r in $(seq 1 "$REPS"); do
            rm -f "$DATA/out.las"
            python3 "$HERE/peers/peakmem.py" --out "$DATA/pm.txt" -- "${cmd[@]}" > "$DATA/log.txt" 2>&1 || true
            wall=$(sed -n 's/^wall_s=//p' "$DATA/pm.txt"); cpu=$(sed -n 's/^cpu_s=//p' "$DATA/pm.txt")
            anon=$(sed -n 's/^peak_rssanon_kb=//p' "$DATA/pm.txt"); code=$(sed -n 's/^exit_code=//p' "$DATA/pm.txt")
            echo "$n $v run $r: wall ${wall}s cpu ${cpu}s RssAnon $((anon / 1024)) MB exit $code (load $(cut -d' ' -f1 /proc/loadavg))"
            printf '%s\t%s\t%s\t%s\t%s\n' "$n" "$v" "$wall" "$cpu" "$anon" >> "$ROWS"
        done
    done
    [ "$KEEP_DATA" = 1 ] || rm -f "$in" "$DATA/out.las"
done
echo
echo "| points | run | median wall s | median CPU s | points/s (wall) | peak RssAnon MB (max) |"
echo "|---|---|---|---|---|---|"
python3 - "$ROWS" <<'PY'
import sys, statistics, collections
rows = collections.OrderedDict()
for line in open(sys.argv[1]):
    n, v, w, c, a = line.rstrip("\n").split("\t")
    rows.setdefault((int(n), v), []).append((float(w), float(c), int(a)))
for (n, v), rs in rows.items():
    w = statistics.median(r[0] for r in rs); c = statistics.median(r[1] for r in rs)
    a = max(r[2] for r in rs) / 1024
    print(f"| {n:,} | {v} | {w:.2f} | {c:.2f} | {n / w:,.0f} | {a:.1f} |")
PY
