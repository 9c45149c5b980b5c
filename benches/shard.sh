#!/usr/bin/env bash
# Sharded runs against one-machine runs (issues 16, 28): a generated scene of N points,
# `pointsieve denoise` (CPU seconds at --threads 1, wall at --threads 2) and
# `pointsieve-dask --scheduler local:W` for each W, same method. Checks the bytes are
# equal and prints wall times, the CPU seconds of every binary invocation of the sharded
# run (plan, shard steps, merges, write; each through /usr/bin/time) and the driver's
# figures (steps, replays, points loaded against core points, bytes in the shared folder).
#   benches/shard.sh [N=2000000] [WORKERS="1 2"] [method args...]
# SHARD_COUNTS="20 200": also, for each N, `plan --shards N`, then the N steps of `shard
# --follow` started at once without Dask (as a Slurm array runs them), then `write`: the
# CPU of each part, the merges the steps made (the serial part) and the bytes.
# Environment: POINTSIEVE_BIN (binary), SHARD_DRIVER (folder holding the Python package
# pointsieve/, default this checkout's python/), SHARD_NATIVE (its _native module, default
# the one the Python imports), SHARD_POINTS, SHARD_BENCH_DIR (reused:
# the scene is generated once), SHARD_TAG (a label printed on each line).
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
bin=$(realpath "${POINTSIEVE_BIN:-$root/target/release/pointsieve}")
py=${POINTSIEVE_PYTHON:-$root/.venv/bin/python}
[ -x "$py" ] || py=/work/main/.venv/bin/python
driver=$(realpath "${SHARD_DRIVER:-$root/python}")
native=$(realpath "${SHARD_NATIVE:-$("$py" -c 'import pointsieve._native as m; print(m.__file__)')}")
tag=${SHARD_TAG:-}
n=${1:-2000000}; workers=${2:-"1 2"}; shift $(( $# > 2 ? 2 : $# ))
margs=("$@"); [ ${#margs[@]} -gt 0 ] || margs=(--method sor)
d=${SHARD_BENCH_DIR:-$(mktemp -d)}
mkdir -p "$d"; cd "$d"
[ -f scene-$n.las ] || "$bin" synth scene -o scene-$n.las --points "$n" --seed 1 >/dev/null 2>&1
cpu() { awk '$1 ~ /^[0-9.]+$/ {u+=$1; s+=$2} END {printf "%.2f", u+s}' "$1"; }
/usr/bin/time -o t1.txt -f "%U %S %e" "$bin" denoise scene-$n.las -o ref.las "${margs[@]}" --threads 1 -q
/usr/bin/time -o t2.txt -f "%U %S %e" "$bin" denoise scene-$n.las -o ref2.las "${margs[@]}" --threads 2 -q
cmp -s ref.las ref2.las || echo "denoise: --threads 1 and 2 differ!"
echo "$tag n=$n ${margs[*]}: denoise cpu $(cpu t1.txt) s (--threads 1), wall $(awk '{print $3}' t2.txt) s (--threads 2)"
# The driver's package: its Python files with the native module beside them.
rm -rf pkg; mkdir -p pkg/pointsieve; cp "$driver"/pointsieve/*.py pkg/pointsieve/
ln -s "$native" pkg/pointsieve/
# Every binary invocation of the sharded run, timed: "user sys wall command".
cat > timed-bin <<EOF
#!/bin/sh
exec /usr/bin/time -a -o "\$PS_CPU_LOG" -f "%U %S %e \$1" "$bin" "\$@"
EOF
chmod +x timed-bin
for w in $workers; do
  rm -f got.las cpu-$w.log
  t0=$(date +%s.%N)
  PS_CPU_LOG=$d/cpu-$w.log POINTSIEVE_BIN=$d/timed-bin POINTSIEVE_DASK_STATS=stats-$w.json \
    PYTHONPATH=$d/pkg "$py" -m pointsieve.dask_driver --scheduler local:$w \
    ${SHARD_POINTS:+--shard-points $SHARD_POINTS} --quiet denoise scene-$n.las -o got.las "${margs[@]}"
  t1=$(date +%s.%N)
  cmp -s got.las ref.las && same=same || same=DIFFERENT
  parts=$(awk '$1 ~ /^[0-9.]+$/ {c[$4]+=$1+$2; k[$4]++} END {for (x in c) printf "%s %d %.2f; ", x, k[x], c[x]}' cpu-$w.log)
  echo "$tag dask local:$w: wall $(echo "$t1 - $t0" | bc) s, cpu $(cpu cpu-$w.log) s [$parts] bytes $same; $(cat stats-$w.json)"
done
for ns in ${SHARD_COUNTS:-}; do
  rm -rf sh-$ns steps-$ns got-$ns.las cpu-n$ns.log; mkdir -p sh-$ns steps-$ns
  export PS_CPU_LOG=$d/cpu-n$ns.log
  t0=$(date +%s.%N)
  ./timed-bin plan scene-$n.las -o got-$ns.las "${margs[@]}" --threads 1 --shared sh-$ns --shards "$ns" -q
  for ((i = 0; i < ns; i++)); do
    ./timed-bin shard sh-$ns --shard $i --pass 1 --follow >steps-$ns/$i.json &
  done
  wait
  ./timed-bin write sh-$ns >/dev/null
  t1=$(date +%s.%N)
  unset PS_CPU_LOG
  cmp -s got-$ns.las ref.las && same=same || same=DIFFERENT
  parts=$(awk '$1 ~ /^[0-9.]+$/ {c[$4]+=$1+$2; k[$4]++} END {for (x in c) printf "%s %d %.2f; ", x, k[x], c[x]}' cpu-n$ns.log)
  steps=$(cat steps-$ns/*.json | "$py" -c 'import json, sys
v = [json.loads(l) for l in sys.stdin if l.strip()]
s = lambda k: sum(x[k] for x in v)
print("merged %.2f s, waited %.1f s, loaded/core %.3f, attempts %d, passes %d" % (s("merged"), s("waited"), s("loaded") / max(s("core"), 1), s("attempts"), max(x["passes"] for x in v)))')
  echo "$tag follow --shards $ns: wall $(echo "$t1 - $t0" | bc) s, cpu $(cpu cpu-n$ns.log) s [$parts] bytes $same; $steps"
done
