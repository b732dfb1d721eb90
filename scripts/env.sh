# Sourced by the other scripts: where the project's cached venv and build live.
# Everything heavy lives outside the clone, keyed by version, so a second clone or a CI run reuses it.
TORCH_VERSION="2.15.0"
DIFFPOLICY_CACHE="${DIFFPOLICY_CACHE:-$HOME/.cache/diffpolicy}"
VENV="$DIFFPOLICY_CACHE/venv-torch-$TORCH_VERSION"
PY="$VENV/bin/python"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

# The cached build, keyed as .ci/run keys it (compiler and torch versions): CARGO_TARGET_DIR
# unless one is set, and, once the venv is complete, LIBTORCH from its pip torch unless set.
use_cached_build() {
  export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$DIFFPOLICY_CACHE/target-rustc-$(rustc --version | awk '{print $2}')-torch-$TORCH_VERSION}"
  if [ -z "${LIBTORCH:-}" ] && [ -f "$VENV/.complete" ]; then
    export LIBTORCH="$("$PY" -c 'import os, torch; print(os.path.dirname(torch.__file__))')"
  fi
}
