#!/usr/bin/env bash
# The robomimic comparison's datasets (configs/compare/robomimic-*.toml): our scripted experts'
# demonstrations of Can, Square and Transport in the ph and mh styles (docs/ROBOMIMIC.md), 100
# seeds from 0 each, written by `diffpolicy robomimic demos` through the robosuite bridge
# (scripts/setup-robomimic.sh). Resumable: a finished file is never rewritten. With Can, also
# can_mh_image.hdf5: the same mh demonstrations (seeds 0-99) with both cameras at 84x84, for the
# image rows (configs/compare/robomimic-can-image.toml).
#
#   scripts/robomimic-data.sh [TASK ...]          (default: can square transport)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
use_cached_build
cargo build --release -p diffpolicy-cli
BIN=$CARGO_TARGET_DIR/release/diffpolicy
DATA=runs/robomimic/data
mkdir -p "$DATA"
tasks=("$@")
[ ${#tasks[@]} -gt 0 ] || tasks=(can square transport)
for style in ph mh; do
  for t in "${tasks[@]}"; do
    f=$DATA/${t}_${style}.hdf5
    [ -f "$f" ] && { echo "$f: done"; continue; }
    echo "== $t $style $(date -u +%FT%TZ)"
    nice "$BIN" robomimic demos --task "$t" --style "$style" --episodes 100 --seed 0 --out "$f.tmp" > "$DATA/${t}_${style}.stats.json"
    mv "$f.tmp" "$f"
  done
done
for t in "${tasks[@]}"; do
  [ "$t" = can ] || continue
  f=$DATA/can_mh_image.hdf5
  [ -f "$f" ] && { echo "$f: done"; continue; }
  echo "== can mh images $(date -u +%FT%TZ)"
  nice "$BIN" robomimic demos --task can --style mh --episodes 100 --seed 0 --images --out "$f.tmp" > "$DATA/can_mh_image.stats.json"
  mv "$f.tmp" "$f"
done
