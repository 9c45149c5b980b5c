#!/usr/bin/env bash
# Builds the nanoflann SOR reference (benches/nanoflann_sor.cpp). Needs g++ with OpenMP
# and nanoflann's header (Debian: apt-get install -y libnanoflann-dev).
# Usage: benches/build_nanoflann.sh [OUT=target/nanoflann_sor]
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
OUT=${1:-$HERE/../target/nanoflann_sor}
mkdir -p "$(dirname "$OUT")"
if [ ! -f /usr/include/nanoflann.hpp ]; then
    echo "nanoflann.hpp missing: apt-get install -y libnanoflann-dev" >&2
    exit 1
fi
g++ -std=c++17 -O3 -march=native -fopenmp -DNDEBUG -Wall -Wextra \
    -o "$OUT" "$HERE/nanoflann_sor.cpp"
echo "built $OUT (nanoflann $(sed -n 's/^#define NANOFLANN_VERSION 0x\(.\)\(.\)\(.\)$/\1.\2.\3/p' /usr/include/nanoflann.hpp))"
