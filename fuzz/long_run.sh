#!/usr/bin/env bash
# One long fuzzing run of a target, as used for the results table in fuzz/README.md:
#   bash fuzz/long_run.sh <target> [seconds=600]
# Working corpus fuzz/work/corpus/<target> (seeded from fuzz/seeds and fuzz/corpus), log in
# fuzz/work/<target>.log, reproducers in fuzz/artifacts/<target>/. Minimise into the committed
# corpus afterwards with:
#   RUSTC_BOOTSTRAP=1 cargo fuzz cmin -s none -a <target> fuzz/work/corpus/<target> -- -max_len=262144
set -euo pipefail
cd "$(dirname "$0")/.."
t=$1
secs=${2:-600}
export RUSTC_BOOTSTRAP=1
mkdir -p "fuzz/work/corpus/$t" "fuzz/artifacts/$t"
cp -n fuzz/seeds/"$t"/* "fuzz/work/corpus/$t/" 2>/dev/null || true
cp -n fuzz/corpus/"$t"/* "fuzz/work/corpus/$t/" 2>/dev/null || true
dict=()
[ -f "fuzz/dicts/$t.dict" ] && dict=(-dict="fuzz/dicts/$t.dict")
nice -n 10 cargo fuzz run --sanitizer none --debug-assertions "$t" "fuzz/work/corpus/$t" -- \
    -max_total_time="$secs" -rss_limit_mb=2048 -timeout=10 -max_len=262144 -print_final_stats=1 \
    "${dict[@]}" >"fuzz/work/$t.log" 2>&1 || echo "fuzz run of $t exited with $? (see fuzz/work/$t.log)"
grep -E "^stat::|Done [0-9]+ runs|SUMMARY|panicked" "fuzz/work/$t.log" || true
