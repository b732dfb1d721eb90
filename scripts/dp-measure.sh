#!/usr/bin/env bash
# The figures of docs/DISTRIBUTED.md, on this machine (CPU, Gloo over loopback):
#   1. equality: 2 ranks x batch B against 1 process x batch 2B after 100 steps (the largest
#      difference over every tensor of the checkpoints: weights, EMA, optimizer moments), for the
#      Push-T U-Net (pusht-dp-cpu, B = 32) and the image policy (pusht-image-cpu, B = 4);
#   2. throughput: the U-Net at a global batch of 64, 1 process x 2 threads against
#      2 processes x 1 thread (samples/s between steps 50 and 250, from metrics.jsonl), and the
#      time rank 0 spent averaging gradients;
#   3. the all-reduce alone, for the U-Net's and the paper-sized U-Net's gradient sizes.
# Usage: scripts/dp-measure.sh [OUT]   (default /tmp/dp-measure; needs a release build)
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$ROOT"
OUT="${1:-/tmp/dp-measure}"
mkdir -p "$OUT"
BIN="${CARGO_TARGET_DIR:-target}/release/diffpolicy"
cargo build --release -q -p diffpolicy-cli
cargo build --release -q -p diffpolicy-distributed --example allreduce
lscpu | grep 'Model name' | sed 's/  */ /g'

common=(--set train.eval_every=0 --set train.checkpoint_every=100000 --set train.log_every=50)
train() { # preset out batch nproc threads steps [extra sets...]
  local preset=$1 out=$2 batch=$3 nproc=$4 threads=$5 steps=$6; shift 6
  local extra=()
  for s in "$@"; do extra+=(--set "$s"); done
  local launch=()
  [ "$nproc" -gt 1 ] && launch=(--nproc-per-node "$nproc")
  rm -rf "$out"
  "$BIN" train --preset "$preset" --out "$out" "${common[@]}" --set "train.steps=$steps" \
    --set "train.batch_size=$batch" --set "train.threads=$threads" "${extra[@]}" "${launch[@]}" > "$out.log" 2>&1
}
maxdiff() {
  "$PY" - "$1" "$2" <<'PY'
import sys, numpy as np
from safetensors.numpy import load_file
a, b = (load_file(p + "/checkpoints/latest.safetensors") for p in sys.argv[1:3])
d = max(float(np.abs(a[k].astype(np.float64) - b[k].astype(np.float64)).max()) if a[k].size else 0.0 for k in a)
w = max(float(np.abs(a[k].astype(np.float64) - b[k].astype(np.float64)).max()) if a[k].size else 0.0 for k in a if not k.startswith(("ema.", "optim.")))
print(f"{d:.3e} (weights only {w:.3e})")
PY
}
rate() { # metrics.jsonl global_batch -> samples/s between steps 50 and 250
  "$PY" - "$1" "$2" <<'PY'
import sys, json
r = {x["step"]: x["elapsed_s"] for x in map(json.loads, open(sys.argv[1]))}
print(f"{200 * int(sys.argv[2]) / (r[250] - r[50]):.0f}")
PY
}

echo "## 1. equality after 100 steps"
train pusht-dp-cpu "$OUT/unet-2x32" 32 2 1 100
train pusht-dp-cpu "$OUT/unet-1x64" 64 1 2 100
echo "U-Net (pusht-dp-cpu), 2 x 32 vs 1 x 64: $(maxdiff "$OUT/unet-2x32" "$OUT/unet-1x64")"
img=(train.lr_warmup_steps=10 train.max_train_episodes=20)
train pusht-image-cpu "$OUT/img-2x4" 4 2 1 100 "${img[@]}"
train pusht-image-cpu "$OUT/img-1x8" 8 1 2 100 "${img[@]}"
echo "image policy (pusht-image-cpu), 2 x 4 vs 1 x 8, eps 1e-8: $(maxdiff "$OUT/img-2x4" "$OUT/img-1x8")"
# The control: the same one-process run with 1 libtorch thread instead of 2 (no data parallelism,
# only another summation order in the kernels).
train pusht-image-cpu "$OUT/img-1x8-t1" 8 1 1 100 "${img[@]}"
echo "control: 1 x 8 with 1 thread vs 2 threads, eps 1e-8: $(maxdiff "$OUT/img-1x8-t1" "$OUT/img-1x8")"
train pusht-image-cpu "$OUT/img-2x4-eps" 4 2 1 100 "${img[@]}" train.eps=1e-3
train pusht-image-cpu "$OUT/img-1x8-eps" 8 1 2 100 "${img[@]}" train.eps=1e-3
echo "image policy, 2 x 4 vs 1 x 8, eps 1e-3: $(maxdiff "$OUT/img-2x4-eps" "$OUT/img-1x8-eps")"

echo "## 2. throughput, U-Net at a global batch of 64"
train pusht-dp-cpu "$OUT/tp-1x64" 64 1 2 250
train pusht-dp-cpu "$OUT/tp-2x32" 32 2 1 250
echo "1 process x 2 threads: $(rate "$OUT/tp-1x64/metrics.jsonl" 64) samples/s"
echo "2 processes x 1 thread: $(rate "$OUT/tp-2x32/metrics.jsonl" 64) samples/s; $(grep 'averaging gradients' "$OUT/tp-2x32.log")"

echo "## 3. all-reduce alone (2 ranks in one process, 1 thread each)"
"${CARGO_TARGET_DIR:-target}/release/examples/allreduce" 4560000 63500000
