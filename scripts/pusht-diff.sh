#!/usr/bin/env bash
# Differential testing of our Push-T against gym-pusht (docs/PUSHT.md, "Differential testing"):
# records N episodes of 300 steps of each action kind in the reference (python/pusht_diff_record.py,
# resumable: finished files are kept), then replays them substep by substep in ours
# (`diffpolicy pusht diff`) and writes runs/pusht-diff/<kind>.json.
#
#   scripts/pusht-diff.sh [N]                        (default 1000; kinds walk, uniform, expert)
#   CHECKPOINT=runs/…/latest.safetensors scripts/pusht-diff.sh 200   (adds `policy`: actions from
#                                                    `diffpolicy serve` running that checkpoint)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
N=${1:-1000}
OUT=${OUT:-runs/pusht-diff}
GYM_VENV="$DIFFPOLICY_CACHE/venv-gym-pusht-0.1.8-pymunk-6.11.1"
if [ ! -x "$GYM_VENV/bin/python" ]; then
  python3 -m venv "$GYM_VENV.tmp"
  "$GYM_VENV.tmp/bin/pip" install -q gym-pusht==0.1.8 pymunk==6.11.1 safetensors==0.4.5 ./clients/python
  mv "$GYM_VENV.tmp" "$GYM_VENV"
fi
use_cached_build
cargo build --release -p diffpolicy-cli
BIN=$CARGO_TARGET_DIR/release/diffpolicy
kinds=(walk uniform expert)
if [ -n "${CHECKPOINT:-}" ]; then
  "$BIN" serve --checkpoint "$CHECKPOINT" --listen 127.0.0.1:50077 --threads 1 --sampler "${SAMPLER:-ddim-16}" > "$OUT.serve.log" 2>&1 &
  SERVER=$!
  trap 'kill $SERVER 2>/dev/null || true' EXIT
  sleep 5
  kinds+=(policy)
fi
for k in "${kinds[@]}"; do
  "$GYM_VENV/bin/python" python/pusht_diff_record.py --kind "$k" --seeds "0:$N" --out "$OUT/$k" --addr 127.0.0.1:50077
  "$BIN" pusht diff --recordings "$OUT/$k" --out "$OUT/$k.json"
done
