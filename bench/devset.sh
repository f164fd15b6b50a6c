#!/usr/bin/env bash
# The development benchmark: every matcher under day, `dark` and `night`, on scenes with ground
# truth, split into a calibration half (defaults are chosen there) and a test half (figures are
# reported there). Prints the tables of bench/devset_table.py.
#   bash bench/devset.sh [WORK_DIR]
#   env: SIDES="640:800"  map long side:query long side pairs, each a full run (the resolution
#        study varies both together: SIDES="640:640 800:800 1024:1024 1280:1280")
#        MATCHERS="direct lighterglue auto"   TRIANGULATE=colmap (or xfeat)
#        PIPELINE=file.json  pipeline settings for `sensloc eval --pipeline`, TAG=name for its records
#        BUILD_ARGS="--pair-matcher lighterglue" extra `map build` flags, MAPTAG=-glue naming those maps
#        NIGHT_SEEDS="8 9"  more seeds of the night degradation (its light pools, noise and blur
#        are drawn per seed), pooled into the night rows: 15 calibration frames are too few to tell
# - lund, 6-fold: fold f holds out frames f+1, f+7, f+13, ... and localizes each against a map
#   built without it (and without the other held-out frames; its neighbours along the walk stay
#   in the map, as in leave-one-out). Folds 0, 2, 4 hold the odd frames: the CALIBRATION half;
#   folds 1, 3, 5 the even frames: the TEST half.
# - herzjesus-p8 (../shared, metric LIDAR ground truth; development only, never copied into the
#   project): its 5-reference map and 3 day queries; TEST only.
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-target/devset}
SIDES=${SIDES:-640:800}
MATCHERS=${MATCHERS:-direct lighterglue auto}
TRIANGULATE=${TRIANGULATE:-colmap}
NIGHT_SEEDS=${NIGHT_SEEDS-8 9}
BIN=${SENSLOC_BIN:-target/release/sensloc}
[ -n "${SENSLOC_BIN:-}" ] || cargo build --release --quiet
LUND=${SENSLOC_LUND:-data/lund}
HJ=${SENSLOC_HERZJESUS:-../shared/data/herzjesus-p8}
ORIGIN=55.698166666666665,13.195388888888889,37.0
PIPE=()
[ -z "${PIPELINE:-}" ] || PIPE=(--pipeline "$PIPELINE")
mkdir -p "$W"
export RUST_LOG=warn
eval_one() {  # map queries matcher query_side degradations seed out_prefix
  "$BIN" eval --map "$1" --queries "$2" --degrade "$5" --seed "$6" --matcher "$3" --long-side "$4" \
    "${PIPE[@]}" --json "$7.json" > /dev/null 2> "$7.log" || { echo "eval failed: $7.log" >&2; tail -5 "$7.log" >&2; exit 1; }
}
evaluate() {  # map queries out_prefix query_side
  local m seed
  for m in $MATCHERS; do
    eval_one "$1" "$2" "$m" "$4" none,dark,night 7 "$3.$m"
    for seed in $NIGHT_SEEDS; do
      eval_one "$1" "$2" "$m" "$4" night "$seed" "$3.$m.night-s$seed"
    done
  done
}
for s in $SIDES; do
  ms=${s%%:*}; qs=${s##*:}
  for f in 0 1 2 3 4 5; do
    d=$W/lund-f$f; mkdir -p "$d"
    seq $((f + 1)) 6 29 | xargs -I{} printf '%02d.jpg\n' {} > "$d/holdout.txt"
    [ -f "$d/queries/queries.jsonl" ] || "$BIN" map queries --colmap "$LUND/colmap" --images "$LUND/images" --names "$d/holdout.txt" --out "$d/queries" \
      --map-id lund --id-prefix lund/day --condition day --heading-sigma 10 --gravity-sigma 0.5 --default-gps-accuracy 10 --seed 7 2>/dev/null
    map=$d/map-$TRIANGULATE${MAPTAG:-}-$ms
    echo "== $(date +%T) lund fold $f ($(tr '\n' ' ' < "$d/holdout.txt")), map $ms px ($TRIANGULATE), query $qs px" >&2
    [ -f "$map/manifest.json" ] || "$BIN" map build --triangulate "$TRIANGULATE" --colmap "$LUND/colmap" --images "$LUND/images" --origin "$ORIGIN" \
      --exclude "$d/holdout.txt" --id lund --out "$map" --long-side "$ms" --seed 7 --no-progress ${BUILD_ARGS:-} > "$map.build.txt"
    evaluate "$map" "$d/queries/queries.jsonl" "$d/eval-$TRIANGULATE-$ms-$qs${MAPTAG:-}${TAG:-}" "$qs"
  done
  if [ -d "$HJ" ]; then
    o=$(python3 -c "import json; d=json.load(open('$HJ/map/origin.json')); print(f\"{d['latitude']},{d['longitude']},{d['altitude']}\")")
    map=$W/herzjesus/map-$TRIANGULATE${MAPTAG:-}-$ms; mkdir -p "$W/herzjesus"
    echo "== $(date +%T) herzjesus-p8, map $ms px, query $qs px" >&2
    [ -f "$map/manifest.json" ] || "$BIN" map build --triangulate "$TRIANGULATE" --colmap "$HJ/map/colmap" --images "$HJ/map/images" --origin "$o" \
      --id herzjesus --out "$map" --long-side "$ms" --seed 7 --no-progress ${BUILD_ARGS:-} > "$map.build.txt"
    evaluate "$map" "$HJ/queries.jsonl" "$W/herzjesus/eval-$TRIANGULATE-$ms-$qs${MAPTAG:-}${TAG:-}" "$qs"
  else
    echo "($HJ not present: herzjesus-p8 skipped)" >&2
  fi
done
python3 bench/devset_table.py "$W"
