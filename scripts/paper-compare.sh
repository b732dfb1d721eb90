#!/usr/bin/env bash
# Runs (or resumes) a comparison plan in the background with the paper's protocol
# (`diffpolicy compare --plan`): niced, on one thread, with a frozen copy of the release binary, so
# the other core stays free for building and a rebuild cannot change a run half-way.
# Never redoes a finished evaluation; a second start while one runs is a no-op.
#
#   scripts/paper-compare.sh [PLAN]            (default: configs/compare/pusht-paper.toml)
#   tail -f runs/compare/<plan>/run.log;  cat runs/compare/<plan>/summary.md
set -euo pipefail
cd "$(dirname "$0")/.."
PLAN=${1:-configs/compare/pusht-paper.toml}
[ -f "$PLAN" ] || { echo "no plan at $PLAN" >&2; exit 1; }
OUT=${OUT:-runs/compare/$(basename "$PLAN" .toml)}
mkdir -p "$OUT"
if [ -f "$OUT/run.pid" ] && kill -0 "$(cat "$OUT/run.pid")" 2>/dev/null; then
  echo "already running (pid $(cat "$OUT/run.pid")); log: $OUT/run.log"
  exit 0
fi
source scripts/env.sh
use_cached_build
cargo build --release -p diffpolicy-cli
mkdir -p "$OUT/.bin"
cp "$CARGO_TARGET_DIR/release/diffpolicy" "$OUT/.bin/diffpolicy.tmp" && mv "$OUT/.bin/diffpolicy.tmp" "$OUT/.bin/diffpolicy"
echo "== $(date -u +%FT%TZ) $(git rev-parse --short HEAD) $(lscpu | sed -n 's/^Model name: *//p' | head -1)" >> "$OUT/run.log"
nohup nice -n 10 "$OUT/.bin/diffpolicy" compare --plan "$PLAN" --out "$OUT" --set train.threads=1 >> "$OUT/run.log" 2>&1 &
echo $! > "$OUT/run.pid"
echo "started pid $! on $PLAN; log: $OUT/run.log, table: $OUT/summary.md"
