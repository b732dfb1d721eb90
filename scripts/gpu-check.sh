#!/usr/bin/env bash
# The GPU checks, in one go, well inside 10 minutes on one machine with NVIDIA GPUs, Rust and
# network access for pip (scripts/setup.sh installs torch==2.15.0, a CUDA build):
#   1. the CUDA build (DIFFPOLICY_CUDA=1 links libtorch_cuda and compiles c10d's NCCL backend);
#   2. the parity tests (they run where libtorch puts them; the networks are built on the CPU);
#   3. the training-step time at batch 64 and 256 for pusht-dp (the paper's U-Net) and
#      pusht-image, from `diffpolicy train` on cuda:0 (steps 20..60 of metrics.jsonl), beside
#      PyTorch's own U-Net step on the same GPU (python/bench_unet.py --device cuda);
#   4. with 2 or more GPUs, the 2-rank equality and kill tests over NCCL (cuda:LOCAL_RANK).
# Prints one summary table. UNTESTED until a GPU machine with a Rust toolchain runs it
# (docs/DISTRIBUTED.md says so).
set -uo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$ROOT"
OUT="${OUT:-/tmp/gpu-check}"
mkdir -p "$OUT"
export DIFFPOLICY_CUDA=1
summary=()
row() { summary+=("| $1 | $2 |"); }

command -v nvidia-smi >/dev/null || { echo "gpu-check: no nvidia-smi: not a GPU machine" >&2; exit 2; }
command -v cargo >/dev/null || { echo "gpu-check: no cargo: install Rust (https://rustup.rs) first" >&2; exit 2; }
NGPU=$(nvidia-smi --list-gpus | wc -l)
row "GPUs" "$NGPU x $(nvidia-smi --query-gpu=name --format=csv,noheader | head -1)"
row "CPU" "$(lscpu | grep 'Model name' | sed 's/Model name: *//')"

t0=$SECONDS
if ./scripts/setup.sh --no-build > "$OUT/setup.log" 2>&1 && cargo build --release -p diffpolicy-cli > "$OUT/build.log" 2>&1; then
  row "CUDA build" "ok ($((SECONDS - t0)) s)"
else
  row "CUDA build" "FAILED (see $OUT/build.log)"; printf '%s\n' "${summary[@]}"; exit 1
fi
BIN="${CARGO_TARGET_DIR:-target}/release/diffpolicy"

if cargo test --release -p diffpolicy --test parity > "$OUT/parity.log" 2>&1; then
  row "parity tests" "$(grep -E '^test result' "$OUT/parity.log" | head -1)"
else
  row "parity tests" "FAILED (see $OUT/parity.log)"
fi

step_ms() { # preset batch -> ms per training step on cuda:0 (steps 20..60)
  local run="$OUT/step-$1-$2"
  rm -rf "$run"
  "$BIN" train --preset "$1" --out "$run" --set train.steps=60 --set "train.batch_size=$2" \
    --set train.log_every=20 --set train.eval_every=0 --set train.checkpoint_every=100000 > "$run.log" 2>&1 || { echo "failed"; return; }
  "$PY" -c "import json,sys; r={x['step']:x['elapsed_s'] for x in map(json.loads,open(sys.argv[1]))}; print(f'{1e3*(r[60]-r[20])/40:.1f}')" "$run/metrics.jsonl"
}
torch_ms() { # batch -> PyTorch's U-Net training step on cuda (ms)
  "$PY" python/bench_unet.py --device cuda --train-batch "$1" --train-reps 20 --reps 3 2>/dev/null \
    | "$PY" -c "import json,sys; print(f\"{json.load(sys.stdin)['train_b64_ms']:.1f}\")" || echo "failed"
}
for b in 64 256; do
  row "pusht-dp step, batch $b (ms): diffpolicy / PyTorch" "$(step_ms pusht-dp $b) / $(torch_ms $b)"
  row "pusht-image step, batch $b (ms): diffpolicy" "$(step_ms pusht-image $b)"
done

if [ "$NGPU" -ge 2 ]; then
  if cargo test --release -p diffpolicy-cli --test data_parallel > "$OUT/nccl.log" 2>&1; then
    row "2-rank NCCL equality and kill tests" "$(grep -E '^test result' "$OUT/nccl.log" | head -1)"
  else
    row "2-rank NCCL equality and kill tests" "FAILED (see $OUT/nccl.log)"
  fi
else
  row "2-rank NCCL tests" "skipped: one GPU"
fi

echo "| check | result |"
echo "|---|---|"
printf '%s\n' "${summary[@]}"
