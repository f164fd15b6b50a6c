#!/usr/bin/env bash
# Bursty clients against the default admission: open-loop steps at 5, 6, 7 q/s (the capacity at
# p99 <= 400 ms on the 2-core dev machine) and closed loops of 4 and 16 clients (each waits for
# its answer, and out a 429's retry-after-ms), back to back on one server, twice, so that the
# goodput is compared with the capacity measured in the same machine state (a shared machine
# drifts by tens of % within minutes). JSON of every run in target/closed-loop/.
#   cargo build --release --locked -p sensloc -p sensloc-loadtest && bash loadtest/closed_loop.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=target/closed-loop
mkdir -p "$OUT"
LT=target/release/sensloc-loadtest; Q=maps/lund/queries/queries.jsonl; H=http://127.0.0.1:18080
target/release/sensloc serve --maps maps --http-addr 127.0.0.1:18080 --grpc-addr 127.0.0.1:18051 > $OUT/server.log 2>&1 &
pid=$!; trap 'kill $pid; wait $pid' EXIT
until curl -sf $H/readyz >/dev/null; do sleep 0.5; done
for round in 1 2; do
  echo "== round $round"
  for r in 5 6 7; do $LT --target $H --queries $Q --rate $r --duration 10 --json $OUT/open_${round}_$r.json 2>&1 | tail -1; done
  for c in 4 16; do $LT --target $H --queries $Q --mode closed --concurrency $c --duration 20 --json $OUT/closed_${round}_$c.json 2>&1 | tail -1; done
done
