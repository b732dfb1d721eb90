"""Making the robomimic tasks in robosuite 1.5.2 (mujoco 3.3.7), observations, absolute goals.

Facts this module relies on (robosuite 1.5.2 source, checked):
- `load_composite_controller_config(controller="BASIC")` gives, per arm, an OSC_POSE part controller
  (`body_parts.arms.right`) with `input_type: "delta"`, `input_ref_frame: "base"`, output limits
  +-0.05 m / +-0.5 rad, kp 150, and a GRIP gripper (-1 open, +1 closed).
- Absolute input: set `input_type = "absolute"` in the arm's part config, which the loaded composite
  config holds at `cfg["body_parts"]["right"]` (basic.json writes it under `body_parts.arms.right`; the
  loader flattens it; changing a nested "arms" entry of the loaded dict has no effect). `OperationalSpaceController.set_goal`
  then takes action[0:3] as `goal_pos` and `Rotation.from_rotvec(action[3:6])` as `goal_ori`, unscaled and
  unclipped, both in the controller's *reference frame*: with `input_ref_frame="base"` that is the frame
  of the site `robot<i>_right_center` (the robot base; for the single-arm tasks it is translated from the
  world frame, e.g. Can [-0.5, -0.1, 0.912], not rotated; for Transport it is rotated by +-90 deg about z).
  `input_ref_frame="world"` makes the goals world-frame, as robosuite 1.2 (robomimic's datasets and
  diffusion_policy's `*_abs.hdf5`) had them.
- After a delta action, the goal the controller tracks is `controller.goal_pos` / `controller.goal_ori`
  (same frame); with the default goal_update_mode "achieved" it is the current eef pose (in that frame)
  plus the scaled delta. `goal_for_last_action` reads them after `env.step`, which is what
  diffusion_policy's RobomimicAbsoluteActionConverter reads after `robot.control(delta, policy_step=True)`.
- `suite.make(..., seed=s)` seeds `env.rng` (a numpy Generator); the placement samplers, the robots'
  initial joint noise and (Transport) the object models draw from it, and `hard_reset=True` (default)
  rebuilds the model from it at every reset. `reset_to_seed` re-seeds that generator in place, so the
  layout after it depends only on the seed, whatever the env did before.
"""

import contextlib
import copy
import logging
import os
import sys

# Offscreen GL backend: must be chosen before robosuite/mujoco are imported.
if "MUJOCO_GL" not in os.environ:
    _gl = "egl"
    _marker = os.path.join(sys.prefix, ".mujoco_gl")  # written by scripts/setup-robomimic.sh
    if os.path.exists(_marker):
        with open(_marker) as _fh:
            _gl = _fh.read().strip() or "egl"
    os.environ["MUJOCO_GL"] = _gl
if os.environ["MUJOCO_GL"] == "osmesa":
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
elif os.environ["MUJOCO_GL"] == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np
from scipy.spatial.transform import Rotation

with contextlib.redirect_stdout(sys.stderr):  # robosuite prints warnings at import
    import mujoco
    import robosuite as suite
    from robosuite import load_composite_controller_config

# robosuite logs a warning per component the Panda lacks ("left", "torso", ...) on every env it
# makes, i.e. five lines per episode; keep errors only (DIFFPOLICY_ROBOSUITE_LOG=INFO for all).
logging.getLogger("robosuite_logs").setLevel((os.environ.get("DIFFPOLICY_ROBOSUITE_LOG") or "ERROR").upper())

POS_SCALE = 0.05  # OSC_POSE output_max, metres per unit delta action
ROT_SCALE = 0.5   # radians per unit delta action

TASKS = {
    "lift": dict(env_name="Lift", robots=["Panda"], env_configuration=None,
                 cameras=["agentview", "robot0_eye_in_hand"], max_steps=400, max_steps_mh=500),
    "can": dict(env_name="PickPlaceCan", robots=["Panda"], env_configuration=None,
                cameras=["agentview", "robot0_eye_in_hand"], max_steps=400, max_steps_mh=500),
    "square": dict(env_name="NutAssemblySquare", robots=["Panda"], env_configuration=None,
                   cameras=["agentview", "robot0_eye_in_hand"], max_steps=400, max_steps_mh=500),
    "transport": dict(env_name="TwoArmTransport", robots=["Panda", "Panda"],
                      env_configuration="single-arm-opposed",
                      cameras=["shouldercamera0", "robot0_eye_in_hand", "shouldercamera1", "robot1_eye_in_hand"],
                      max_steps=700, max_steps_mh=700),
}
ENV_NAME_TO_TASK = {v["env_name"]: k for k, v in TASKS.items()}


def n_arms(task):
    return len(TASKS[task]["robots"])


def lowdim_keys(task):
    """robomimic's low-dim keys, in diffusion_policy's concatenation order."""
    keys = ["object"]
    for i in range(n_arms(task)):
        keys += [f"robot{i}_eef_pos", f"robot{i}_eef_quat", f"robot{i}_gripper_qpos"]
    return keys


def controller_config(abs_action=False, abs_ref_frame="base"):
    cfg = load_composite_controller_config(controller="BASIC")
    cfg = copy.deepcopy(cfg)
    # load_composite_controller_config returns the arms flattened into body_parts["right"/"left"]
    # (basic.json nests them under body_parts.arms; robosuite moves them up when loading).
    for part in cfg["body_parts"].values():
        if not isinstance(part, dict) or part.get("type") != "OSC_POSE":
            continue
        arm = part
        if abs_action:
            arm["input_type"] = "absolute"
        arm["input_ref_frame"] = abs_ref_frame
    return cfg


def env_kwargs(task, abs_action=False, cameras=(), image_size=84, offscreen=False, abs_ref_frame="base"):
    """The keyword arguments of suite.make (without seed): what goes into a dataset's env_args."""
    spec = TASKS[task]
    kw = dict(robots=list(spec["robots"]), controller_configs=controller_config(abs_action, abs_ref_frame),
              control_freq=20, has_renderer=False, has_offscreen_renderer=bool(offscreen or cameras),
              use_camera_obs=bool(cameras), use_object_obs=True, reward_shaping=False, ignore_done=True,
              camera_names=list(cameras) if cameras else "agentview",
              camera_heights=image_size, camera_widths=image_size)
    if spec["env_configuration"]:
        kw["env_configuration"] = spec["env_configuration"]
    return kw


class Env:
    """One robosuite env of a task with seeded resets, robomimic-style observations, fast rendering."""

    def __init__(self, task, seed=0, abs_action=False, cameras=(), image_size=84, offscreen=False,
                 abs_ref_frame="base", fast_render=True, render_size=256):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r} (one of {sorted(TASKS)})")
        self.task, self.abs_action, self.cameras = task, abs_action, list(cameras or [])
        self.image_size, self.fast_render, self.render_size = image_size, fast_render, render_size
        self.abs_ref_frame = abs_ref_frame
        self.kwargs = env_kwargs(task, abs_action, self.cameras, image_size, offscreen, abs_ref_frame)
        with contextlib.redirect_stdout(sys.stderr):
            self.env = suite.make(TASKS[task]["env_name"], seed=seed, **self.kwargs)
        self.seed = seed
        self.raw_obs = None

    @property
    def action_dim(self):
        return self.env.action_dim

    # ------------------------------------------------------------------ reset / step
    def reset(self, seed):
        """Reset to the initial layout of `seed` (independent of this env's history). Returns obs."""
        self.env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        np.random.seed(seed % (2 ** 32))  # anything still drawing from numpy's global state
        with contextlib.redirect_stdout(sys.stderr):
            self.raw_obs = self.env.reset()
        self.seed = seed
        if self.kwargs["has_offscreen_renderer"]:
            self._tune_render()
            if self.cameras:
                self.raw_obs = self.env._get_observations(force_update=True)
        return self.obs()

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape[0] != self.env.action_dim:
            raise ValueError(f"action has {action.shape[0]} numbers, the env takes {self.env.action_dim}")
        if not np.all(np.isfinite(action)):
            raise ValueError("action has non-finite numbers")
        self.raw_obs, reward, done, info = self.env.step(action)
        return self.obs(), float(reward), bool(done), self.success()

    def success(self):
        return bool(self.env._check_success())

    # ------------------------------------------------------------------ observations
    def obs(self, raw=None):
        """robomimic's keys: object, robot{i}_eef_pos, robot{i}_eef_quat (xyzw), robot{i}_gripper_qpos (f64),
        and <camera>_image (u8 HxWx3, upright)."""
        raw = self.raw_obs if raw is None else raw
        out = {"object": np.asarray(raw["object-state"], dtype=np.float64)}
        for i in range(n_arms(self.task)):
            for k in ("eef_pos", "eef_quat", "gripper_qpos"):
                out[f"robot{i}_{k}"] = np.asarray(raw[f"robot{i}_{k}"], dtype=np.float64)
        for c in self.cameras:
            out[f"{c}_image"] = np.ascontiguousarray(raw[f"{c}_image"][::-1]).astype(np.uint8)
        return out

    def obs_shapes(self):
        if self.raw_obs is None:
            self.reset(self.seed)
        return {k: list(v.shape) for k, v in self.obs().items()}

    # ------------------------------------------------------------------ rendering
    def _tune_render(self):
        """Shadows, reflections and multisampling off, offscreen buffer no larger than needed: ~4x faster
        CPU rendering. The render context is rebuilt at every hard reset, so this runs after each reset."""
        if not self.fast_render:
            return
        sim = self.env.sim
        ctx = sim._render_context_offscreen
        if ctx is None:
            return
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        m = sim.model._model
        size = max(self.image_size if self.cameras else 0, self.render_size or 0, 64)
        if m.vis.quality.offsamples != 0 or m.vis.global_.offwidth != size or m.vis.global_.offheight != size:
            m.vis.quality.offsamples = 0
            m.vis.global_.offwidth = size
            m.vis.global_.offheight = size
            ctx.con.free()
            ctx._set_mujoco_context_and_buffers()

    def render(self, camera="agentview", size=None):
        """One upright RGB image (u8, size x size x 3) from `camera`."""
        size = size or self.render_size
        if self.env.sim._render_context_offscreen is None:
            raise RuntimeError("this env has no offscreen renderer (made without cameras/video)")
        img = self.env.sim.render(width=size, height=size, camera_name=camera)
        return np.ascontiguousarray(img[::-1])

    # ------------------------------------------------------------------ state
    def get_state(self):
        return np.asarray(self.env.sim.get_state().flatten(), dtype=np.float64)

    def model_xml(self):
        return self.env.sim.model.get_xml()

    # ------------------------------------------------------------------ controller goals
    def arm_controllers(self):
        return [r.composite_controller.part_controllers["right"] for r in self.env.robots]

    def goal_for_last_action(self, action, frame=None):
        """The absolute action equivalent to the delta `action` just stepped: per arm the controller's goal
        position (3), its orientation as axis-angle (3), and the gripper value (1), concatenated.
        Frame: the controller's reference frame (`base` by default, see module doc) or `world`."""
        frame = frame or self.abs_ref_frame
        action = np.asarray(action, dtype=np.float64).reshape(len(self.env.robots), -1)
        out = []
        for i, c in enumerate(self.arm_controllers()):
            pos, ori = np.array(c.goal_pos, dtype=np.float64), np.array(c.goal_ori, dtype=np.float64)
            if c.input_ref_frame == "base" and frame == "world":
                pos = c.origin_pos + c.origin_ori @ pos
                ori = c.origin_ori @ ori
            elif c.input_ref_frame == "world" and frame == "base":
                pos = c.origin_ori.T @ (pos - c.origin_pos)
                ori = c.origin_ori.T @ ori
            out.append(np.concatenate([pos, Rotation.from_matrix(ori).as_rotvec(), action[i, 6:7]]))
        return np.concatenate(out)

    def close(self):
        with contextlib.redirect_stdout(sys.stderr):
            self.env.close()


def make(task, seed=0, **kw):
    """An Env reset to `seed`."""
    e = Env(task, seed=seed, **kw)
    e.reset(seed)
    return e
