#!/usr/bin/env bash
# Build-time measurements for issue #20: incremental rebuilds, test relinks and a clean build of the
# workspace's own crates, after (HEAD) and before (4809b21, one core crate), in one run on one machine.
# docs/PERFORMANCE.md, "Build times", has the numbers it gave.
set -u
# Run from the repository root, with nothing else using the cores. Uses CI's target directory.
cd "$(dirname "$0")/.."
source scripts/env.sh >/dev/null 2>&1
export CARGO_TARGET_DIR="$DIFFPOLICY_CACHE/target-rustc-$(rustc --version | awk '{print $2}')-torch-$TORCH_VERSION"
export LIBTORCH=$($PY -c 'import os, torch; print(os.path.dirname(torch.__file__))')
ROOT=$PWD
lscpu | grep 'Model name'
PROBE='#[allow(dead_code)] fn build_time_probe() -> u32 { 41 }'
t() { local s=$(date +%s.%N); "$@" >/dev/null 2>&1; local rc=$?; echo "$(echo "$(date +%s.%N) - $s" | bc) rc=$rc"; }
measure() { # label, tree, files...
  local label=$1 tree=$2; shift 2
  cd "$tree"
  cargo build -p diffpolicy-cli >/dev/null 2>&1; cargo test --workspace --no-run >/dev/null 2>&1
  for f in "$@"; do
    echo "$PROBE" >> "$f"
    echo "$label edit $f: cargo build -p diffpolicy-cli: $(t cargo build -p diffpolicy-cli)"
    git checkout -q -- "$f"; cargo build -p diffpolicy-cli >/dev/null 2>&1
  done
  local f=$1
  cargo test --workspace --no-run >/dev/null 2>&1
  echo "$PROBE" >> crates/core/src/train/trainer.rs
  echo "$label edit trainer.rs: cargo test --workspace --no-run: $(t cargo test --workspace --no-run)"
  git checkout -q -- crates/core/src/train/trainer.rs
  local pk=""; for p in diffpolicy diffpolicy-nn diffpolicy-policy diffpolicy-interop diffpolicy-serve diffpolicy-cli; do [ -n "$(cargo pkgid $p 2>/dev/null)" ] && pk="$pk -p $p"; done
  cargo clean $pk >/dev/null 2>&1
  echo "$label clean ($pk): cargo test --workspace --no-run: $(t cargo test --workspace --no-run)"
  ls -d "$CARGO_TARGET_DIR"/debug/deps/*-???????????????? 2>/dev/null | wc -l
  du -sh "$CARGO_TARGET_DIR/debug" | cut -f1
}
measure after "$ROOT" crates/core/src/train/trainer.rs crates/nn/src/nn/unet1d.rs crates/policy/src/policy/dispatch.rs crates/interop/src/loaded.rs crates/serve/src/batcher.rs
rm -rf /tmp/before; git -C "$ROOT" worktree add -q /tmp/before 4809b21
measure before /tmp/before crates/core/src/train/trainer.rs crates/core/src/nn/unet1d.rs crates/core/src/policy/dispatch.rs crates/core/src/interop/loaded.rs crates/serve/src/batcher.rs
cd "$ROOT"; git worktree remove --force /tmp/before
echo rebuilding HEAD; cargo test --workspace --no-run >/dev/null 2>&1; echo done
