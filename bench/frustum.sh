#!/usr/bin/env bash
# The prior-frustum pruning on the development benchmark: the sub-map's size, the matching time
# and the recall with the pruning (the default, 3σ) and without it, with every query's GPS
# accuracy set to 10 m and to 3 m (the lund queries carry their EXIF 5 m, two of them the 10 m
# default). Needs the maps and queries of bench/devset.sh in WORK_DIR.
#   bash bench/frustum.sh [WORK_DIR]      env: MATCHERS="direct auto" GPS_SIGMAS="10 3"
# Calibration = lund folds 0, 2, 4 (odd frames); test = folds 1, 3, 5 (even frames); herzjesus-p8
# (when its map is there) is test only.
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-target/devset}
BIN=${SENSLOC_BIN:-target/release/sensloc}
MATCHERS=${MATCHERS:-direct auto}
GPS_SIGMAS=${GPS_SIGMAS:-10 3}
export RUST_LOG=warn
for d in "$W"/lund-f[0-5] "$W"/herzjesus; do
  map=$(ls -d "$d"/map-colmap-640 2>/dev/null) || continue
  src=$d/queries/queries.jsonl
  [ -f "$src" ] || src=../shared/data/herzjesus-p8/queries.jsonl
  [ -f "$src" ] || continue
  for s in $GPS_SIGMAS; do
    # Beside the source, so that the images' relative paths still resolve.
    q=$(dirname "$src")/queries-gps$s.jsonl
    if [ ! -w "$(dirname "$src")" ]; then  # ../shared is read-only: absolute image paths
      q=$d/queries-gps$s.jsonl
      sed "s#\"image\": *\"#\"image\": \"$(cd "$(dirname "$src")" && pwd)/#" "$src" > "$q.tmp"
    else
      cp "$src" "$q.tmp"
    fi
    python3 -c "
import json, sys
for l in open(sys.argv[1]):
    d = json.loads(l)
    if 'gps' in d['request']:
        d['request']['gps']['horizontal_accuracy_m'] = float(sys.argv[2])
    print(json.dumps(d))" "$q.tmp" "$s" > "$q"; rm "$q.tmp"
    for m in $MATCHERS; do
      for p in on off; do
        out=$d/frustum-gps$s-$p.$m.json
        pipe=(); [ $p = off ] && pipe=(--pipeline bench/devset/no-frustum.json)
        echo "== $(date +%T) $d GPS σ $s m, pruning $p, $m" >&2
        "$BIN" eval --map "$map" --queries "$q" --degrade none,dark,night --seed 7 --matcher "$m" --long-side 800 \
          "${pipe[@]}" --json "$out" > /dev/null 2> "$out.log" || { echo "eval failed: $out.log" >&2; tail -5 "$out.log" >&2; exit 1; }
      done
    done
  done
done
python3 - "$W" "$GPS_SIGMAS" "$MATCHERS" <<'PY'
import glob, json, statistics, sys
W, sigmas, matchers = sys.argv[1], sys.argv[2].split(), sys.argv[3].split()
SPLITS = {"calibration": "lund-f[024]", "test": "lund-f[135]", "herzjesus": "herzjesus"}
COND = {"day": "day", "day-dark": "dark", "day-night": "night"}
def recs(split, s, p, m):
    out = []
    for f in sorted(glob.glob(f"{W}/{SPLITS[split]}/frustum-gps{s}-{p}.{m}.json")):
        out += json.load(open(f))["queries"]
    return out
def recall(rs):
    ok = lambda r, t, a: r["status"] == "LOCALIZED" and r["t_err_m"] is not None and r["t_err_m"] <= t and r["r_err_deg"] <= a
    return "/".join(f"{100 * sum(ok(r, t, a) for r in rs) / max(len(rs), 1):.0f}" for t, a in [(0.25, 2), (0.5, 5), (1, 10)])
print("| split | GPS σ | matcher | condition | recall off → on | sub-map points off → on (mean) | pruned | matching p50 ms off → on |")
print("|---|---|---|---|---|---|---|---|")
for split in SPLITS:
    for s in sigmas:
        for m in matchers:
            off, on = recs(split, s, "off", m), recs(split, s, "on", m)
            if not on:
                continue
            for c, name in COND.items():
                a, b = [r for r in off if r["condition"] == c], [r for r in on if r["condition"] == c]
                if not b:
                    continue
                pts = lambda rs: statistics.mean(r["num_submap_points"] for r in rs)
                pruned = sum(r["num_pruned_points"] for r in b) / max(sum(r["num_pruned_points"] + r["num_submap_points"] for r in b), 1)
                ms = lambda rs: statistics.median(r["timing_ms"].get("matching", 0) for r in rs)
                print(f"| {split} | {s} m | {m} | {name} | {recall(a)} → {recall(b)} | {pts(a):.0f} → {pts(b):.0f} | {100 * pruned:.0f} % | {ms(a):.1f} → {ms(b):.1f} |")
PY
