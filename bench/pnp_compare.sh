#!/usr/bin/env bash
# Generates the standard PnP problem set, runs the peers (bench_peers.py: PoseLib with
# min_iterations=0 and with its defaults, pycolmap, OpenCV USAC) and `sensloc bench pnp` on it,
# and writes the side-by-side table to bench/pnp_results.md.
#
# Needs the optional peer benchmark (gen_pnp.py, bench_peers.py), which is not part of the
# project: it lives in ../shared/bench/pnp on the development machines; exits 2 when absent.
# Environment: SHARED (folder with gen_pnp.py and bench_peers.py, default ../shared/bench/pnp),
# PY (Python with poselib/pycolmap/opencv, default .venv/bin/python), REPEATS (default 3),
# SKIP_PEERS=1 to reuse bench/out/peers/peers.csv from an earlier run.
set -euo pipefail
cd "$(dirname "$0")/.."
SHARED=${SHARED:-../shared/bench/pnp}
PY=${PY:-.venv/bin/python}
REPEATS=${REPEATS:-3}
OUT=bench/out
DATA=$OUT/pnp_std
need() { # file: the peer benchmark's script, or a clear exit
  [ -f "$SHARED/$1" ] && return
  echo "bench/pnp_compare.sh: needs $SHARED/$1 (optional peer benchmark, not part of the project); not present" >&2
  echo "  set SHARED=<folder with gen_pnp.py and bench_peers.py>, or reuse bench/out (SKIP_PEERS=1 with $DATA and $OUT/peers/peers.csv)" >&2
  exit 2
}
[ -f "$DATA/manifest.json" ] || need gen_pnp.py
[ "${SKIP_PEERS:-0}" = 1 ] || need bench_peers.py
mkdir -p "$OUT/peers"
LOAD_BEFORE=$(cut -d' ' -f1-3 /proc/loadavg)

if [ ! -f "$DATA/manifest.json" ]; then
  python3 "$SHARED/gen_pnp.py" --out "$DATA"
fi
if [ "${SKIP_PEERS:-0}" != 1 ]; then
  "$PY" "$SHARED/bench_peers.py" --data "$DATA" --repeats "$REPEATS" \
    --methods poselib_min0,poselib,pycolmap,cv2_usac \
    --out-csv "$OUT/peers/peers.csv" --out-md "$OUT/peers/peers.md" > "$OUT/peers/log.txt"
fi
cargo build --release --quiet
"${CARGO_TARGET_DIR:-target}/release/sensloc" bench pnp --problems "$DATA" --mode all --repeats "$REPEATS" \
  --json "$OUT/sensloc_pnp.json" > "$OUT/sensloc_pnp.md"
LOAD_AFTER=$(cut -d' ' -f1-3 /proc/loadavg)
NOTES="Machine: $(nproc) cores, $(uname -m), $(date -u +%Y-%m-%dT%H:%MZ), load average before/after: ${LOAD_BEFORE} / ${LOAD_AFTER}; sensloc $(git rev-parse --short HEAD); peers from bench_peers.py (poselib $("$PY" -c 'import poselib; print(poselib.__version__)'), opencv $("$PY" -c 'import cv2; print(cv2.__version__)')). Peers run first, then sensloc, one after the other on the same machine; on a shared machine the load can differ between the two runs, so ratios carry that noise. sensloc's dynamic trial count uses the textbook bound (dyn_trials_mult = 1 at confidence 0.9999, no minimum); PoseLib multiplies it by 3."
"$PY" bench/pnp_compare.py --peers "$OUT/peers/peers.csv" --ours "$OUT/sensloc_pnp.json" --notes "$NOTES" \
  | tee bench/pnp_results.md
