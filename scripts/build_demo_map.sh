#!/usr/bin/env bash
# Rebuilds the embedded demo map maps/lund/ from data/lund (SENSLOC_LUND overrides), bit for bit.
#   bash scripts/build_demo_map.sh            (needs the ONNX Runtime from scripts/setup.sh)
# Env: SENSLOC_LUND (source folder, default data/lund), SENSLOC_BIN (a built sensloc; default: build one).
# Frames 03 09 15 21 27 are held out as queries (maps/lund/queries/) and never enter the map.
set -euo pipefail
cd "$(dirname "$0")/.."
SRC=${SENSLOC_LUND:-data/lund}
OUT=maps/lund
ORIGIN=55.698166666666665,13.195388888888889,37.0   # GPS of 01.jpg: the frame of the COLMAP model
SEED=7

if [ -n "${SENSLOC_BIN:-}" ]; then BIN=$SENSLOC_BIN   # a sensloc already built from this tree
else cargo build --release --quiet; BIN=${CARGO_TARGET_DIR:-target}/release/sensloc; fi
mkdir -p "$OUT/queries"
printf '%s\n' '# Held-out demo queries (never in the map)' 03.jpg 09.jpg 15.jpg 21.jpg 27.jpg > "$OUT/queries/holdout.txt"

RUST_LOG=warn "$BIN" map build --colmap "$SRC/colmap" --images "$SRC/images" \
  --origin "$ORIGIN" --exclude "$OUT/queries/holdout.txt" --name lund --out "$OUT" --seed "$SEED" --no-progress

RUST_LOG=warn "$BIN" map queries --colmap "$SRC/colmap" --images "$SRC/images" \
  --names "$OUT/queries/holdout.txt" --out "$OUT/queries" --map-id lund --id-prefix lund/day \
  --condition day --heading-sigma 10 --gravity-sigma 0.5 --default-gps-accuracy 10 --seed "$SEED"

install -m 0644 "$SRC/LICENSE" "$OUT/LICENSE"
install -m 0644 "$SRC/LICENSE" "$OUT/queries/LICENSE"
"$BIN" map plot "$OUT" --out "$OUT/map.png" --size 1200 2>/dev/null
"$BIN" map inspect "$OUT" 2>/dev/null
