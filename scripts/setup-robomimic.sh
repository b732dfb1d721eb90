#!/usr/bin/env bash
# Sets up the robomimic simulator side (robosuite 1.5.2 on mujoco 3.3.7) on a fresh Debian/Ubuntu
# machine, idempotently:
#   1. python3-venv (and, only if EGL offscreen rendering fails, libosmesa6) via apt when missing;
#   2. a venv OUTSIDE the clone, keyed by versions:
#        ${DIFFPOLICY_CACHE:-~/.cache/diffpolicy}/venv-robosuite-1.5.2-mujoco-3.3.7
#      with robosuite==1.5.2, h5py and scipy, then mujoco forced back to 3.3.7 (pip otherwise picks
#      mujoco 4.x, with which every `suite.make` fails in binding_utils.get_joint_qpos_addr), and
#      any leftover mujoco-core / mujoco-studio / mujoco-studio-wasm 4.x removed;
#   3. checks: `import robosuite, mujoco`, mujoco.__version__ == 3.3.7, one env made and stepped,
#      and one 84x84 offscreen camera image rendered (MUJOCO_GL=egl, else osmesa).
# The venv gets a `.complete` marker when all of it passed; a second run only re-checks.
# It writes the chosen GL backend to $VENV/.mujoco_gl ("egl" or "osmesa"): the Rust bridge and the
# Python tools read it (robomimic_sim.envs sets MUJOCO_GL from it when the variable is unset).
# Prints the venv path on its last line: VENV=...
set -euo pipefail

ROBOSUITE_VERSION="1.5.2"
MUJOCO_VERSION="3.3.7"
DIFFPOLICY_CACHE="${DIFFPOLICY_CACHE:-$HOME/.cache/diffpolicy}"
VENV="$DIFFPOLICY_CACHE/venv-robosuite-$ROBOSUITE_VERSION-mujoco-$MUJOCO_VERSION"
PY="$VENV/bin/python"
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"

say() { echo "setup-robomimic: $*"; }

apt_install() {
  say "apt-get install $*"
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "$@"
}

command -v python3 >/dev/null || apt_install python3
if ! python3 -c 'import venv, ensurepip' 2>/dev/null; then
  apt_install python3-venv
fi

if [ ! -f "$VENV/.complete" ]; then
  say "creating $VENV (robosuite==$ROBOSUITE_VERSION, mujoco==$MUJOCO_VERSION)"
  rm -rf "$VENV"
  mkdir -p "$DIFFPOLICY_CACHE"
  python3 -m venv "$VENV"
  "$PY" -m pip install -q --upgrade pip
  say "pip install robosuite==$ROBOSUITE_VERSION h5py scipy"
  "$PY" -m pip install -q "robosuite==$ROBOSUITE_VERSION" h5py scipy
  say "pip install --force-reinstall --no-deps mujoco==$MUJOCO_VERSION"
  "$PY" -m pip install -q --force-reinstall --no-deps "mujoco==$MUJOCO_VERSION"
fi

# Leftovers of mujoco 4.x (split into mujoco-core / mujoco-studio*): they shadow 3.3.7's files.
leftovers=()
for p in mujoco-core mujoco-studio mujoco-studio-wasm; do
  if "$PY" -m pip show -q "$p" >/dev/null 2>&1; then leftovers+=("$p"); fi
done
if [ ${#leftovers[@]} -gt 0 ]; then
  say "removing leftover ${leftovers[*]}"
  "$PY" -m pip uninstall -y -q "${leftovers[@]}"
  # uninstalling them may delete files shared with mujoco 3.3.7: put them back
  "$PY" -m pip install -q --force-reinstall --no-deps "mujoco==$MUJOCO_VERSION"
fi

say "checking versions"
"$PY" - <<EOF
import sys, io, contextlib
with contextlib.redirect_stdout(sys.stderr):
    import robosuite, mujoco
assert mujoco.__version__ == "$MUJOCO_VERSION", f"mujoco {mujoco.__version__}, want $MUJOCO_VERSION"
assert robosuite.__version__ == "$ROBOSUITE_VERSION", f"robosuite {robosuite.__version__}, want $ROBOSUITE_VERSION"
print(f"setup-robomimic: robosuite {robosuite.__version__}, mujoco {mujoco.__version__}")
EOF

# One env made, stepped and rendered offscreen with the given GL backend.
render_check() {
  env MUJOCO_GL="$1" PYOPENGL_PLATFORM="$2" OMP_NUM_THREADS=1 "$PY" - <<'EOF' 2>/tmp/setup-robomimic-render.$$.log
import sys, contextlib
with contextlib.redirect_stdout(sys.stderr):
    import numpy as np
    import robosuite as suite
    cfg = suite.load_composite_controller_config(controller="BASIC")
    env = suite.make("Lift", robots="Panda", controller_configs=cfg, control_freq=20,
                     has_renderer=False, has_offscreen_renderer=True, use_camera_obs=True,
                     camera_names=["agentview"], camera_heights=84, camera_widths=84, seed=0)
    obs = env.reset()
    obs, *_ = env.step(np.zeros(env.action_dim))
img = obs["agentview_image"]
assert img.shape == (84, 84, 3) and img.dtype == np.uint8 and img.std() > 1.0, (img.shape, img.dtype, img.std())
print(f"setup-robomimic: offscreen render ok (84x84 image, mean {img.mean():.1f})")
EOF
}

GL=""
if render_check egl egl; then
  GL=egl
else
  say "EGL offscreen rendering failed (log: /tmp/setup-robomimic-render.$$.log); trying OSMesa"
  if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then apt_install libosmesa6; fi
  if render_check osmesa osmesa; then
    GL=osmesa
  else
    say "offscreen rendering failed with both EGL and OSMesa:" >&2
    tail -20 /tmp/setup-robomimic-render.$$.log >&2
    exit 1
  fi
fi
rm -f /tmp/setup-robomimic-render.$$.log
echo "$GL" > "$VENV/.mujoco_gl"
say "offscreen GL backend: MUJOCO_GL=$GL$([ "$GL" = osmesa ] && echo ' PYOPENGL_PLATFORM=osmesa')"

touch "$VENV/.complete"
say "done"
echo "VENV=$VENV"
