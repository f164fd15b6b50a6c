#!/usr/bin/env bash
# The direct matcher's kernels on every SIMD path this CPU can run, on real XFeat descriptors
# (lund frame 11's 4800 cells against the most reliable cells of its neighbours), then the
# matching time as the sub-map grows. Prints markdown tables; one run, so the ratios are fair.
#   bash bench/matching_paths.sh [WORK_DIR]       (needs .venv from scripts/setup.sh --dev)
#   env: CAPS="native avx2-vnni avx2 baseline"  SIZES="2000 8000 16000 32000"  REPEATS=30
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-target/matching-paths}
CAPS=${CAPS:-native avx2-vnni avx2 baseline}
SIZES=${SIZES:-2000 8000 16000 32000}
REPEATS=${REPEATS:-30}
BIN=${SENSLOC_BIN:-target/release/sensloc}
[ -n "${SENSLOC_BIN:-}" ] || cargo build --release --quiet
mkdir -p "$W"
[ -f "$W/points.f32" ] || .venv/bin/python scripts/matching_real_descriptors.py "$W" 10 32000 >&2
for n in $SIZES; do head -c $((n * 256)) "$W/points.f32" > "$W/points-$n.f32"; done
run() {  # cap product points_file -> "kernel|min|p50|p90|product p50|agree all|agree confident"
  "$BIN" bench matching --simd "$1" --product "$2" --repeats "$REPEATS" --query-f32 "$W/query.f32" --points-f32 "$3" 2>&1 | python3 -c '
import re, sys
t = sys.stdin.read()
g = lambda p: (re.search(p, t) or [None, "-"])[1]
print("|".join([g(r"product=(.*)"), g(r"time ms: min ([\d.]+)"), g(r"p50 ([\d.]+)"), g(r"p90 ([\d.]+)"), g(r"product alone ms: min [\d.]+  p50 ([\d.]+)"),
                g(r"all mutual nearest neighbours: .*\(([\d.]+ %)\)"), g(r"confidence >= threshold: .*\(([\d.]+ %)\)")]))'
}
echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs); $(nproc) cores; load average $(cut -d' ' -f1-3 /proc/loadavg)"
echo
echo "4800 cells x 8000 points (real descriptors), 2 threads; agreement = share of the f32 product's pairs found"
echo
echo "| SIMD cap | kernel | min ms | p50 ms | p90 ms | product alone p50 ms | agreement, all MNN | agreement, confidence ≥ θ |"
echo "|---|---|---|---|---|---|---|---|"
for c in $CAPS; do
  for p in int8 f32; do
    # Below AVX2 there is no int8 kernel: the int8 row would repeat the f32 one.
    [ "$c:$p" != "baseline:int8" ] || continue
    IFS="|" read -r k mn a b d e f <<< "$(run "$c" "$p" "$W/points-8000.f32")"
    echo "| $c | $k | $mn | $a | $b | $d | $e | $f |"
  done
done
echo
echo "Matching time against the sub-map size (4800 cells, default product on each cap; min / p50 ms)"
echo
echo "| points | $(echo $CAPS | sed 's/ / | /g') |"
echo "|---|$(for c in $CAPS; do printf -- '---|'; done)"
for n in $SIZES; do
  row="| $n |"
  for c in $CAPS; do IFS='|' read -r k mn a b d e f <<< "$(run "$c" int8 "$W/points-$n.f32")"; row="$row $mn / $a |"; done
  echo "$row"
done
