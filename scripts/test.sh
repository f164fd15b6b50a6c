#!/usr/bin/env bash
# The project's test command (README): unit, property and integration tests on the real model,
# real COLMAP files and the real demo images.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f third_party/onnxruntime/libonnxruntime.so ] || bash scripts/setup.sh
# The XFeat-triangulation tests run the real COLMAP.
command -v colmap >/dev/null 2>&1 || [ -n "${SENSLOC_COLMAP:-}" ] || bash scripts/setup.sh --mapping
cargo test --workspace --locked "$@"
