#!/usr/bin/env bash
# Runs (or resumes) comparison plans in the background with the paper's protocol
# (`diffpolicy compare --plan`), one plan after another: niced, on one thread, with a frozen copy
# of the release binary, so the other core stays free for building and a rebuild cannot change a
# run half-way. Never redoes a finished evaluation. A start while one of its plans runs is a
# no-op, and at most two tables run at once (one per core, each on one thread).
#
#   scripts/paper-compare.sh [PLAN ...]          (default: configs/compare/pusht-paper.toml)
#   scripts/paper-compare.sh configs/compare/robomimic-*.toml     (the robomimic tables; data
#                                                 first: scripts/robomimic-data.sh)
#   tail -f runs/compare/<plan>/run.log;  cat runs/compare/<plan>/summary.md
set -euo pipefail
cd "$(dirname "$0")/.."
plans=("$@")
[ ${#plans[@]} -gt 0 ] || plans=(configs/compare/pusht-paper.toml)
for p in "${plans[@]}"; do
  [ -f "$p" ] || { echo "no plan at $p" >&2; exit 1; }
done
mkdir -p runs/compare
running=0
for pidfile in runs/compare/*/run.pid; do
  if [ -f "$pidfile" ] && kill -0 "$(cat "$pidfile")" 2>/dev/null; then
    running=$((running + 1))
    for p in "${plans[@]}"; do
      if [ "$(dirname "$pidfile")" = "runs/compare/$(basename "$p" .toml)" ]; then
        echo "already running (pid $(cat "$pidfile")); log: $(dirname "$pidfile")/run.log"
        exit 0
      fi
    done
  fi
done
[ "$running" -lt 2 ] || { echo "two tables are running already (one per core); start this one when one ends" >&2; exit 1; }
source scripts/env.sh
use_cached_build
cargo build --release -p diffpolicy-cli
mkdir -p runs/compare/.bin
cp "$CARGO_TARGET_DIR/release/diffpolicy" runs/compare/.bin/diffpolicy.tmp && mv runs/compare/.bin/diffpolicy.tmp runs/compare/.bin/diffpolicy
cpu=$(lscpu | sed -n 's/^Model name: *//p' | head -1)
rev=$(git rev-parse --short HEAD)
run_plans() {
  for p in "${plans[@]}"; do
    out=runs/compare/$(basename "$p" .toml)
    mkdir -p "$out"
    echo "$BASHPID" > "$out/run.pid"
    echo "== $(date -u +%FT%TZ) $rev $cpu" >> "$out/run.log"
    nice -n 10 runs/compare/.bin/diffpolicy compare --plan "$p" --out "$out" --set train.threads=1 >> "$out/run.log" 2>&1 || {
      echo "$p failed; see $out/run.log" >&2
      rm -f "$out/run.pid"
      exit 1
    }
    rm -f "$out/run.pid"
  done
}
( trap '' HUP; run_plans ) > "runs/compare/$(basename "${plans[0]}" .toml).queue.log" 2>&1 < /dev/null &
echo "started pid $! on ${plans[*]}; logs: runs/compare/<plan>/run.log, tables: runs/compare/<plan>/summary.md"
