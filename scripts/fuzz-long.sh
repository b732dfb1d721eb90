#!/usr/bin/env bash
# The long fuzz runs of docs/RELIABILITY.md section 2: every target of `diffpolicy-fuzz` (or the
# ones named), one after another, each until 100,000 cases or 30 minutes (the binary's defaults),
# niced, on one thread, with the release build. Resumable: a target whose report exists in OUT is
# not run again (delete its .txt to redo it). A failing case leaves its input in OUT/TARGET.crash/.
#
#   scripts/fuzz-long.sh [TARGET ...]          (OUT=docs/results/fuzz, SEED=11)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-docs/results/fuzz}
SEED=${SEED:-11}
source scripts/env.sh
use_cached_build
cargo build --release -p diffpolicy-fuzz
bin="$CARGO_TARGET_DIR/release/diffpolicy-fuzz"
mkdir -p "$OUT"
cpu=$(lscpu | sed -n 's/^Model name: *//p' | head -1)
targets=("$@")
[ ${#targets[@]} -gt 0 ] || mapfile -t targets < <("$bin" list)
status=0
for t in "${targets[@]}"; do
  report="$OUT/$t.txt"
  if [ -f "$report" ]; then echo "$t: done before ($report)"; continue; fi
  echo "== $t (seed $SEED) started $(date -u +%FT%TZ)"
  # One libtorch/OpenMP thread: the machine's other core belongs to whatever runs beside this.
  if OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 nice -n 10 "$bin" "$t" --seed "$SEED" --crash-dir "$OUT/$t.crash" > "$report.tmp" 2>&1; then
    rc=0
  else
    rc=$?
    status=1
  fi
  {
    cat "$report.tmp"
    echo "command: diffpolicy-fuzz $t --seed $SEED (release, defaults: 100000 cases or 1800 s, 2000 ms per case)"
    echo "exit: $rc; finished $(date -u +%FT%TZ) at $(git rev-parse --short HEAD) on $cpu, nice 10, one thread"
  } > "$report"
  rm -f "$report.tmp"
  head -1 "$report"
done
exit $status
