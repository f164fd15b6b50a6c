#!/usr/bin/env bash
# Conformance with client tools that no one here wrote, pinned in scripts/conformance-requirements.txt
# (`bash scripts/setup.sh --conformance` installs them into .venv):
#   1. openapi-spec-validator on the document the server serves at /openapi.json;
#   2. schemathesis: generated valid and invalid requests to every HTTP operation, checking that
#      no answer is a 5xx, that every status, content type and body is the documented one, and
#      that invalid data is refused with a 4xx;
#   3. a Python gRPC client generated from proto/ by grpcio-tools: ListMaps, CheckCoverage,
#      Localize and a 5-frame LocalizeStream on the demo queries; its HTTP half checks real 200
#      answers (which generated data never reaches) against the document's schemas.
# A real `sensloc serve --maps maps/lund` on loopback answers all three; it is always stopped.
#   bash scripts/conformance.sh
#   SENSLOC_BIN=target/release/sensloc bash scripts/conformance.sh   # as is; default: target/debug/sensloc
#                                     # (under $CARGO_TARGET_DIR if set), built (or found fresh) first
#   SENSLOC_CONFORMANCE_SEED=123 bash scripts/conformance.sh         # replay a schemathesis run (its seed is printed)
#   SENSLOC_CONFORMANCE_EXAMPLES=30 SENSLOC_CONFORMANCE_BUDGET_S=170 # test cases per operation; schemathesis wall-clock cap
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
if ! "$PY" -c 'import schemathesis, openapi_spec_validator, grpc_tools' 2>/dev/null; then
  echo "conformance: the pinned tools are missing; run: bash scripts/setup.sh --conformance" >&2
  exit 1
fi
[ -f third_party/onnxruntime/libonnxruntime.so ] || bash scripts/setup.sh
if [ -n "${SENSLOC_BIN:-}" ]; then
  BIN=$SENSLOC_BIN
  [ -x "$BIN" ] || { echo "conformance: SENSLOC_BIN=$BIN is not an executable" >&2; exit 1; }
else
  # This checkout's debug binary: a no-op after scripts/test.sh, and in a target dir shared with
  # other checkouts it rebuilds what another one left there.
  BIN=${CARGO_TARGET_DIR:-target}/debug/sensloc
  echo "== cargo build --locked --bin sensloc ($BIN)"
  cargo build --locked --bin sensloc
fi
EXAMPLES=${SENSLOC_CONFORMANCE_EXAMPLES:-30}
BUDGET_S=${SENSLOC_CONFORMANCE_BUDGET_S:-170}

work=$(mktemp -d "${TMPDIR:-/tmp}/sensloc-conformance.XXXXXX")
pid=""
stop_server() {
  if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
    kill -TERM "$pid" 2>/dev/null || true
    for _ in $(seq 1 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.2; done
    kill -KILL "$pid" 2>/dev/null || true
    wait "$pid" 2>/dev/null || true
  fi
  pid=""
}
cleanup() {
  stop_server
  rm -rf "$work"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# Two free loopback ports (SENSLOC_CONFORMANCE_HTTP_PORT / _GRPC_PORT to choose them).
read -r http_port grpc_port < <("$PY" - <<'EOF'
import socket
socks = [socket.socket() for _ in range(2)]
for s in socks:
    s.bind(("127.0.0.1", 0))
print(*(s.getsockname()[1] for s in socks))
EOF
)
http_port=${SENSLOC_CONFORMANCE_HTTP_PORT:-$http_port}
grpc_port=${SENSLOC_CONFORMANCE_GRPC_PORT:-$grpc_port}
base=http://127.0.0.1:$http_port

t0=$SECONDS
echo "== sensloc serve ($BIN) on $base, gRPC 127.0.0.1:$grpc_port"
# An admin key, so that schemathesis also tests real reloads (scripts/schemathesis.toml sends it
# to the admin route only).
SENSLOC_CONFORMANCE_ADMIN_KEY=conformance-$("$PY" -c 'import secrets; print(secrets.token_hex(16))')
export SENSLOC_CONFORMANCE_ADMIN_KEY
printf 'conformance %s\n' "$SENSLOC_CONFORMANCE_ADMIN_KEY" >"$work/admin.keys"
SENSLOC_LOG_FORMAT=json "$BIN" serve --maps maps/lund --http-addr "127.0.0.1:$http_port" --grpc-addr "127.0.0.1:$grpc_port" \
  --admin-keys-file "$work/admin.keys" >"$work/server.log" 2>&1 &
pid=$!
ready=""
for _ in $(seq 1 600); do   # up to 120 s: map load and warm-up of a debug build
  if ! kill -0 "$pid" 2>/dev/null; then break; fi
  if "$PY" -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('$base/readyz', timeout=2).status == 200 else 1)" 2>/dev/null; then
    ready=1; break
  fi
  sleep 0.2
done
if [ -z "$ready" ]; then
  echo "FAIL: the server did not become ready; its log:" >&2
  tail -n 40 "$work/server.log" >&2
  exit 1
fi
echo "   ready after $((SECONDS - t0)) s"

status=0
step() {  # step NAME CMD...: runs one check, records a failure, goes on with the next
  local name=$1; shift
  local s0=$SECONDS
  echo "== $name"
  if "$@"; then
    echo "   $name: ok ($((SECONDS - s0)) s)"
  else
    echo "FAIL: $name (exit status $?, $((SECONDS - s0)) s)" >&2
    status=1
  fi
}

"$PY" -c "import urllib.request; open('$work/openapi.json','wb').write(urllib.request.urlopen('$base/openapi.json').read())"
step "openapi-spec-validator $("$PY" -c 'import importlib.metadata as m; print(m.version("openapi-spec-validator"))')" \
  .venv/bin/openapi-spec-validator "$work/openapi.json"

seed_args=()
[ -n "${SENSLOC_CONFORMANCE_SEED:-}" ] && seed_args=(--seed "$SENSLOC_CONFORMANCE_SEED")
# --max-examples bounds the work (one pass over every phase: examples, coverage, fuzzing,
# stateful); `timeout` bounds the wall clock. No --max-time: with it schemathesis repeats
# fuzzing until that time is spent.
step "schemathesis $("$PY" -c 'import importlib.metadata as m; print(m.version("schemathesis"))')" \
  timeout -k 10 "$BUDGET_S" .venv/bin/schemathesis --config-file scripts/schemathesis.toml run "$base/openapi.json" \
    --checks not_a_server_error,response_schema_conformance,status_code_conformance,content_type_conformance,negative_data_rejection \
    --max-examples "$EXAMPLES" --workers 2 --request-timeout 30 --generation-database none \
    --no-color "${seed_args[@]}"

step "Python gRPC client (grpcio-tools $("$PY" -c 'import importlib.metadata as m; print(m.version("grpcio-tools"))'))" \
  "$PY" scripts/conformance_client.py --http "$base" --grpc "127.0.0.1:$grpc_port" --out "$work/client"

if ! kill -0 "$pid" 2>/dev/null; then
  echo "FAIL: the server exited during the checks; its log:" >&2
  tail -n 40 "$work/server.log" >&2
  status=1
fi
# What the server answered, by status (its JSON access log); a 5xx other than an expired deadline fails.
if ! "$PY" - "$work/server.log" <<'EOF'
import collections, json, sys
counts, bad = collections.Counter(), []
for line in open(sys.argv[1], errors="replace"):
    try:
        f = json.loads(line).get("fields", {})
    except ValueError:
        continue
    if "status" in f and f.get("message", "").startswith("request "):
        counts[f["status"]] += 1
        route = json.loads(line).get("span", {}).get("route")
        # Allowed 5xx: /readyz while starting (the wait above), and an expired client deadline.
        if f["status"] >= 500 and f.get("kind") != "deadline_exceeded" and route != "/readyz":
            bad.append(line.strip())
print("   server answers by HTTP status:", ", ".join(f"{k}: {v}" for k, v in sorted(counts.items())))
for line in bad[-5:]:
    print("   unexpected 5xx:", line)
sys.exit(1 if bad else 0)
EOF
then
  echo "FAIL: the server answered 5xx beyond expired deadlines (above)" >&2
  status=1
fi
stop_server
echo "== conformance: $([ "$status" -eq 0 ] && echo ok || echo FAILED) ($((SECONDS - t0)) s)"
exit "$status"
