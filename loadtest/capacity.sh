#!/usr/bin/env bash
# Capacity of `sensloc serve` on this machine against the demo map, printed as Markdown
# (docs/capacity.md holds one run). Rerunnable; about 4–5 minutes after the release build.
#
#   bash loadtest/capacity.sh            # Markdown on stdout, JSON of every run in target/capacity/
#   SLO_MS=400 STEP_S=8 RUN_S=20 bash loadtest/capacity.sh
#
# 1. ramp (open loop, +RAMP_STEP q/s every STEP_S s) until p99 > SLO_MS or errors > 1 % twice in
#    a row at one rate: capacity C;
# 2. open loop at 0.5 C and 0.8 C;
# 3. 2 C with the default admission limit (CPUs + 1), and with the old limit (32) for comparison: share of
#    429s, their latency, the accepted p99, the server's peak RSS (VmHWM);
# 4. gRPC at 0.8 C beside HTTP at 0.8 C;
# 5. bursty clients: a closed loop of 4 and of 16 (each waits for its answer, and out a 429's
#    Retry-After), with the admission queue (default) and with the hard cut (--max-queue-wait-ms 0).
set -euo pipefail
cd "$(dirname "$0")/.."
SLO_MS=${SLO_MS:-400}
STEP_S=${STEP_S:-10}
RUN_S=${RUN_S:-20}
RAMP_START=${RAMP_START:-2}
RAMP_STEP=${RAMP_STEP:-1}
OLD_MAX_IN_FLIGHT=${OLD_MAX_IN_FLIGHT:-32}
HTTP_PORT=${HTTP_PORT:-18080}
GRPC_PORT=${GRPC_PORT:-18051}
OUT=${OUT:-target/capacity}
mkdir -p "$OUT"

cargo build --release --locked -q -p sensloc -p sensloc-loadtest >&2
SRV=target/release/sensloc
LT=target/release/sensloc-loadtest
Q=maps/lund/queries/queries.jsonl
HTTP=http://127.0.0.1:$HTTP_PORT
GRPC=grpc://127.0.0.1:$GRPC_PORT
SRV_PID=

stop_server() {
  if [[ -n "$SRV_PID" ]] && kill -0 "$SRV_PID" 2>/dev/null; then
    kill -TERM "$SRV_PID"
    wait "$SRV_PID" || true
  fi
  SRV_PID=
}
trap stop_server EXIT

start_server() { # extra `sensloc serve` flags
  stop_server
  "$SRV" serve --maps maps --http-addr "127.0.0.1:$HTTP_PORT" --grpc-addr "127.0.0.1:$GRPC_PORT" "$@" >"$OUT/server.log" 2>&1 &
  SRV_PID=$!
  for _ in $(seq 1 240); do
    if curl -sf "$HTTP/readyz" >/dev/null 2>&1; then return 0; fi
    kill -0 "$SRV_PID" 2>/dev/null || { cat "$OUT/server.log" >&2; echo "the server exited" >&2; exit 1; }
    sleep 0.5
  done
  echo "the server was not ready after 120 s" >&2
  exit 1
}

hwm_mib() { awk '/VmHWM/ {printf "%.0f", $2 / 1024}' "/proc/$SRV_PID/status"; }

run() { # name, then sensloc-loadtest flags
  local name=$1
  shift
  "$LT" --queries "$Q" --json "$OUT/$name.json" "$@" >"$OUT/$name.md"
  echo "$name: $(jq -r '"\(.achieved_rate|.*100|round/100) q/s, p99 \(.latency_ms.p99) ms, 2xx \(.counts["2xx"]) 429 \(.counts["429"])"' "$OUT/$name.json")" >&2
}

rate_of() { awk -v c="$1" -v f="$2" 'BEGIN {printf "%.2f", c * f}'; }

LOAD_BEFORE=$(cut -d' ' -f1-3 /proc/loadavg)
start_server
HWM_IDLE=$(hwm_mib)

# 1. Capacity.
run ramp --target "$HTTP" --ramp --ramp-start "$RAMP_START" --ramp-step "$RAMP_STEP" --duration "$STEP_S" --slo-ms "$SLO_MS"
CAP=$(jq -r '.capacity_rate // empty' "$OUT/ramp.json")
if [[ -z "$CAP" ]]; then
  echo "no ramp step met p99 <= $SLO_MS ms; using the first step's rate" >&2
  CAP=$RAMP_START
fi
# 2. Below capacity.
run half --target "$HTTP" --rate "$(rate_of "$CAP" 0.5)" --duration "$RUN_S"
run eighty --target "$HTTP" --rate "$(rate_of "$CAP" 0.8)" --duration "$RUN_S"
# 4. gRPC at the same rate.
run grpc_eighty --target "$GRPC" --rate "$(rate_of "$CAP" 0.8)" --duration "$RUN_S"
# 3. Overload, default admission.
run double --target "$HTTP" --rate "$(rate_of "$CAP" 2)" --duration "$RUN_S"
HWM_DOUBLE=$(hwm_mib)
# 5. Closed loops.
run closed4 --target "$HTTP" --mode closed --concurrency 4 --duration "$RUN_S"
run closed16 --target "$HTTP" --mode closed --concurrency 16 --duration "$RUN_S"
start_server --max-queue-wait-ms 0
run closed4_cut --target "$HTTP" --mode closed --concurrency 4 --duration "$RUN_S"
run closed16_cut --target "$HTTP" --mode closed --concurrency 16 --duration "$RUN_S"
# 3'. Overload with the old fixed limit.
start_server --max-in-flight "$OLD_MAX_IN_FLIGHT"
run double_old --target "$HTTP" --rate "$(rate_of "$CAP" 2)" --duration "$RUN_S"
HWM_DOUBLE_OLD=$(hwm_mib)
stop_server
LOAD_AFTER=$(cut -d' ' -f1-3 /proc/loadavg)

row() { # label, json file
  jq -r --arg l "$1" 'def f: if . == null then "–" else (. * 10 | round / 10 | tostring) end;
    "| \($l) | \(.offered_rate | f) | \(.achieved_rate | f) | \(.latency_ms.p50 | f) | \(.latency_ms.p90 | f) | \(.latency_ms.p99 | f) | \(.latency_ms.max | f) | \(.counts["2xx"]) | \(.counts["429"]) | \(.counts["4xx"] + .counts["5xx"] + .counts.timeout + .counts.error) | \(.rejected_latency_ms.p50 | f) | \(.rejected_latency_ms.p99 | f) | \(if .rejected_within_10ms == null then "–" else (.rejected_within_10ms*1000|round/10|tostring) + " %" end) |"' "$2"
}

# The share of the excess (requests beyond what was accepted) that got a 429 within 10 ms.
excess_fast() {
  jq -r '(.counts["2xx"] + .counts["429"] + .counts["4xx"] + .counts["5xx"] + .counts.timeout + .counts.error) as $n
    | ($n - .counts["2xx"]) as $excess
    | if $excess == 0 then "– (nothing rejected)" else ((.counts["429"] * (.rejected_within_10ms // 0)) / $excess * 1000 | round / 10 | tostring) + " %" end' "$1"
}

CAP_P99=$(jq -r '.latency_ms.p99' "$OUT/ramp.json")
closed_row() { # label, json file
  jq -r --arg l "$1" --arg cap "$CAP" 'def f: if . == null then "–" else (. * 10 | round / 10 | tostring) end;
    (.counts["2xx"] + .counts["429"] + .counts["4xx"] + .counts["5xx"] + .counts.timeout + .counts.error) as $n
    | "| \($l) | \(.concurrency) | \(.goodput | f) | \(.goodput / ($cap | tonumber) * 1000 | round / 10) % | \(.latency_ms.p50 | f) | \(.latency_ms.p99 | f) | \(.counts["2xx"]) | \(.counts["429"]) (\(if $n == 0 then 0 else .counts["429"] / $n * 1000 | round / 10 end) %) | \(.counts["429_with_retry_after"]) | \(.rejected_latency_ms.p99 | f) | \(if .rejected_within_10ms == null then "–" else (.rejected_within_10ms*1000|round/10|tostring) + " %" end) | \(.counts["4xx"] + .counts["5xx"] + .counts.timeout + .counts.error) |"' "$2"
}
r1() { awk -v x="$1" 'BEGIN {printf "%.1f", x}'; }
cat <<MD
## Capacity on this machine (demo map \`maps/lund\`, release build)

Measured by \`bash loadtest/capacity.sh\` ($(date -u +%Y-%m-%dT%H:%MZ); $(nproc) CPUs, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ *//'); load average $LOAD_BEFORE before, $LOAD_AFTER after).
The server is \`sensloc serve --maps maps\` on loopback; the load is \`sensloc-loadtest\` in open loop
(fixed timetable, latency from each request's scheduled send time), HTTP multipart over the five demo
queries in turn unless noted. Latencies in ms.

**Capacity at p99 ≤ $SLO_MS ms: $CAP q/s** (ramp from $RAMP_START q/s in steps of $RAMP_STEP q/s, $STEP_S s each, a failing step repeated once; stopped at: $(jq -r .stop_reason "$OUT/ramp.json")).

| run | offered q/s | achieved q/s | p50 | p90 | p99 | max | 2xx | 429 | other failures | 429 p50 | 429 p99 | 429 ≤ 10 ms |
|---|---|---|---|---|---|---|---|---|---|---|---|---|
$(jq -c '.steps[]' "$OUT/ramp.json" | while read -r s; do echo "$s" > "$OUT/step.json"; row "ramp step" "$OUT/step.json"; done)
$(row "50 % of capacity" "$OUT/half.json")
$(row "80 % of capacity" "$OUT/eighty.json")
$(row "80 % of capacity, **gRPC**" "$OUT/grpc_eighty.json")
$(row "2× capacity, default admission" "$OUT/double.json")
$(row "2× capacity, --max-in-flight $OLD_MAX_IN_FLIGHT" "$OUT/double_old.json")

At 2× capacity (default admission): $(jq -r '(.counts["429"] / (.counts["2xx"] + .counts["429"] + .counts["4xx"] + .counts["5xx"] + .counts.timeout + .counts.error) * 1000 | round / 10)' "$OUT/double.json") % of the requests got 429;
the share of the excess rejected with 429 within 10 ms is $(excess_fast "$OUT/double.json"); the accepted requests' p99 is
$(r1 "$(jq -r .latency_ms.p99 "$OUT/double.json")") ms against $(r1 "$CAP_P99") ms at capacity (bound: 2× = $(awk -v p="$CAP_P99" 'BEGIN {printf "%.1f", 2 * p}') ms).
With \`--max-in-flight $OLD_MAX_IN_FLIGHT\`: $(excess_fast "$OUT/double_old.json") of the excess rejected within 10 ms, accepted p99 $(r1 "$(jq -r .latency_ms.p99 "$OUT/double_old.json")") ms.
Server peak RSS (VmHWM): $HWM_IDLE MiB after start-up, $HWM_DOUBLE MiB after the 2× run (default), $HWM_DOUBLE_OLD MiB after the 2× run with \`--max-in-flight $OLD_MAX_IN_FLIGHT\`.

Bursty clients: closed loops of $RUN_S s (each worker sends its next request when the last one is
answered, and after a 429 waits out its \`retry-after-ms\`), against the default admission (a queue
admitted by predicted wait under two service quanta) and against the hard cut
(\`--max-queue-wait-ms 0\`: past \`max_in_flight\` running, 429 at once). Goodput relative to the
open-loop capacity above.

| admission | clients | goodput q/s | of capacity | p50 | p99 | 2xx | 429 | 429 with Retry-After | 429 p99 | 429 ≤ 10 ms | other failures |
|---|---|---|---|---|---|---|---|---|---|---|---|
$(closed_row "queue (default)" "$OUT/closed4.json")
$(closed_row "queue (default)" "$OUT/closed16.json")
$(closed_row "hard cut" "$OUT/closed4_cut.json")
$(closed_row "hard cut" "$OUT/closed16_cut.json")

HTTP vs gRPC at $(rate_of "$CAP" 0.8) q/s: p50 $(r1 "$(jq -r .latency_ms.p50 "$OUT/eighty.json")") vs $(r1 "$(jq -r .latency_ms.p50 "$OUT/grpc_eighty.json")") ms, p99 $(r1 "$(jq -r .latency_ms.p99 "$OUT/eighty.json")") vs $(r1 "$(jq -r .latency_ms.p99 "$OUT/grpc_eighty.json")") ms.

Per-stage profile at capacity (the localizer's own \`timing_ms\`, mean over the accepted answers of the capacity step):
$(jq -r '.stages_ms | to_entries | map("\(.key) \(.value*10|round/10)") | join(", ")' "$OUT/ramp.json") ms.
At 50 % of capacity: $(jq -r '.stages_ms | to_entries | map("\(.key) \(.value*10|round/10)") | join(", ")' "$OUT/half.json") ms.
MD
