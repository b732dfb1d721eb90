#!/usr/bin/env bash
# Runs the whole test suite (sets up first, so it works on a fresh clone).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$ROOT"
"$ROOT/scripts/setup.sh" --no-build --robomimic
cargo test --workspace "$@"
