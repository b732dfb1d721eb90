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
use_cached_build
DIFFPOLICY_KILLS=${1:-20} cargo test --workspace --test reliability killed_anywhere -- --nocapture
