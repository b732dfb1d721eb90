# Sourced by the other scripts: where the project's cached venv and build live.
# Everything heavy lives outside the clone, keyed by version, so a second clone or a CI run reuses it.
TORCH_VERSION="2.15.0"
DIFFPOLICY_CACHE="${DIFFPOLICY_CACHE:-$HOME/.cache/diffpolicy}"
VENV="$DIFFPOLICY_CACHE/venv-torch-$TORCH_VERSION"
PY="$VENV/bin/python"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
