#!/usr/bin/env bash
# What the adaptive default costs against the paper's rule and SOR, in one run:
#   benches/default_cost.sh [BIN] [POINTS] [REPS]
# Interleaved repetitions; prints wall and CPU seconds and peak RSS per run, then medians.
set -euo pipefail
bin=$(realpath "${1:-./target/release/pointsieve}")
n=${2:-1000000}
reps=${3:-3}
d=$(mktemp -d); trap 'rm -rf "$d"' EXIT
"$bin" synth scene -o "$d/s.las" --points "$n" --seed 1 >/dev/null 2>&1
declare -A cmd=(
  [adaptive]="--method shift"
  [paper]="--method shift --threshold paper"
  [sor]="--method sor --k 16"
)
for r in $(seq "$reps"); do
  for m in adaptive paper sor; do
    /usr/bin/time -f "%e %U %S %M" -o "$d/t" "$bin" denoise "$d/s.las" -o "$d/o.las" -q ${cmd[$m]}
    read -r e u s k < "$d/t"
    echo "$m rep $r: wall $e s, cpu $(echo "$u + $s" | bc) s, peak RSS $((k / 1024)) MB"
  done
done | tee "$d/log"
echo "medians (wall, cpu):"
for m in adaptive paper sor; do
  w=$(grep "^$m " "$d/log" | awk '{print $5}' | sort -n | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}')
  c=$(grep "^$m " "$d/log" | awk '{print $8}' | sort -n | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}')
  echo "$m: wall $w s, cpu $c s"
done
