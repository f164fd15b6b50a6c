#!/usr/bin/env bash
# The project's test command (README): unit, property and integration tests on the real model,
# real COLMAP files and the real demo images.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f third_party/onnxruntime/libonnxruntime.so ] || bash scripts/setup.sh
cargo test --workspace --locked "$@"
