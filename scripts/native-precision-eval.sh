#!/usr/bin/env bash
# The same checkpoint evaluated closed-loop on keypoint Push-T (50 seeds, eval.seed onwards) on
# tch (f32) and on the native runtime in f32, bf16 and int8, with the same seeded noise: what the
# weights' precision does to the score. Writes OUT/<runtime>_<precision>.json (eval.json).
#
#   scripts/native-precision-eval.sh CHECKPOINT OUT_DIR [SAMPLER]
set -euo pipefail
cd "$(dirname "$0")/.."
CKPT=$1
OUT=$2
SAMPLER=${3:-ddim-16}
B=${DIFFPOLICY_BIN:-target/release/diffpolicy}
mkdir -p "$OUT"
lscpu | grep 'Model name'
for rp in tch:f32 native:f32 native:bf16 native:int8; do
  r=${rp%%:*} p=${rp##*:}
  f="$OUT/${r}_${p}_${SAMPLER}.json"
  [[ -f $f ]] && { echo "$f exists (not redone)"; continue; }
  tmp=$(mktemp -d)
  "$B" eval --checkpoint "$CKPT" --sampler "$SAMPLER" --runtime "$r" --precision "$p" --threads 2 --set eval.videos=0 --out "$tmp"
  cp "$tmp/eval.json" "$f"
  rm -rf "$tmp"
done
