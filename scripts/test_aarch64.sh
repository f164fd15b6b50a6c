#!/usr/bin/env bash
# The matcher's unit tests built for aarch64 and run under qemu-user, twice: on a CPU model with
# the dot product (Neoverse N1 and later: the `sdot` int8 kernel) and on a Cortex-A72 without it
# (the portable path). Checks agreement with the scalar references and the f32 product, not
# speed: emulated timings mean nothing. Needs `bash scripts/setup.sh --aarch64`.
#   bash scripts/test_aarch64.sh [TEST_FILTER]     # default: matching::
set -euo pipefail
cd "$(dirname "$0")/.."
filter=${1:-matching::}
target=aarch64-unknown-linux-gnu
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
command -v qemu-aarch64 >/dev/null 2>&1 && command -v aarch64-linux-gnu-gcc >/dev/null 2>&1 &&
  rustup target list --installed 2>/dev/null | grep -qx "$target" ||
  { echo "test_aarch64.sh: the aarch64 target, cross linker or qemu-user is missing; run: bash scripts/setup.sh --aarch64" >&2; exit 1; }
bin=$(cargo test -p sensloc --locked --lib --target "$target" --target-dir target/aarch64 --no-run --message-format=json 2>/dev/null |
  python3 -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["kind"] == ["lib"]:
        print(m["executable"])')
[ -x "$bin" ] || { echo "test_aarch64.sh: the aarch64 test build failed; rerun: cargo test -p sensloc --lib --target $target --no-run" >&2; exit 1; }
for cpu in max cortex-a72; do
  echo "== aarch64 unit tests '$filter' under qemu-aarch64 -cpu $cpu"
  out=$(qemu-aarch64 -cpu "$cpu" -L /usr/aarch64-linux-gnu "$bin" "$filter" --test-threads 1 --nocapture 2>&1) || { echo "$out"; exit 1; }
  echo "$out" | grep -E "^test result|int8 kernels checked"
  # The dot-product CPU must have run the sdot kernel, the other none (else the test proved nothing).
  want=$([ "$cpu" = max ] && echo 1 || echo 0)
  echo "$out" | grep -q "int8 kernels checked on this CPU: $want" ||
    { echo "test_aarch64.sh: expected $want int8 kernel(s) checked on -cpu $cpu" >&2; exit 1; }
done
