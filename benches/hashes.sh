#!/usr/bin/env bash
# Output hashes of a fixed set of runs (every method, mode and output format on generated
# and real files), to check that a refactor leaves the bytes unchanged:
#   benches/hashes.sh ./target/release/pointsieve > before.txt   (then after, and diff)
set -euo pipefail
bin=$(realpath "${1:-./target/release/pointsieve}")
root=$(cd "$(dirname "$0")/.." && pwd)
d=$(mktemp -d); trap 'rm -rf "$d"' EXIT
cd "$d"
"$bin" synth scene -o scene.las --points 60000 --seed 3 >/dev/null 2>&1
"$bin" synth cylinder -o cyl.las --points 10000 --seed 1 >/dev/null 2>&1
mkdir tiles
run() { # name, then denoise args
  local name=$1; shift
  "$bin" denoise "$@" -q >/dev/null 2>&1 || { echo "$name FAILED"; return; }
}
h() { sha256sum "$1" | cut -c1-16; }
for f in scene.las cyl.las "$root/tests/data/autzen_trim.laz" "$root/tests/data/norway_class7.laz"; do
  b=$(basename "$f"); b=${b%.*}
  for m in shift sor radius; do
    for mode in remove classify score; do
      for ext in las laz; do
        out="o-$b-$m-$mode.$ext"
        run x "$f" -o "$out" --method $m --mode $mode --threads 2 --report "$out.json"
        echo "$b $m $mode $ext $(h "$out")"
      done
    done
  done
  run x "$f" -o "o-$b-shift.ply" --threads 2; echo "$b shift remove ply $(h "o-$b-shift.ply")"
  run x "$f" -o "o-$b-wh.las" --mode withheld --threads 2; echo "$b shift withheld las $(h "o-$b-wh.las")"
  run x "$f" -o "o-$b-sm.las" --mode smooth --threads 2; echo "$b shift smooth las $(h "o-$b-sm.las")"
  run x "$f" -o "o-$b-lap.las" --smoother laplacian --shift full --threads 1 --chunk-points 5000; echo "$b laplacian full las $(h "o-$b-lap.las")"
done
# PLY in, chunked, one thread.
"$bin" denoise o-scene-shift.ply -o ply-in.ply -q --chunk-points 3000 --threads 1; echo "ply-in shift ply $(h ply-in.ply)"
"$bin" denoise o-scene-shift.ply -o ply-in.las -q --method sor --mode score; echo "ply-in sor score las $(h ply-in.las)"
# COPC out (the octree writer), from LAS, LAZ and PLY, each mode that changes records.
for m in remove classify score; do
  run x scene.las -o "copc-scene-$m.copc.laz" --mode $m --threads 2; echo "scene shift $m copc $(h "copc-scene-$m.copc.laz")"
done
run x "$root/tests/data/autzen_trim.laz" -o copc-autzen.copc.laz --method sor --threads 2; echo "autzen sor remove copc $(h copc-autzen.copc.laz)"
run x o-scene-shift.ply -o copc-ply.copc.laz --method sor; echo "ply-in sor remove copc $(h copc-ply.copc.laz)"
