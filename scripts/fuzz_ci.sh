#!/usr/bin/env bash
# CI for the fuzz targets: builds them on the stable toolchain (RUSTC_BOOTSTRAP=1 lets
# cargo-fuzz use the nightly-only sanitizer-coverage flags), replays every committed corpus and
# crash regression (-runs=0: each input once), then fuzzes each target for FUZZ_SECONDS (30).
# Any crash, timeout or OOM fails the script; the reproducer is left in fuzz/artifacts/<target>/.
# Usage: bash scripts/fuzz_ci.sh [target ...]   (default: all targets)
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_PER_TARGET="${FUZZ_SECONDS:-30}"
export RUSTC_BOOTSTRAP=1
if ! cargo fuzz --version >/dev/null 2>&1; then
    echo "== installing cargo-fuzz"
    cargo install cargo-fuzz --locked
fi
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
    mapfile -t targets < <(cargo fuzz list)
fi
# No sanitizer: the library is safe Rust (ASan would double the build and halve exec/s);
# debug assertions stay on so that integer overflow panics.
FLAGS=(--sanitizer none --debug-assertions)
# -rss_limit_mb: one input's decode stays far below it (harness: DECODE_MAX_PIXELS = 4 MP).
LIBFUZZER=(-rss_limit_mb=2048 -timeout=10 -max_len=262144 -print_final_stats=1)
start=$(date +%s)
echo "== building ${targets[*]}"
cargo fuzz build "${FLAGS[@]}" 2>&1 | tail -n 2
echo "   built in $(( $(date +%s) - start )) s"
log=$(mktemp)
run() { # target, then libFuzzer arguments
    local t=$1; shift
    if ! cargo fuzz run "${FLAGS[@]}" "$t" "$@" >"$log" 2>&1; then
        tail -n 40 "$log"
        echo "FAILED: fuzz target $t"
        exit 1
    fi
    grep -E "stat::number_of_executed_units|stat::peak_rss_mb|Done [0-9]+ runs" "$log" | tr '\n' ' '
    echo
}
for t in "${targets[@]}"; do
    corpus="fuzz/corpus/$t"
    mkdir -p "$corpus" "fuzz/regressions/$t"
    echo "== $t: replay $(ls "$corpus" | wc -l) corpus + $(ls "fuzz/regressions/$t" | wc -l) regression inputs"
    run "$t" "$corpus" "fuzz/regressions/$t" -- "${LIBFUZZER[@]}" -runs=0
    echo "== $t: fuzz ${SECONDS_PER_TARGET} s"
    scratch=$(mktemp -d) # new inputs found in CI stay out of the committed corpus
    run "$t" "$scratch" "$corpus" -- "${LIBFUZZER[@]}" -max_total_time="$SECONDS_PER_TARGET"
    rm -rf "$scratch"
done
rm -f "$log"
echo "== fuzz CI done in $(( $(date +%s) - start )) s"
