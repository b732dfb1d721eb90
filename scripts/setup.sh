#!/usr/bin/env bash
# Sets everything up on a fresh Debian/Ubuntu machine, idempotently:
#   1. system packages the build needs (C/C++ compiler, fontconfig for plots, libdav1d for AV1
#      video), via apt when missing;
#   2. a Python venv with pip's torch==2.15.0 (libtorch for tch), numpy, safetensors and zarr,
#      grpcio/protobuf for the Python client and onnxruntime/onnx for the ONNX export's test,
#      kept outside the clone in
#      ~/.cache/diffpolicy/venv-torch-2.15.0;
#   3. the `.libtorch` link that .cargo/config.toml points LIBTORCH at;
#   4. a release build of the `diffpolicy` binary;
#   5. with --robomimic, the robomimic simulator venv (robosuite 1.5.2 on mujoco 3.3.7,
#      scripts/setup-robomimic.sh).
# Options: --no-build skips step 4; --robomimic adds step 5 (the test command always does it).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$ROOT"
BUILD=1; ROBOMIMIC=0
for arg in "$@"; do
  case "$arg" in
    --no-build) BUILD=0 ;;
    --robomimic) ROBOMIMIC=1 ;;
    *) echo "setup: unknown option $arg (--no-build, --robomimic)" >&2; exit 2 ;;
  esac
done

need_apt=()
command -v c++ >/dev/null || need_apt+=(g++)
command -v pkg-config >/dev/null || need_apt+=(pkg-config)
command -v openssl >/dev/null || need_apt+=(openssl)   # the server's TLS test makes its certificate
[ -e /usr/include/hdf5/serial/hdf5.h ] || need_apt+=(libhdf5-dev)   # robomimic's hdf5 datasets
[ -e /usr/include/fontconfig/fontconfig.h ] || need_apt+=(libfontconfig1-dev)
[ -e /usr/include/freetype2/ft2build.h ] || need_apt+=(libfreetype-dev)
fc-list 2>/dev/null | grep -qi dejavu || need_apt+=(fonts-dejavu-core)
pkg-config --exists dav1d 2>/dev/null || need_apt+=(libdav1d-dev)   # AV1 video of LeRobot datasets
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "setup: installing system packages: ${need_apt[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq "${need_apt[@]}"
fi
command -v cargo >/dev/null || { echo "setup: cargo not found: install Rust from https://rustup.rs" >&2; exit 1; }

if [ ! -f "$VENV/.complete" ]; then
  echo "setup: creating $VENV (torch==$TORCH_VERSION; a one-time download of a few GB)"
  rm -rf "$VENV"
  mkdir -p "$DIFFPOLICY_CACHE"
  python3 -m venv "$VENV"
  "$PY" -m pip install -q --upgrade pip
  "$PY" -m pip install -q "torch==$TORCH_VERSION" numpy safetensors "zarr==2.18.7" numcodecs
  touch "$VENV/.complete"
fi
# The Python client's runtime (clients/python) and its code generator, in the same venv.
if [ ! -f "$VENV/.complete-grpc" ]; then
  echo "setup: installing grpcio and protobuf for the Python client"
  "$PY" -m pip install -q "grpcio>=1.86.0" "protobuf>=7.35.1" "grpcio-tools>=1.86.0"
  touch "$VENV/.complete-grpc"
fi
# onnxruntime and onnx: the ONNX export's parity test (python/run_onnx.py) and benchmark.
if [ ! -f "$VENV/.complete-onnx" ]; then
  echo "setup: installing onnxruntime and onnx for the ONNX export's test"
  "$PY" -m pip install -q "onnxruntime==1.32.0" "onnx==1.24.0"
  touch "$VENV/.complete-onnx"
fi
TORCH_DIR="$("$PY" -c 'import os, torch; print(os.path.dirname(torch.__file__))')"
ln -sfn "$TORCH_DIR" "$ROOT/.libtorch"

if [ "$ROBOMIMIC" = 1 ]; then
  "$ROOT/scripts/setup-robomimic.sh"
fi
if [ "$BUILD" = 1 ]; then
  echo "setup: building diffpolicy (release)"
  cargo build --release -p diffpolicy-cli
fi
