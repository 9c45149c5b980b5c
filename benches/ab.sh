#!/usr/bin/env bash
# Before/after timing of two pointsieve binaries on one input, runs interleaved (A B A B
# ...) so that a shared machine's load affects both alike. Prints each run, then the
# median wall and CPU seconds, peak RssAnon and the ratio A/B, and checks that both
# binaries wrote identical bytes.
#
# Usage: benches/ab.sh BIN_A BIN_B INPUT [denoise flags...]
# Environment: REPS=5 (runs per binary), OUT=/tmp/ab (outputs, deleted afterwards)
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
A=$1 B=$2 IN=$3; shift 3
REPS=${REPS:-5}
OUT=${OUT:-/tmp/ab}
mkdir -p "$OUT"
echo "# ab: $(date -u '+%Y-%m-%d %H:%M UTC'), nproc=$(nproc), $(lscpu | sed -n 's/^Model name: *//p'), load $(cut -d' ' -f1-3 /proc/loadavg)"
echo "# A: $A (sha256 $(sha256sum "$A" | cut -c1-12))"
echo "# B: $B (sha256 $(sha256sum "$B" | cut -c1-12))"
echo "# input: $IN; flags: $*"
rows=$OUT/rows.tsv
: > "$rows"
for r in $(seq 1 "$REPS"); do
    for v in A B; do
        bin=$A; [ "$v" = B ] && bin=$B
        rm -f "$OUT/$v.las"
        python3 "$HERE/peers/peakmem.py" --out "$OUT/pm.txt" -- "$bin" denoise "$IN" -o "$OUT/$v.las" --quiet "$@" > "$OUT/log.txt" 2>&1
        wall=$(sed -n 's/^wall_s=//p' "$OUT/pm.txt"); cpu=$(sed -n 's/^cpu_s=//p' "$OUT/pm.txt")
        anon=$(sed -n 's/^peak_rssanon_kb=//p' "$OUT/pm.txt"); code=$(sed -n 's/^exit_code=//p' "$OUT/pm.txt")
        echo "run $r $v: wall ${wall}s cpu ${cpu}s RssAnon $((anon / 1024)) MB exit $code (load $(cut -d' ' -f1 /proc/loadavg))"
        printf '%s\t%s\t%s\t%s\n' "$v" "$wall" "$cpu" "$anon" >> "$rows"
    done
    [ "$r" = 1 ] && { cmp -s "$OUT/A.las" "$OUT/B.las" && echo "outputs: identical bytes" || echo "outputs: DIFFER"; }
done
python3 - "$rows" <<'PY'
import statistics, sys
rows = [l.split('\t') for l in open(sys.argv[1]).read().split('\n') if l]
med = {}
for v in 'AB':
    w = [float(r[1]) for r in rows if r[0] == v]
    c = [float(r[2]) for r in rows if r[0] == v]
    m = max(int(r[3]) for r in rows if r[0] == v)
    med[v] = statistics.median(w)
    print(f"{v}: median wall {statistics.median(w):.2f} s, median CPU {statistics.median(c):.2f} s, peak RssAnon {m // 1024} MB")
print(f"A/B wall: {med['A'] / med['B']:.2f}")
PY
rm -f "$OUT/A.las" "$OUT/B.las"
