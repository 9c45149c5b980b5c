#!/usr/bin/env bash
# E57 read throughput: pointsieve's reader (the e57 crate) against pye57 (libE57Format),
# alternated in the same run, R rounds, medians; and a SOR denoise of the E57 against the
# same denoise of the file converted to LAS (what E57 input costs a run), with peak heap.
#   benches/e57_read.sh PYTHON_WITH_PYE57 [N=5000000] [R=3]
# Needs `cargo build --release --example e57_read` and target/release/pointsieve.
set -euo pipefail
py=$1; n=${2:-5000000}; rounds=${3:-3}
root=$(cd "$(dirname "$0")/.." && pwd)
bin=$root/target/release/pointsieve; ex=$root/target/release/examples/e57_read
d=${E57_BENCH_DIR:-$(mktemp -d)}
[ -f "$d/big.e57" ] || "$py" "$root/benches/e57_make.py" "$d/big.e57" "$n"
ls -l "$d/big.e57"
for r in $(seq "$rounds"); do
  echo "round $r pointsieve $("$ex" "$d/big.e57")"
  echo "round $r pye57 $("$py" "$root/benches/e57_pye57_read.py" "$d/big.e57")"
done
"$bin" denoise "$d/big.e57" -o "$d/big.las" -q --method sor --memory 64MiB --mode classify
for r in $(seq "$rounds"); do
  echo "round $r sor-e57 $("$py" "$root/benches/peers/peakmem.py" -- "$bin" denoise "$d/big.e57" -o "$d/o1.las" -q --method sor --memory 64MiB | tr '\n' ' ')"
  echo "round $r sor-las $("$py" "$root/benches/peers/peakmem.py" -- "$bin" denoise "$d/big.las" -o "$d/o2.las" -q --method sor --memory 64MiB | tr '\n' ' ')"
done
