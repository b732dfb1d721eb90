#!/usr/bin/env bash
# Short Diffusion Policy runs on each robomimic task's generated low-dim `ph` data (#22): the
# scripted experts' 100 seeds from 0 (successes only) -> `robomimic-lowdim-cpu` for STEPS steps on
# one thread -> the 50-seed closed-loop protocol (seeds 100000-100049) through the bridge.
# Resumable: a dataset or run that is finished is never redone; an interrupted run resumes from its
# last checkpoint. Results: runs/robomimic/short/<task>_ph/{metrics.jsonl,evals.jsonl,eval/eval.json}.
#
#   scripts/robomimic-short-runs.sh [TASK ...]      (default: lift can square transport)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
# The release build of the cached target (`cargo build --release -p diffpolicy-cli`).
use_cached_build
BIN=${DIFFPOLICY_BIN:-$CARGO_TARGET_DIR/release/diffpolicy}
[ -x "$BIN" ] || { echo "no release binary at $BIN: run cargo build --release -p diffpolicy-cli" >&2; exit 1; }
STEPS=${STEPS:-2000}
DATA=runs/robomimic/data
mkdir -p "$DATA" runs/robomimic/short
tasks=("$@")
[ ${#tasks[@]} -eq 0 ] && tasks=(lift can square transport)
for t in "${tasks[@]}"; do
  f=$DATA/${t}_ph.hdf5
  if [ ! -f "$f" ]; then
    nice "$BIN" robomimic demos --task "$t" --style ph --episodes 100 --seed 0 --out "$f.tmp" > "$DATA/${t}_ph.stats.json"
    mv "$f.tmp" "$f"
  fi
  out=runs/robomimic/short/${t}_ph
  [ -f "$out/eval/eval.json" ] && { echo "$t: done ($out/eval/eval.json)"; continue; }
  # In-loop evaluations every EVAL_EVERY steps (default 1000; 0: only the final one); a
  # Transport evaluation (50 episodes of up to 700 steps) costs ~15 min, so it has the final one.
  max=400; every=${EVAL_EVERY:-1000}
  [ "$t" = transport ] && { max=700; every=0; }
  resume=(); [ -f "$out/checkpoints/latest.safetensors" ] && resume=(--resume)
  nice "$BIN" train --preset robomimic-lowdim-cpu --out "$out" --eval "${resume[@]}" \
    --set task.dataset="$f" --set task.robomimic.task="$t" --set train.steps="$STEPS" \
    --set train.eval_every="$every" --set train.threads=1 --set train.checkpoint_every=500 \
    --set eval.max_steps="$max"
done
