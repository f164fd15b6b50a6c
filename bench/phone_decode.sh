#!/usr/bin/env bash
# Decoding phone-size JPEGs at reduced scale (inside the DCT) against a full decode.
#   bash bench/phone_decode.sh [WORK_DIR]     env: REPEATS=8, HEADROOMS="0 1 2", SENSLOC_BIN,
#   SPEED_SETS="demo-4x berlin" (empty: accuracy only)
# 1. Speed: `sensloc bench localize` on the demo map with its five queries at 4x (4096x3072, a
#    12 MP frame) and with the three real 3264x2448 Berlin photos (decode only: the map does not
#    cover them), for each `decode_headroom` (0 = full decode), interleaved over two rounds.
# 2. Accuracy: the development benchmark's lund folds (bench/devset.sh's maps, in DEVSET,
#    default target/devset2), every query degraded (day / dark / night, seed 7) at its own size
#    and then enlarged 4x, direct matcher; calibration = odd frames (folds 0, 2, 4), test = even
#    frames (folds 1, 3, 5).
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-target/phone-decode}
DEVSET=${DEVSET:-target/devset2}
HEADROOMS=${HEADROOMS:-0 1 2}
BIN=${SENSLOC_BIN:-target/release/sensloc}
[ -n "${SENSLOC_BIN:-}" ] || cargo build --release --quiet
PY=python3; [ -x .venv/bin/python ] && PY=.venv/bin/python
mkdir -p "$W"
"$PY" bench/phone_decode.py maps/lund/queries/queries.jsonl "$W/demo-4x"
"$PY" bench/phone_decode.py --berlin "$W/berlin"
for h in $HEADROOMS; do echo "{\"decode_headroom\": $h}" > "$W/headroom-$h.json"; done
export RUST_LOG=warn
for set in ${SPEED_SETS-demo-4x berlin}; do
  for round in 1 2; do
    for h in $HEADROOMS; do
      echo "== $(date +%T) $set, headroom $h, round $round" >&2
      "$BIN" bench localize --map maps/lund --queries "$W/$set/queries.jsonl" --repeats "${REPEATS:-8}" --pipeline "$W/headroom-$h.json" > "$W/$set-h$h-$round.txt"
      grep -E "^\| (decode|preprocess|inference|total) " "$W/$set-h$h-$round.txt" | sed "s/^/$set headroom $h round $round /"
    done
  done
done
[ ! -f "$W/demo-4x-h0-1.txt" ] || sed -n 3p "$W/demo-4x-h0-1.txt"
for f in 0 1 2 3 4 5; do
  map=$DEVSET/lund-f$f/map-colmap-640
  [ -f "$map/manifest.json" ] || { echo "no $map: run bench/devset.sh $DEVSET first" >&2; exit 1; }
  # Degraded at the frames' own size (as bench/devset.sh), then enlarged 4x.
  [ -f "$W/lund-f$f/deg/night/queries.jsonl" ] || "$BIN" eval --map "$map" --queries "$DEVSET/lund-f$f/queries/queries.jsonl" \
    --degrade none,dark,night --seed 7 --export-degraded "$W/lund-f$f/deg" > /dev/null 2>&1
  for c in none dark night; do
    [ -f "$W/lund-f$f/$c/queries.jsonl" ] || "$PY" bench/phone_decode.py "$W/lund-f$f/deg/$c/queries.jsonl" "$W/lund-f$f/$c" 2>/dev/null
  done
  for h in $HEADROOMS; do
    echo "== $(date +%T) lund fold $f at 4x, headroom $h" >&2
    for c in none dark night; do
      "$BIN" eval --map "$map" --queries "$W/lund-f$f/$c/queries.jsonl" --matcher direct \
        --pipeline "$W/headroom-$h.json" --json "$W/lund-f$f/eval-$c-h$h.json" > /dev/null
    done
  done
done
"$PY" - "$W" $HEADROOMS <<'PY'
import json, sys
w, heads = sys.argv[1], sys.argv[2:]
bins = [(0.25, 2), (0.5, 5), (1, 10)]
print("| split | condition | " + " | ".join(f"headroom {h}" + (" (full decode)" if h == "0" else "") for h in heads) + " |")
print("|---|---|" + "---|" * len(heads))
for split, folds in [("calibration", [0, 2, 4]), ("test", [1, 3, 5])]:
    for cond in ["day", "day-dark", "day-night"]:
        cells = []
        for h in heads:
            c = {"day": "none", "day-dark": "dark", "day-night": "night"}[cond]
            qs = [q for f in folds for q in json.load(open(f"{w}/lund-f{f}/eval-{c}-h{h}.json"))["queries"]]
            ok = lambda t, r: sum(q["status"] == "LOCALIZED" and q["t_err_m"] <= t and q["r_err_deg"] <= r for q in qs)
            med = sorted(q["t_err_m"] for q in qs if q["t_err_m"] is not None)
            cells.append("/".join(f"{100 * ok(t, r) / len(qs):.0f}" for t, r in bins) + (f", median {100 * med[len(med) // 2]:.1f} cm" if med else ""))
        print(f"| {split} | {cond} | " + " | ".join(cells) + " |")
PY
