#!/usr/bin/env bash
# The floors of issues 12 and 15, reproducibly, in one run:
#  1. k-NN search: the own tree against lean kiddo 6 variants (benches/knn_lean.rs,
#     interleaved repetitions, medians) on generated scenes of 200k and 2M points,
#     k = 10 and 16, build and query times separately, 2 rayon threads.
#  2. Whole process: `pointsieve denoise SCENE --method sor --k 16 --sigma 2` against
#     the nanoflann SOR reference (benches/nanoflann_sor.cpp) on the 2M scene, runs
#     interleaved, wall time, CPU and peak RSS from /usr/bin/time -v, removed counts.
# Optionally (CRITERION=1) the criterion group `knn_scene` on the same scenes.
#
# Usage: benches/floor.sh > benches/results/floor-sN.txt
# Environment: WORK=/tmp/floor (scenes, outputs), REPS=5 (whole-process runs each),
#   KNN_REPS=5, KS=10,16, CRITERION=0, CRITERION_SCENES=200k (or "200k,2m")
# Needs: g++ with OpenMP, libnanoflann-dev, /usr/bin/time.
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
ROOT=$(cd "$HERE/.." && pwd)
WORK=${WORK:-/tmp/floor}
REPS=${REPS:-5}
KNN_REPS=${KNN_REPS:-5}
KS=${KS:-10,16}
mkdir -p "$WORK"
cd "$ROOT"

cargo build --release --quiet --bin pointsieve --example knn_lean
"$HERE/build_nanoflann.sh" "$ROOT/target/nanoflann_sor" >&2
PS=$ROOT/target/release/pointsieve
NF=$ROOT/target/nanoflann_sor
KL=$ROOT/target/release/examples/knn_lean
S200=$WORK/scene-200k.las
S2M=$WORK/scene-2m.las
[ -f "$S200" ] || "$PS" synth scene -o "$S200" --points 200000 >&2
[ -f "$S2M" ] || "$PS" synth scene -o "$S2M" --points 2000000 >&2

echo "# floor: $(date -u '+%Y-%m-%d %H:%M UTC'), commit $(git rev-parse --short HEAD)$(git diff --quiet HEAD -- . || echo ' (dirty)')"
echo "# machine: nproc=$(nproc), $(lscpu | sed -n 's/^Model name: *//p'), load $(cut -d' ' -f1-3 /proc/loadavg), cpu pressure: $(head -1 /proc/pressure/cpu 2>/dev/null || echo n/a)"
echo "# pointsieve $PS (sha256 $(sha256sum "$PS" | cut -c1-12)); nanoflann_sor $NF (sha256 $(sha256sum "$NF" | cut -c1-12)), $(dpkg-query -W -f='libnanoflann-dev ${Version}' libnanoflann-dev 2>/dev/null || echo 'nanoflann ?'), $(g++ --version | head -1)"
echo "# scenes: $S200 ($(stat -c %s "$S200") bytes, sha256 $(sha256sum "$S200" | cut -c1-12)), $S2M ($(stat -c %s "$S2M") bytes, sha256 $(sha256sum "$S2M" | cut -c1-12)); generated with: pointsieve synth scene -o FILE --points N (seed 1)"

echo
echo "## 1. k-NN search, own tree vs kiddo 6: $KL $KNN_REPS $KS $S200 $S2M"
"$KL" "$KNN_REPS" "$KS" "$S200" "$S2M"

echo
echo "## 2. whole process on $S2M, $REPS interleaved runs each"
echo "# A: $PS denoise $S2M -o $WORK/out.las --quiet --method sor --k 16 --sigma 2"
echo "# B: $NF $S2M 16 2 ${LEAF:-10}   (k, sigma, leaf size)"
rows=$WORK/floor-rows.tsv
: > "$rows"
for r in $(seq 1 "$REPS"); do
    for v in A B; do
        rm -f "$WORK/out.las"
        if [ "$v" = A ]; then
            cmd=("$PS" denoise "$S2M" -o "$WORK/out.las" --quiet --method sor --k 16 --sigma 2 --report "$WORK/report.json")
        else
            cmd=("$NF" "$S2M" 16 2 "${LEAF:-10}")
        fi
        /usr/bin/time -v -o "$WORK/time.txt" "${cmd[@]}" > "$WORK/log.txt" 2>&1
        wall=$(sed -n 's/^\s*Elapsed (wall clock) time (h:mm:ss or m:ss): //p' "$WORK/time.txt" \
            | awk -F: '{ if (NF == 3) print $1 * 3600 + $2 * 60 + $3; else print $1 * 60 + $2 }')
        usr=$(sed -n 's/^\s*User time (seconds): //p' "$WORK/time.txt")
        sys=$(sed -n 's/^\s*System time (seconds): //p' "$WORK/time.txt")
        rss=$(sed -n 's/^\s*Maximum resident set size (kbytes): //p' "$WORK/time.txt")
        if [ "$v" = A ]; then
            removed=$(python3 -c "import json,sys; print(sum(p['removed'] for p in json.load(open(sys.argv[1]))['passes']))" "$WORK/report.json")
            detail=$(python3 -c "import json,sys; p=json.load(open(sys.argv[1]))['passes'][0]; print(f\"mean {p['mean']:.9g} sd {p['std_dev']:.9g} threshold {p['threshold']:.9g}\")" "$WORK/report.json")
        else
            removed=$(sed -n 's/.* removed \([0-9]*\)$/\1/p' "$WORK/log.txt")
            detail=$(sed 's/^nanoflann_sor //' "$WORK/log.txt")
        fi
        echo "run $r $v: wall ${wall}s user ${usr}s sys ${sys}s maxrss $((rss / 1024)) MB removed $removed (load $(cut -d' ' -f1 /proc/loadavg)) | $detail"
        printf '%s\t%s\t%s\t%s\t%s\t%s\n' "$v" "$wall" "$usr" "$sys" "$rss" "$removed" >> "$rows"
    done
done
python3 - "$rows" <<'PY'
import statistics, sys
rows = [l.split('\t') for l in open(sys.argv[1]).read().split('\n') if l]
med = {}
for v, name in (('A', 'pointsieve sor'), ('B', 'nanoflann_sor')):
    w = [float(r[1]) for r in rows if r[0] == v]
    c = [float(r[2]) + float(r[3]) for r in rows if r[0] == v]
    m = max(int(r[4]) for r in rows if r[0] == v)
    rem = sorted({r[5] for r in rows if r[0] == v})
    med[v] = statistics.median(w)
    print(f"median {v} {name}: wall {statistics.median(w):.2f} s (min {min(w):.2f}, max {max(w):.2f}), "
          f"CPU {statistics.median(c):.2f} s, peak maxrss {m // 1024} MB, removed {','.join(rem)}")
print(f"ratio wall A/B (pointsieve / nanoflann): {med['A'] / med['B']:.2f}")
PY
rm -f "$WORK/out.las"

if [ "${CRITERION:-0}" = 1 ]; then
    scenes=""
    for s in $(echo "${CRITERION_SCENES:-200k}" | tr ',' ' '); do scenes="$scenes,$WORK/scene-$s.las"; done
    echo
    echo "## 3. criterion: KNN_SCENES=${scenes#,} KNN_KS=$KS cargo bench --bench kernels -- knn_scene"
    KNN_SCENES=${scenes#,} KNN_KS=$KS cargo bench --quiet --bench kernels -- knn_scene 2>&1 \
        | grep -E '^knn_scene|time:|thrpt:'
fi
echo "# end: $(date -u '+%Y-%m-%d %H:%M UTC'), load $(cut -d' ' -f1-3 /proc/loadavg)"
