#!/usr/bin/env bash
# Maps from XFeat keypoints vs the input model's COLMAP SIFT points, in one run on the same
# queries: `--triangulate xfeat` against `--triangulate colmap`, direct 2D-3D matcher unchanged.
#   bash bench/triangulation.sh [WORK_DIR [NAME='MAP BUILD ARGS' ...]]   (needs scripts/setup.sh --mapping)
#   default variants: colmap='--triangulate colmap' xfeat='--triangulate xfeat'; e.g. to compare
#   COLMAP's reprojection filter: bash bench/triangulation.sh W colmap='--triangulate colmap' \
#     x2='--triangulate xfeat --max-reproj-error 2' x4='--triangulate xfeat --max-reproj-error 4'
# - lund, 6-fold cross-validation: fold f holds out frames f+1, f+7, f+13, ... (every frame is a
#   query exactly once; its neighbours along the walk stay in the map, as in leave-one-out).
#   Folds 0, 2, 4 hold the odd frames: the CALIBRATION half (defaults are chosen there); folds
#   1, 3, 5 the even frames: the TEST half (figures are reported there).
# - herzjesus-p8 (../shared, metric LIDAR ground truth; development only, never copied here):
#   its 5-reference map and 3 day queries.
# Conditions: day and `--degrade dark`. Prints the table of bench/triangulation_table.py and the
# descriptor-refinement error of `sensloc bench calibrate` for both maps.
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-target/triangulation-bench}
shift || true
VARIANTS=("$@")
[ ${#VARIANTS[@]} -gt 0 ] || VARIANTS=("colmap=--triangulate colmap" "xfeat=--triangulate xfeat")
BIN=${SENSLOC_BIN:-target/release/sensloc}
[ -n "${SENSLOC_BIN:-}" ] || cargo build --release --quiet
LUND=${SENSLOC_LUND:-data/lund}
HJ=${SENSLOC_HERZJESUS:-../shared/data/herzjesus-p8}
ORIGIN=55.698166666666665,13.195388888888889,37.0
mkdir -p "$W"
export RUST_LOG=warn
build() {  # variant out args...
  local v=$1 out=$2; shift 2
  local t0=$(date +%s.%N)
  # shellcheck disable=SC2086  # the variant's flags are words
  "$BIN" map build ${v#*=} --out "$out" --seed 7 --no-progress "$@" > "$out.build.txt"
  python3 -c "import time; print(time.time() - $t0)" > "$out.build_s"
}
for f in 0 1 2 3 4 5; do
  d=$W/lund-f$f; mkdir -p "$d"
  seq $((f + 1)) 6 29 | xargs -I{} printf '%02d.jpg\n' {} > "$d/holdout.txt"
  "$BIN" map queries --colmap "$LUND/colmap" --images "$LUND/images" --names "$d/holdout.txt" --out "$d/queries" \
    --map-id lund --id-prefix lund/day --condition day --heading-sigma 10 --gravity-sigma 0.5 --default-gps-accuracy 10 --seed 7 2>/dev/null
  for v in "${VARIANTS[@]}"; do
    mode=${v%%=*}
    echo "== lund fold $f ($(tr '\n' ' ' < "$d/holdout.txt")): $mode (${v#*=})" >&2
    build "$v" "$d/$mode" --colmap "$LUND/colmap" --images "$LUND/images" --origin "$ORIGIN" --exclude "$d/holdout.txt" --id lund
    "$BIN" eval --map "$d/$mode" --queries "$d/queries/queries.jsonl" --degrade none,dark --seed 7 --json "$d/$mode.json" > /dev/null 2>&1
    "$BIN" bench calibrate --map "$d/$mode" --queries "$d/queries/queries.jsonl" --tau 0.05 --theta 0.005 2>/dev/null > "$d/$mode.calibrate.txt" || true
  done
done
if [ -d "$HJ" ]; then
  o=$(python3 -c "import json; d=json.load(open('$HJ/map/origin.json')); print(f\"{d['latitude']},{d['longitude']},{d['altitude']}\")")
  for v in "${VARIANTS[@]}"; do
    mode=${v%%=*}
    echo "== herzjesus-p8: $mode" >&2
    build "$v" "$W/herzjesus-$mode" --colmap "$HJ/map/colmap" --images "$HJ/map/images" --origin "$o" --id herzjesus
    "$BIN" eval --map "$W/herzjesus-$mode" --queries "$HJ/queries.jsonl" --degrade none,dark --seed 7 --json "$W/herzjesus-$mode.json" > /dev/null 2>&1
    "$BIN" bench calibrate --map "$W/herzjesus-$mode" --queries "$HJ/queries.jsonl" --tau 0.05 --theta 0.005 2>/dev/null > "$W/herzjesus-$mode.calibrate.txt" || true
  done
else
  echo "($HJ not present: herzjesus-p8 skipped)" >&2
fi
python3 bench/triangulation_table.py "$W" "${VARIANTS[@]%%=*}"
