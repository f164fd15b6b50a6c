#!/usr/bin/env bash
# Writes the sample answers the docs show (docs/samples/), from a real `sensloc serve` on
# loopback over the demo map. `tests/docs.rs` sends the same requests and checks the files.
#   bash scripts/doc_samples.sh            # uses target/release/sensloc (builds it if missing)
set -euo pipefail
cd "$(dirname "$0")/.."
B=${SENSLOC_BIN:-target/release/sensloc}
[ -x "$B" ] || cargo build --release --locked
out=docs/samples
mkdir -p "$out"
log=$(mktemp)
"$B" serve --maps maps/lund --http-addr 127.0.0.1:18471 --grpc-addr 127.0.0.1:18472 >"$log" 2>&1 &
pid=$!
trap 'kill $pid 2>/dev/null || true; rm -f "$log"' EXIT
url=http://127.0.0.1:18471
for _ in $(seq 1 240); do
  curl -sf "$url/readyz" >/dev/null && break
  kill -0 $pid 2>/dev/null || { cat "$log" >&2; exit 1; }
  sleep 0.5
done
curl -sf "$url/readyz" >/dev/null || { echo "sensloc serve did not become ready" >&2; cat "$log" >&2; exit 1; }
q=maps/lund/queries
meta=$(head -1 $q/queries.jsonl | python3 -c 'import json,sys; print(json.dumps(json.load(sys.stdin)["request"]))')
pretty() { python3 -c 'import json,sys; print(json.dumps(json.load(sys.stdin), indent=2))'; }
curl -s -F image=@$q/03.jpg -F "metadata=$meta" "$url/v1/localize" | pretty > "$out/localize-03.json"
curl -s -F image=@$q/03.jpg -F 'metadata={"gps":{"latitude":91,"longitude":13.19}}' "$url/v1/localize" | pretty > "$out/error-latitude.json"
echo "wrote $out/localize-03.json and $out/error-latitude.json"
