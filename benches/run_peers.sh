#!/usr/bin/env bash
# Whole-run benchmark of pointsieve against peers (PCL, Open3D, CloudCompare) on one
# generated scene. Idempotent: installs what it needs, reuses generated inputs.
#
# Usage: benches/run_peers.sh [N]            (default N=2000000)
# Environment:
#   TOOLS=all|pointsieve   peers too, or pointsieve only (sor, shift; default memory and 64MiB)
#   REPS=3                 runs per command (the median wall time is reported)
#   TIMEOUT=0              seconds after which one run is stopped (0: none); a stopped run
#                          is reported as such, with the memory seen until then
#   POINTSIEVE=/tmp/bench/pointsieve   binary to measure
#   DATA=<repo>/bench-data/peers       where inputs and outputs go (large)
#   SEED=1  KEEP_DATA=0    keep the generated inputs afterwards (1) or delete them (0)
#   LIKE_FOR_LIKE=1        also run pointsieve sor --passes 1 (peers' SOR is one pass)
#   VARIANTS=sor,sor64,sor1,shift,shift64,paper   which pointsieve runs (sor: default memory), in this order (sor1 only
#                          with TOOLS=all and LIKE_FOR_LIKE=1)
# Output: the raw log on stdout (tee it to benches/results/peers-N.txt), ending with a
# markdown table; the rows also go to $DATA/rows-N.tsv.
set -euo pipefail

N=${1:-2000000}
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(cd "$HERE/.." && pwd)
TOOLS=${TOOLS:-all}
REPS=${REPS:-3}
TIMEOUT=${TIMEOUT:-0}
SEED=${SEED:-1}
KEEP_DATA=${KEEP_DATA:-0}
LIKE_FOR_LIKE=${LIKE_FOR_LIKE:-1}
VARIANTS=${VARIANTS:-sor,sor64,sor1,shift,shift64,paper}
BIN=${POINTSIEVE:-/tmp/bench/pointsieve}
DATA=${DATA:-$REPO/bench-data/peers}
VENV=${VENV:-$REPO/.venv-peers}
PY=$VENV/bin/python
P=$HERE/peers

log() { printf '%s\n' "$*"; }

# ---------------------------------------------------------------- installs
need_apt=()
command -v hyperfine >/dev/null || need_apt+=(hyperfine)
[ -x /usr/bin/time ] || need_apt+=(time)
if [ "$TOOLS" = all ]; then
    command -v pcl_outlier_removal >/dev/null || need_apt+=(pcl-tools)
    command -v CloudCompare >/dev/null || need_apt+=(cloudcompare)
    dpkg -s libusb-1.0-0 >/dev/null 2>&1 || need_apt+=(libusb-1.0-0)
fi
if [ ${#need_apt[@]} -gt 0 ]; then
    log "# installing: ${need_apt[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -q >/dev/null
    apt-get install -y -q "${need_apt[@]}" >/dev/null
fi
if ! [ -x "$PY" ] || ! "$PY" -c 'import laspy, lazrs, numpy, open3d' 2>/dev/null; then
    log "# creating venv $VENV"
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install -q open3d-cpu laspy lazrs numpy
fi
[ -x "$BIN" ] || { echo "no pointsieve binary at $BIN" >&2; exit 1; }

# ---------------------------------------------------------------- inputs
mkdir -p "$DATA"
base=$DATA/scene-$N-s$SEED
if ! [ -s "$base.las" ]; then
    "$BIN" synth scene -o "$base.las.tmp.las" --points "$N" --seed "$SEED"
    mv "$base.las.tmp.las" "$base.las"
fi
if [ "$TOOLS" = all ] && ! [ -s "$base.ply" ]; then
    "$PY" "$P/convert.py" "$base.las" "$base"
fi

# ---------------------------------------------------------------- machine
log "# pointsieve peers benchmark, N=$N seed=$SEED, $(date -u '+%Y-%m-%d %H:%M UTC')"
log "# machine: nproc=$(nproc), $(lscpu | sed -n 's/^Model name: *//p'), RAM $(free -g | awk '/Mem:/{print $2}') GiB"
log "# load before: $(cut -d' ' -f1-3 /proc/loadavg)"
log "# pointsieve: $BIN ($("$BIN" --version), sha256 $(sha256sum "$BIN" | cut -c1-12))"
if [ "$TOOLS" = all ]; then
    log "# dpkg: $(dpkg-query -W -f='${Package} ${Version}; ' pcl-tools cloudcompare hyperfine 2>/dev/null)"
    log "# pip: $("$VENV/bin/pip" list 2>/dev/null | awk '/^(open3d-cpu|laspy|lazrs|numpy) /{printf "%s %s; ", $1, $2}')"
fi

ROWS=$DATA/rows-$N.tsv
: > "$ROWS"
OUT=$DATA/out-$N
mkdir -p "$OUT"

# measure LABEL KIND OUTFILE -- CMD...   (KIND: ps | pcl | o3d | cc)
# OUTFILE must lie under $OUT: it is deleted before each run.
measure() {
    local label=$1 kind=$2 outfile=$3; shift 4
    case $outfile in
        "$OUT"/*) ;;
        *) echo "measure: output $outfile is not under $OUT" >&2; exit 2 ;;
    esac
    local r stopped=0
    log ""
    log "## $label"
    log "\$ $*"
    for r in $(seq 1 "$REPS"); do
        rm -f "$outfile"
        local pm=$OUT/pm.txt tlog=$OUT/tool.log
        local pre=()
        [ "$TIMEOUT" != 0 ] && pre=(timeout -s INT "$TIMEOUT")
        set +e
        "$PY" "$P/peakmem.py" --out "$pm" -- "${pre[@]}" "$@" > "$tlog" 2>&1
        local rc=$?
        set -e
        sed 's/^/    /' "$tlog" | grep -v -e '\[Plugin' -e 'Plugin found' | tail -n 8 || true
        local wall maxrss anon code cpu
        wall=$(sed -n 's/^wall_s=//p' "$pm"); maxrss=$(sed -n 's/^maxrss_kb=//p' "$pm")
        anon=$(sed -n 's/^peak_rssanon_kb=//p' "$pm"); code=$(sed -n 's/^exit_code=//p' "$pm")
        cpu=$(sed -n 's/^cpu_s=//p' "$pm")
        log "  run $r: wall ${wall}s, maxrss ${maxrss} kB, peak RssAnon ${anon} kB, cpu ${cpu}s, exit $code (load $(cut -d' ' -f1 /proc/loadavg))"
        local extra=""
        case $kind in
            ps) [ -s "$OUT/report.json" ] && extra=$("$PY" "$P/report_extra.py" "$OUT/report.json") ;;
            pcl) extra="pcl_filter_ms=$(sed -n 's/.*Computing filtered.*done, \([0-9.]*\) ms.*/\1/p' "$tlog")" ;;
            o3d) extra="o3d_$(grep -o 'sor_s=[0-9.]*' "$tlog")" ;;
            cc) extra="cc_self_s=$(sed -n 's/.*Processed finished in \([0-9.]*\) s.*/\1/p' "$tlog")" ;;
        esac
        [ -n "$extra" ] && log "  $extra"
        if [ "$code" != 0 ]; then
            stopped=1
            [ "$TIMEOUT" != 0 ] && [ "$code" = 124 -o "$code" = 130 ] && log "  STOPPED by timeout ${TIMEOUT}s" || log "  FAILED (exit $code)"
            printf '%s\t%s\t%s\t%s\t%s\t%s\t%s\t%s\n' "$label" "$r" "$wall" "$maxrss" "$anon" "FAILED($code)" "$extra" "$cpu" >> "$ROWS"
            rm -f "$OUT/report.json"
            break
        fi
        local score="" truth=$base.truth.npy
        [ -s "$truth" ] || truth=$base.las
        if [ "$r" = 1 ]; then  # the output is the same each run: score the first
            if [ -s "$outfile" ]; then
                local ref=()
                [ "$kind" = pcl ] || [ "$kind" = cc ] && [ -s "$base.pcd" ] && ref=(--ref-pcd "$base.pcd")
                local sf=$outfile
                if [ "$kind" = pcl ]; then  # PCL writes binary_compressed; decompress untimed
                    pcl_convert_pcd_ascii_binary "$outfile" "$OUT/pcl_bin.pcd" 1 >/dev/null
                    sf=$OUT/pcl_bin.pcd
                fi
                score=$("$PY" "$P/score.py" "$truth" "$sf" "${ref[@]}")
                log "  quality: $score"
                rm -f "$OUT/pcl_bin.pcd"
            else
                log "  WARNING: no output file $outfile"
            fi
            echo "$score" > "$OUT/score.txt"
        fi
        printf '%s\t%s\t%s\t%s\t%s\t%s\t%s\t%s\n' "$label" "$r" "$wall" "$maxrss" "$anon" "$(cat "$OUT/score.txt")" "$extra" "$cpu" >> "$ROWS"
        rm -f "$OUT/report.json"
    done
    rm -f "$outfile"
    return 0
}

PSOUT=$OUT/ps.las
ps_run() {  # LABEL ARGS...
    local label=$1; shift
    measure "$label" ps "$PSOUT" -- "$BIN" denoise "$base.las" -o "$PSOUT" "$@" --report "$OUT/report.json" -q
}

for v in ${VARIANTS//,/ }; do
    case $v in
        sor) ps_run "pointsieve sor" --method sor --k 16 --sigma 2 ;;
        sor64) ps_run "pointsieve sor 64MiB" --method sor --k 16 --sigma 2 --memory 64MiB ;;
        sor1) if [ "$LIKE_FOR_LIKE" = 1 ] && [ "$TOOLS" = all ]; then
                  ps_run "pointsieve sor 1 pass" --method sor --k 16 --sigma 2 --passes 1
              fi ;;
        shift) ps_run "pointsieve shift" --method shift ;;
        shift64) ps_run "pointsieve shift 64MiB" --method shift --memory 64MiB ;;
        paper) ps_run "pointsieve shift --threshold paper" --method shift --threshold paper ;;
        *) echo "unknown variant $v" >&2; exit 2 ;;
    esac
done

if [ "$TOOLS" = all ]; then
    measure "PCL pcl_outlier_removal" pcl "$OUT/pcl.pcd" -- \
        pcl_outlier_removal "$base.pcd" "$OUT/pcl.pcd" -method statistical -mean_k 16 -std_dev_mul 2
    measure "Open3D remove_statistical_outlier" o3d "$OUT/o3d_kept.npy" -- \
        "$PY" "$P/open3d_sor.py" "$base.las" "$OUT/o3d_kept.npy" --k 16 --sigma 2.0
    # CloudCompare writes <input>_SOR.ply beside its input (with -NO_TIMESTAMP), so it
    # gets its own folder with a link to the input.
    CCD=$OUT/cc; mkdir -p "$CCD"; ln -sf "$base.ply" "$CCD/in.ply"
    measure "CloudCompare -SOR" cc "$CCD/in_SOR.ply" -- \
        env QT_QPA_PLATFORM=offscreen CloudCompare -SILENT -NO_TIMESTAMP -C_EXPORT_FMT PLY \
        -PLY_EXPORT_FMT BINARY_LE -O "$CCD/in.ply" -SOR 16 2
    rm -rf "$CCD"
    # The floor (issue 15): nanoflann, the best C++ k-d tree, doing SOR's arithmetic with
    # no I/O beyond reading the LAS (one tree, k + 1 queries in Morton order on all
    # cores, mean/sigma threshold; benches/nanoflann_sor.cpp). It writes nothing:
    # "$OUT/nanoflann.none" stays absent, so there is no quality line.
    NF=$REPO/target/nanoflann_sor
    [ -x "$NF" ] || "$HERE/build_nanoflann.sh" "$NF" >&2
    measure "nanoflann SOR floor (C++, read + tree + queries)" floor "$OUT/nanoflann.none" -- "$NF" "$base.las" 16 2
fi

log ""
log "# load after: $(cut -d' ' -f1-3 /proc/loadavg)"
log ""
"$PY" "$P/summarize.py" "$ROWS" "$N"

if [ "$KEEP_DATA" != 1 ]; then
    rm -f "$base.las" "$base.pcd" "$base.ply" "$base.truth.npy"
fi
rm -rf "$OUT"
