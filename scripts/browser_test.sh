#!/usr/bin/env bash
# The browser client's tests:
#   1. the JS unit tests (node --test web/tests/): sensor conventions, view geometry, frame files;
#   2. tests/browser/test_web.py: /app and /maps/{id}/view in Debian's headless Chromium, driven
#      by Playwright against a real `sensloc serve` on loopback (fake camera from a demo query,
#      GPS and orientation through the DevTools protocol). Playwright downloads no browser.
# Skipped, loudly, only when Chromium (or Node.js) cannot be installed.
#   bash scripts/browser_test.sh
#   SENSLOC_BIN=target/release/sensloc bash scripts/browser_test.sh   # default: target/debug/sensloc, built first
#   SENSLOC_SCREENSHOTS=docs bash scripts/browser_test.sh             # refresh the README's screenshots
set -euo pipefail
cd "$(dirname "$0")/.."
skip() {
  printf '\n########################################################################\n' >&2
  printf '## SKIPPED: browser tests: %s\n' "$1" >&2
  printf '########################################################################\n\n' >&2
  exit 0
}
command -v node >/dev/null 2>&1 || skip "no Node.js (node) on this machine"
echo "== JS unit tests (node $(node --version))"
node --test web/tests/
[ -f third_party/onnxruntime/libonnxruntime.so ] || bash scripts/setup.sh
if ! command -v chromium >/dev/null 2>&1 || ! .venv/bin/python -c 'import playwright' 2>/dev/null; then
  bash scripts/setup.sh --browser || true
fi
command -v chromium >/dev/null 2>&1 || skip "Debian's chromium could not be installed (bash scripts/setup.sh --browser)"
.venv/bin/python -c 'import playwright' 2>/dev/null || skip "the Playwright package could not be installed (scripts/browser-requirements.txt)"
if [ -n "${SENSLOC_BIN:-}" ]; then
  BIN=$SENSLOC_BIN
else
  BIN=${CARGO_TARGET_DIR:-target}/debug/sensloc
  echo "== cargo build --locked --bin sensloc ($BIN)"
  cargo build --locked --bin sensloc
fi
shots=${SENSLOC_SCREENSHOTS:-$(mktemp -d "${TMPDIR:-/tmp}/sensloc-screenshots.XXXXXX")}
echo "== browser tests ($(chromium --version 2>/dev/null | head -n 1); $BIN)"
.venv/bin/python tests/browser/test_web.py --bin "$BIN" --chromium "$(command -v chromium)" --screenshots "$shots"
