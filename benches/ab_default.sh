#!/usr/bin/env bash
# The default and the paper's rule of two binaries against SOR, interleaved in one run
# (before default, after default, before paper, after paper, after SOR; REPS times), so
# that a shared machine's load affects all alike. Prints wall and CPU seconds, peak RSS
# (file maps included), the 1-minute load and the output's hash per run.
#
# Usage: benches/ab_default.sh BIN_BEFORE BIN_AFTER INPUT [REPS]
set -u
before=$1 after=$2 in=$3 reps=${4:-3}
d=$(mktemp -d); trap 'rm -rf "$d"' EXIT
for r in $(seq "$reps"); do
  for v in "before adaptive $before --method shift" "after adaptive $after --method shift" \
           "before paper $before --method shift --threshold paper" \
           "after paper $after --method shift --threshold paper" \
           "after sor $after --method sor --k 16"; do
    set -- $v; tag="$1 $2"; bin=$3; shift 3
    /usr/bin/time -f "%e %U %S %M" -o "$d/t" "$bin" denoise "$in" -o "$d/o.las" -q "$@"
    read -r e u s k < "$d/t"
    h=$(sha256sum "$d/o.las" | cut -c1-16)
    echo "$tag rep $r: wall $e s, cpu $(echo "$u + $s" | bc) s, peak RSS $((k / 1024)) MB, load $(cut -d' ' -f1 /proc/loadavg), out $h"
  done
done
