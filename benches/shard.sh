#!/usr/bin/env bash
# Sharded runs against one-machine runs (issue 16): a generated scene of N points,
# `pointsieve denoise` and `pointsieve-dask --scheduler local:W` for each W, same
# method; checks the bytes are equal and prints wall times and the driver's figures
# (steps, replays, points loaded against core points, time in merges, bytes written
# to the shared folder).
#   benches/shard.sh [N=2000000] [WORKERS="1 2"] [method args...]
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
bin=${POINTSIEVE_BIN:-$root/target/release/pointsieve}
py=${POINTSIEVE_PYTHON:-$root/.venv/bin/python}
n=${1:-2000000}; workers=${2:-"1 2"}; shift $(( $# > 2 ? 2 : $# ))
margs=("$@"); [ ${#margs[@]} -gt 0 ] || margs=(--method sor)
d=${SHARD_BENCH_DIR:-$(mktemp -d)}
cd "$d"
[ -f scene.las ] || "$bin" synth scene -o scene.las --points "$n" --seed 1 >/dev/null 2>&1
t0=$(date +%s.%N)
"$bin" denoise scene.las -o ref.las "${margs[@]}" -q
t1=$(date +%s.%N)
echo "denoise ${margs[*]}: $(echo "$t1 - $t0" | bc) s"
for w in $workers; do
  rm -f got.las
  t0=$(date +%s.%N)
  POINTSIEVE_BIN=$bin POINTSIEVE_DASK_STATS=stats-$w.json PYTHONPATH=$root/python \
    "$py" -m pointsieve.dask_driver --scheduler local:$w ${SHARD_POINTS:+--shard-points $SHARD_POINTS} \
    --quiet denoise scene.las -o got.las "${margs[@]}"
  t1=$(date +%s.%N)
  cmp -s got.las ref.las && same=same || same=DIFFERENT
  echo "dask local:$w: $(echo "$t1 - $t0" | bc) s, bytes $same; $(cat stats-$w.json)"
done
