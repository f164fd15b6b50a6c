#!/usr/bin/env bash
# Resident memory of `sensloc serve` (Linux /proc): after start-up + warm-up, and its peak (VmHWM)
# after ROUNDS rounds of the demo queries sent CONCURRENCY at a time over HTTP multipart.
# The figures size the Kubernetes requests/limits (deploy/README.md, "Memory").
#   bash scripts/measure_serve_memory.sh [MAPS_DIR] [ROUNDS] [CONCURRENCY]
# Env: SENSLOC_BIN (default target/release/sensloc), PORT (default 18080), QUERIES (queries.jsonl),
#      SERVE_ARGS (extra `sensloc serve` flags, e.g. "--max-in-flight 8").
set -euo pipefail
cd "$(dirname "$0")/.."
MAPS=${1:-maps/lund}
ROUNDS=${2:-4}
CONC=${3:-4}
BIN=${SENSLOC_BIN:-target/release/sensloc}
PORT=${PORT:-18080}
QUERIES=${QUERIES:-maps/lund/queries/queries.jsonl}
command -v curl >/dev/null && command -v jq >/dev/null || { echo "needs curl and jq" >&2; exit 2; }
[ -x "$BIN" ] || { echo "no executable $BIN (cargo build --release --locked)" >&2; exit 2; }

log=$(mktemp); tmp=$(mktemp -d)
# shellcheck disable=SC2086
"$BIN" serve --maps "$MAPS" ${SERVE_ARGS:-} --http-addr "127.0.0.1:$PORT" --grpc-addr "127.0.0.1:$((PORT + 1))" >"$log" 2>&1 &
pid=$!
trap 'kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; rm -rf "$log" "$tmp"' EXIT
status_kib() { awk -v k="$1:" '$1 == k {print $2}' "/proc/$pid/status"; }
for _ in $(seq 1 600); do
  grep -q "sensloc ready" "$log" && break
  kill -0 "$pid" 2>/dev/null || { cat "$log" >&2; exit 1; }
  sleep 0.2
done
grep -q "sensloc ready" "$log" || { echo "not ready after 120 s" >&2; exit 1; }
ready_rss=$(status_kib VmRSS); ready_hwm=$(status_kib VmHWM)

# One metadata file + image per query line.
dir=$(dirname "$QUERIES"); n=0
while IFS= read -r line; do
  [ -n "$line" ] || continue
  printf '%s' "$line" | jq -c .request >"$tmp/meta$n.json"
  printf '%s/%s\n' "$dir" "$(printf '%s' "$line" | jq -r .image)" >"$tmp/img$n"
  n=$((n + 1))
done <"$QUERIES"
codes="$tmp/codes"; : >"$codes"
for _ in $(seq 1 "$ROUNDS"); do
  for i in $(seq 0 $((n - 1))); do
    curl -s -o /dev/null -w '%{http_code}\n' -F "image=@$(cat "$tmp/img$i")" -F "metadata=@$tmp/meta$i.json" \
      "http://127.0.0.1:$PORT/v1/localize" >>"$codes" &
    while [ "$(jobs -rp | wc -l)" -gt "$CONC" ]; do sleep 0.02; done   # the server is one job
  done
done
while [ "$(jobs -rp | wc -l)" -gt 1 ]; do sleep 0.05; done
after_rss=$(status_kib VmRSS); after_hwm=$(status_kib VmHWM)
maps_kib=$(du -sk "$MAPS" | awk '{print $1}')
echo "maps=$MAPS (on disk ${maps_kib} KiB) serve_args=[${SERVE_ARGS:-}] rounds=$ROUNDS concurrency=$CONC requests=$(wc -l <"$codes") codes: $(sort "$codes" | uniq -c | awk '{printf "%s×%s ", $2, $1}')"
echo "after warm-up:   VmRSS=${ready_rss} KiB VmHWM=${ready_hwm} KiB"
echo "after queries:   VmRSS=${after_rss} KiB VmHWM=${after_hwm} KiB"
