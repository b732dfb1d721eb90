#!/usr/bin/env bash
# The native runtime against tch, side by side in one process: batch-1 chunk latency of the
# CPU-sized U-Net (DDIM-10), the consistency student (cm-1, cm-3), the paper-sized U-Net (one
# network call, ddim-1) and the image policy (DDIM-10 chunk with its ResNet-18), each in f32
# (tch, native, native on the gemm crate, tract on the exported ONNX graph) and bf16 / int8
# (native). Then, each in its own process: onnxruntime on the exported graphs, and PyTorch's own
# bf16 on the paper-sized U-Net. Timing does not depend on training, so the checkpoints are
# 2-step runs of the presets.
#
#   scripts/native-bench.sh [OUT_DIR] [THREADS]
#
# libgomp's worker threads (libtorch's) spin after each parallel region and would steal the core
# of the next row; the bench pauses 0.3 s between rows so that they are asleep. (Making them
# sleep at once with OMP_WAIT_POLICY=PASSIVE slows tch itself 2.5x: not a fair baseline.)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-/tmp/native-bench}
THREADS=${2:-2}
B=${DIFFPOLICY_BIN:-target/release/diffpolicy}
mkdir -p "$OUT"
quick() { # preset, out, extra overrides...
  local preset=$1 out=$2; shift 2
  [[ -f $out/checkpoints/latest.safetensors ]] || "$B" train --config "configs/$preset.toml" --out "$out" \
    --set train.steps=2 --set train.eval_every=0 --set train.batch_size=8 --set train.checkpoint_every=2 --set train.threads=1 "$@" >/dev/null
}
quick pusht-dp-cpu "$OUT/pusht-dp-cpu"
quick pusht-dp "$OUT/pusht-dp"
quick pusht-edm-cpu "$OUT/pusht-edm-cpu"
quick pusht-cp-cpu "$OUT/pusht-cp-cpu" --set "policy.consistency.teacher_checkpoint=$OUT/pusht-edm-cpu/checkpoints/latest.safetensors"
quick pusht-image-cpu "$OUT/pusht-image-cpu"
lscpu | grep 'Model name'
run() { "$B" bench policy --runtimes ${RUNTIMES:-tch,native,native-gemm,tract} --precisions f32,bf16,int8 --threads "$THREADS" "$@"; }
run --checkpoint "$OUT/pusht-dp-cpu/checkpoints/latest.safetensors" --samplers ddim-10 --json "$OUT/dp-cpu.json"
run --checkpoint "$OUT/pusht-cp-cpu/checkpoints/latest.safetensors" --samplers cm-1,cm-3 --json "$OUT/cp-cpu.json"
run --checkpoint "$OUT/pusht-dp/checkpoints/latest.safetensors" --samplers ddim-1 --reps 7 --json "$OUT/dp.json"
# (the tract row plans the graph with a global_cond input; a camera policy's graph takes frames.)
RUNTIMES=tch,native,native-gemm run --checkpoint "$OUT/pusht-image-cpu/checkpoints/latest.safetensors" --samplers ddim-10 --reps 5 --json "$OUT/image-cpu.json"
# onnxruntime on the exported graphs (its own process), and PyTorch eager bf16 vs f32 on the
# paper-sized U-Net (python/bench_unet.py's re-implementation, random weights).
source scripts/env.sh
for name in pusht-dp-cpu pusht-dp; do
  [[ -d $OUT/$name/onnx ]] || "$B" export --format onnx --checkpoint "$OUT/$name/checkpoints/latest.safetensors" --out "$OUT/$name/onnx" >/dev/null
  "$PY" python/bench_onnx.py "$OUT/$name/onnx" "$THREADS" 30
done
for dtype in float32 bfloat16; do
  "$PY" python/bench_unet.py --threads "$THREADS" --skip-train --dtype $dtype | "$PY" -c 'import json,sys; d=json.load(sys.stdin); print(json.dumps({k: d[k] for k in ("impl", "dtype", "params", "forward_b1_ms", "ddim10_b1_ms")}))'
done
# tch alone in its process: the baseline undisturbed by the other engine.
"$B" bench policy --runtimes tch --threads "$THREADS" --checkpoint "$OUT/pusht-dp-cpu/checkpoints/latest.safetensors" --samplers ddim-10
