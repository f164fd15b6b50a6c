#!/usr/bin/env bash
# Sequence localization on the development benchmark: the lund walk, each frame localized alone
# against the fold map that leaves it out (bench/devset.sh builds them) and fused over a window
# of the frames before it through simulated VIO, under day, `dark` and `night`.
#   bash bench/sequence.sh [WORK_DIR]     (WORK_DIR of bench/devset.sh, default target/devset)
#   env: PIPELINE=file.json (sensloc eval --pipeline), TAG=name, VIO="--vio-drift 0.01 ..."
#        NIGHT_SEEDS="8 9": the walks again at night with these seeds of the degradation (and of
#        the simulated VIO), each its own record
# - CALIBRATION: the odd frames (folds 0, 2, 4) as one walk, a frame every ~12 m (8 s);
# - TEST: the even frames (folds 1, 3, 5), the same way;
# - herzjesus-p8 (../shared, development only): its 3 day queries by position, TEST only.
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-target/devset}
BIN=${SENSLOC_BIN:-target/release/sensloc}
[ -n "${SENSLOC_BIN:-}" ] || cargo build --release --quiet
HJ=${SENSLOC_HERZJESUS:-../shared/data/herzjesus-p8}
MS=${MAP_SIDE:-640}; QS=${QUERY_SIDE:-800}
NIGHT_SEEDS=${NIGHT_SEEDS-8 9}
PIPE=()
[ -z "${PIPELINE:-}" ] || PIPE=(--pipeline "$PIPELINE")
read -r -a VIO_ARGS <<< "${VIO:-}"
export RUST_LOG=warn
half() {  # name folds...
  local name=$1; shift
  local first=$1; shift
  local parts=()
  for f in "$@"; do parts+=(--sequence-part "$W/lund-f$f/map-colmap-$MS,$W/lund-f$f/queries/queries.jsonl"); done
  echo "== $(date +%T) lund $name (folds $first $*)" >&2
  run() {  # degradations seed json
    "$BIN" eval --sequence --map "$W/lund-f$first/map-colmap-$MS" --queries "$W/lund-f$first/queries/queries.jsonl" "${parts[@]}" \
      --degrade "$1" --seed "$2" --long-side "$QS" --frame-interval-s 8 "${VIO_ARGS[@]}" "${PIPE[@]}" --json "$3"
  }
  run none,dark,night 7 "$W/sequence-$name${TAG:-}.json"
  for seed in $NIGHT_SEEDS; do
    echo "== $(date +%T) lund $name at night, seed $seed" >&2
    run night "$seed" "$W/sequence-$name${TAG:-}-night-s$seed.json"
  done
}
for f in 0 1 2 3 4 5; do
  [ -f "$W/lund-f$f/map-colmap-$MS/manifest.json" ] || { echo "no $W/lund-f$f/map-colmap-$MS: run bench/devset.sh $W first" >&2; exit 1; }
done
half calibration 0 2 4
half test 1 3 5
if [ -f "$W/herzjesus/map-colmap-$MS/manifest.json" ]; then
  echo "== $(date +%T) herzjesus-p8 by position" >&2
  "$BIN" eval --sequence --order position --map "$W/herzjesus/map-colmap-$MS" --queries "$HJ/queries.jsonl" \
    --degrade none,dark,night --seed 7 --long-side "$QS" --frame-interval-s 4 "${VIO_ARGS[@]}" "${PIPE[@]}" \
    --json "$W/sequence-herzjesus${TAG:-}.json"
else
  echo "(no herzjesus map in $W: skipped)" >&2
fi
