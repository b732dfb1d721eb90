#!/usr/bin/env bash
# The kill-anywhere check at full strength: a training run SIGKILLed at 20 seeded random moments
# (checkpoints every step, so kills land inside writes too), resumed each time, must end bit for
# bit equal to the uninterrupted run (weights, EMA, optimizer moments, loop state). The test
# suite runs the same test with 3 kills.
#
#   scripts/kill-resume.sh [KILLS]
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
# The cached build, as .ci/run uses it (keyed by the compiler and torch versions).
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$DIFFPOLICY_CACHE/target-rustc-$(rustc --version | awk '{print $2}')-torch-$TORCH_VERSION}"
[ -f "$VENV/.complete" ] && export LIBTORCH="$("$PY" -c 'import os, torch; print(os.path.dirname(torch.__file__))')"
DIFFPOLICY_KILLS=${1:-20} cargo test --workspace --test reliability killed_anywhere -- --nocapture
