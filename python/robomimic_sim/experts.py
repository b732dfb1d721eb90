"""Seeded scripted experts for lift, can, square and transport, in two styles.

They act on delta OSC_POSE actions (7 per arm, in [-1, 1]) and read only the observation (robosuite's
raw observation dict: object poses, eef poses, gripper and joint positions) and public env state that
does not change during an episode (bin/peg positions, the controller's base frame).

Styles (one `Operator` drawn per episode from the expert's seed):
- `ph` (proficient): one strategy per task, full speed, small action noise (std 0.02), no pauses.
- `mh` (mixed): each episode is a different "operator": speed 35-100 % of full, action noise
  std 0.03-0.08, random hesitations (the arm stops for 5-25 steps), a first approach that misses by
  2-4 cm and is corrected (30 % of episodes), and task strategies drawn per episode: grasp yaw
  variants (lift: either pair of cube faces; can: several wrist yaws), carrying paths (direct,
  high arc, a detour via a side waypoint), approach heights, release heights.

    python -m robomimic_sim.experts --task can --style ph --episodes 20 --seed 0
prints one line per episode and a JSON summary (success rate, lengths).
"""

import argparse
import json
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation as R

from . import envs

OPEN, CLOSE = -1.0, 1.0


def yaw_between(a, b, period):
    """Signed angle about +z rotating xy-vector a onto b, wrapped to [-period/2, period/2)."""
    ang = np.arctan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1])
    return (ang + period / 2) % period - period / 2


class Operator:
    """Per-episode style parameters."""

    def __init__(self, style, rng):
        if style not in ("ph", "mh"):
            raise ValueError(f"style must be ph or mh, got {style!r}")
        self.style, self.rng = style, rng
        if style == "ph":
            self.speed, self.noise, self.pause_p, self.miss_p = 1.0, 0.02, 0.0, 0.0
        else:
            self.speed = float(rng.uniform(0.35, 1.0))
            self.noise = float(rng.uniform(0.03, 0.08))
            self.pause_p = float(rng.choice([0.0, 0.01, 0.02]))
            self.miss_p = 0.3
        self.pause_left = 0

    def choice(self, options, ph_index=0):
        """Strategy choice: the first option for ph, a random one for mh."""
        if self.style == "ph":
            return options[ph_index]
        return options[int(self.rng.integers(len(options)))]

    def uniform(self, lo, hi, ph_value):
        return ph_value if self.style == "ph" else float(self.rng.uniform(lo, hi))

    def hesitate(self):
        """True while the operator pauses (mh only)."""
        if self.pause_left > 0:
            self.pause_left -= 1
            return True
        if self.pause_p > 0 and self.rng.random() < self.pause_p:
            self.pause_left = int(self.rng.integers(5, 26))
            return True
        return False


class ArmCtl:
    """Turns world-frame pose targets into one arm's delta action (in the controller's base frame)."""

    def __init__(self, env, arm):
        self.env, self.arm = env, arm
        c = env.arm_controllers()[arm]
        self.base_rot = np.array(c.origin_ori)  # base frame -> world, fixed for these fixed-base robots

    def action(self, obs, tgt_pos, tgt_rot, grip, op, gain=1.0):
        p = f"robot{self.arm}_"
        eef = obs[p + "eef_pos"]
        dp = (np.asarray(tgt_pos) - eef) / envs.POS_SCALE * gain
        lim = op.speed
        n = np.linalg.norm(dp)
        if n > lim:
            dp = dp * (lim / n)
        cur = R.from_quat(obs[p + "eef_quat"])
        dr = (tgt_rot * cur.inv()).as_rotvec() / envs.ROT_SCALE
        dr = np.clip(dr, -1, 1)
        a = np.concatenate([self.base_rot.T @ dp, self.base_rot.T @ dr])
        a = a + op.rng.normal(0.0, op.noise, 6)
        return np.concatenate([np.clip(a, -1, 1), [grip]])

    def hold(self, grip):
        return np.array([0, 0, 0, 0, 0, 0, grip], dtype=np.float64)


class PhaseExpert:
    """A phase machine for one arm. Subclasses define `plan(obs)` -> (tgt_pos, tgt_rot, grip, gain)."""

    task = None

    def __init__(self, env, obs, style="ph", seed=0, arm=0, op=None):
        self.env, self.style = env, style
        self.rng = np.random.default_rng(seed)
        self.op = op or Operator(style, self.rng)
        self.ctl = ArmCtl(env, arm)
        self.arm = arm
        self.phase, self.t, self.steps = "settle", 0, 0
        self.last_grip = OPEN
        self.setup(obs)

    def setup(self, obs):
        pass

    def goto(self, phase):
        self.phase, self.t = phase, 0

    def near(self, a, b, tol):
        return np.linalg.norm(np.asarray(a) - np.asarray(b)) < tol

    def act(self, obs):
        self.t += 1
        self.steps += 1
        if self.phase == "settle":  # let objects settle on the table for a few steps
            if self.t >= 5:
                self.goto(self.first_phase)
            return self.ctl.hold(OPEN)
        if self.phase not in self.no_pause_phases and self.op.hesitate():
            return self.ctl.hold(self.last_grip)
        tgt, rot, g, gain = self.plan(obs)
        self.last_grip = g
        return self.ctl.action(obs, tgt, rot, g, self.op, gain)

    first_phase = "above"
    no_pause_phases = ("grasp", "release", "lift")


# ---------------------------------------------------------------------------------------------- lift
class LiftExpert(PhaseExpert):
    task = "lift"

    def setup(self, obs):
        reef = R.from_quat(obs["robot0_eef_quat"])
        rc = R.from_quat(obs["cube_quat"])
        # fingers close along eef y: align it with one of the cube's face normals (90-deg symmetric);
        # ph takes the smallest turn, mh either pair of faces.
        d0 = yaw_between(reef.as_matrix()[:, 1], rc.as_matrix()[:, 1], np.pi / 2)
        d = self.op.choice([d0, d0 + np.pi / 2 if d0 < 0 else d0 - np.pi / 2])
        self.rot = R.from_rotvec([0, 0, d]) * reef
        self.hover = self.op.uniform(0.06, 0.14, 0.08)
        self.lift_z = self.op.uniform(0.08, 0.20, 0.12)
        self.miss = (self.op.rng.uniform(-1, 1, 2) * 0.03) if self.op.rng.random() < self.op.miss_p else None
        self.table_z = self.env.env.model.mujoco_arena.table_offset[2]

    def plan(self, obs):
        cube, eef = obs["cube_pos"], obs["robot0_eef_pos"]
        ph = self.phase
        if ph == "above":
            off = np.r_[self.miss, 0] if self.miss is not None else 0
            tgt = cube + np.r_[0, 0, self.hover] + off
            if self.near(tgt, eef, 0.015) and self.t > 5:
                if self.miss is not None:
                    self.miss = None  # noticed the miss: correct
                    self.t = 0
                else:
                    self.goto("descend")
            return tgt, self.rot, OPEN, 1.0
        if ph == "descend":
            tgt = cube + np.r_[0, 0, -0.002]
            if self.near(tgt, eef, 0.008) or self.t > 60:
                self.goto("grasp")
            return tgt, self.rot, OPEN, 1.0
        if ph == "grasp":
            if self.t > 10:
                self.goto("lift")
            return eef, self.rot, CLOSE, 1.0
        tgt = np.r_[eef[0], eef[1], self.table_z + self.lift_z]
        return tgt, self.rot, CLOSE, 1.0


# ---------------------------------------------------------------------------------------------- can
class CanExpert(PhaseExpert):
    task = "can"

    def setup(self, obs):
        env = self.env.env
        self.target = env.target_bin_placements[env.object_to_id["can"]].copy()
        reef = R.from_quat(obs["robot0_eef_quat"])
        yaw = self.op.choice([0.0, np.pi / 4, -np.pi / 4, np.pi / 2])
        self.rot = R.from_rotvec([0, 0, yaw]) * reef
        self.hover_z = self.op.uniform(1.00, 1.12, 1.05)
        self.path = self.op.choice(["direct", "high", "detour"])
        self.release_dz = self.op.uniform(0.08, 0.15, 0.12)
        self.above_dz = self.op.uniform(0.07, 0.14, 0.10)
        self.miss = (self.op.rng.uniform(-1, 1, 2) * 0.035) if self.op.rng.random() < self.op.miss_p else None
        self.waypoints = []

    def plan(self, obs):
        can, eef = obs["Can_pos"], obs["robot0_eef_pos"]
        ph = self.phase
        if ph == "above":
            off = np.r_[self.miss, 0] if self.miss is not None else 0
            tgt = can + np.r_[0, 0, self.above_dz] + off
            if self.near(tgt, eef, 0.012) and self.t > 3:
                if self.miss is not None:
                    self.miss, self.t = None, 0
                else:
                    self.goto("descend")
            return tgt, self.rot, OPEN, 1.0
        if ph == "descend":
            tgt = can + np.r_[0, 0, 0.005]
            if self.near(tgt, eef, 0.008) or self.t > 60:
                self.goto("grasp")
            return tgt, self.rot, OPEN, 1.0
        if ph == "grasp":
            if self.t > 12:
                self.goto("lift")
            return eef, self.rot, CLOSE, 1.0
        if ph == "lift":
            z = self.hover_z + (0.08 if self.path == "high" else 0.0)
            tgt = np.r_[eef[0], eef[1], z]
            if eef[2] > z - 0.02 or self.t > 60:
                self.goto("carry")
                goal = np.r_[self.target[0], self.target[1], self.hover_z]
                if self.path == "high":
                    mid = (np.r_[eef[0], eef[1], 0] + goal) / 2
                    self.waypoints = [np.r_[mid[0], mid[1], z], goal]
                elif self.path == "detour":
                    side = self.op.rng.uniform(0.06, 0.12) * (1 if self.op.rng.random() < 0.5 else -1)
                    mid = (np.r_[eef[0], eef[1], 0] + goal) / 2
                    self.waypoints = [np.r_[mid[0] + side, mid[1], self.hover_z], goal]
                else:
                    self.waypoints = [goal]
            return tgt, self.rot, CLOSE, 1.0
        if ph == "carry":
            tgt = self.waypoints[0]
            tol = 0.02 if len(self.waypoints) == 1 else 0.04
            if self.near(tgt[:2], eef[:2], tol) or self.t > 100:
                if len(self.waypoints) > 1:
                    self.waypoints.pop(0)
                    self.t = 0
                else:
                    self.goto("lower")
            return tgt, self.rot, CLOSE, 1.0
        if ph == "lower":
            tgt = np.r_[self.target[0], self.target[1], self.target[2] + self.release_dz]
            if self.near(tgt, eef, 0.02) or self.t > 60:
                self.goto("release")
            return tgt, self.rot, CLOSE, 1.0
        if ph == "release":
            if self.t > 10:
                self.goto("retreat")
            return eef, self.rot, OPEN, 1.0
        return np.r_[eef[0], eef[1], self.hover_z], self.rot, OPEN, 1.0


# ---------------------------------------------------------------------------------------------- square
HANDLE_OFFSET = np.array([0.054, 0.0, 0.0])  # handle site in the nut's frame (square-nut.xml)


class SquareExpert(PhaseExpert):
    task = "square"
    no_pause_phases = ("grasp", "release", "lift", "lower")

    def setup(self, obs):
        env = self.env.env
        self.peg = env.sim.data.body_xpos[env.peg1_body_id].copy()
        self.base = env.sim.data.body_xpos[env.sim.model.body_name2id(env.robots[0].robot_model.root_body)].copy()
        self.rot_grasp = self.rot_place = self.anchor = None
        self.integ = np.zeros(3)
        self.handle_off = np.array([self.op.uniform(0.045, 0.060, 0.054), 0.0, 0.0])
        self.above_dz = self.op.uniform(0.07, 0.14, 0.10)
        self.carry_z = self.op.uniform(1.00, 1.05, 1.00)  # nut-centre height while carrying (peg top 0.95)
        self.path = self.op.choice(["direct", "detour"])
        self.miss = (self.op.rng.uniform(-1, 1, 2) * 0.03) if self.op.rng.random() < self.op.miss_p else None
        self.retries = 0

    def plan(self, obs):
        eef = obs["robot0_eef_pos"]
        reef = R.from_quat(obs["robot0_eef_quat"])
        nut = obs["SquareNut_pos"]
        rnut = R.from_quat(obs["SquareNut_quat"])
        handle = nut + rnut.apply(self.handle_off)
        ph = self.phase
        if self.rot_grasp is None:
            # fingers across the handle (180-deg symmetric); pick the yaw keeping joint 7 near its centre
            d0 = yaw_between(reef.as_matrix()[:, 1], rnut.as_matrix()[:, 1], np.pi)
            q = obs["robot0_joint_pos"]
            dq1 = np.arctan2(handle[1] - self.base[1], handle[0] - self.base[0]) - q[0]
            d = min((d0 - np.pi, d0, d0 + np.pi), key=lambda c: abs(q[6] + dq1 - c))
            self.rot_grasp = R.from_rotvec([0, 0, d]) * reef
        rot = self.rot_grasp
        if ph == "above":
            off = np.r_[self.miss, 0] if self.miss is not None else 0
            tgt = handle + np.r_[0, 0, self.above_dz] + off
            if self.near(tgt, eef, 0.01) and self.t > 15:
                if self.miss is not None:
                    self.miss, self.t = None, 5
                else:
                    self.goto("descend")
            return tgt, rot, OPEN, 1.0
        if ph == "descend":
            if self.near(handle, eef, 0.006) or self.t > 50:
                self.goto("grasp")
            return handle, rot, OPEN, 1.0
        if ph == "grasp":
            if self.t > 12:
                if np.sum(np.abs(obs["robot0_gripper_qpos"])) < 0.01:  # closed on nothing: retry
                    self.goto("reopen")
                    self.rot_grasp = None
                    self.retries += 1
                else:
                    self.goto("lift")
            return eef, rot, CLOSE, 1.0
        if ph == "reopen":
            if self.t > 15:
                self.goto("above")
            return np.r_[eef[0], eef[1], handle[2] + 0.10], rot, OPEN, 1.0
        if ph == "lift":
            if self.anchor is None:
                self.anchor = eef[:2].copy()
            tgt = np.r_[self.anchor, eef[2] + self.carry_z - nut[2]]
            if nut[2] > self.carry_z - 0.01 or self.t > 60:
                # turn about z so the nut's yaw is a multiple of 90 deg; skip yaws leaving the handle
                # pointing +x (out of reach) or pushing joint 7 past its limit
                nx = rnut.as_matrix()[:, 0]
                d0 = yaw_between(nx, [1, 0, 0], np.pi / 2)
                psi = np.arctan2(nx[1], nx[0])
                q = obs["robot0_joint_pos"]
                dq1 = np.arctan2(self.peg[1] - self.base[1], self.peg[0] - self.base[0]) - q[0]
                cands = [d0 + k * np.pi / 2 for k in range(-2, 3)]
                ok = [c for c in cands if np.cos(psi + c) < 0.5 and abs(q[6] + dq1 - c) < np.radians(155)]
                d = min(ok, key=abs) if ok else d0
                self.rot_place = R.from_rotvec([0, 0, d]) * reef
                self.waypoint = None
                if self.path == "detour":
                    self.waypoint = np.r_[(nut[0] + self.peg[0]) / 2 - 0.06, (nut[1] + self.peg[1]) / 2]
                self.goto("carry")
            return tgt, rot, CLOSE, 1.0
        if ph in ("carry", "lower"):
            rot = self.rot_place
            goal_xy = self.peg[:2] if self.waypoint is None else self.waypoint
            off = np.r_[goal_xy - nut[:2], 0.0]
            if self.waypoint is not None:
                if np.linalg.norm(off[:2]) < 0.03 or self.t > 60:
                    self.waypoint, self.t = None, 0
                tgt = eef + off
                tgt[2] = eef[2] + self.carry_z - nut[2]
                return tgt, rot, CLOSE, 1.0
            self.integ = np.clip(self.integ + 0.1 * off, -0.03, 0.03)
            off = off + self.integ
            tgt = eef + off
            if ph == "carry":
                tgt[2] = eef[2] + self.carry_z - nut[2]
                if np.linalg.norm(self.peg[:2] - nut[:2]) < 0.004 and self.t > 10:
                    self.goto("lower")
            else:
                tgt[2] = eef[2] - 0.01
                if np.linalg.norm(self.peg[:2] - nut[:2]) > 0.006 and nut[2] > 0.96:
                    tgt[2] = eef[2]
                if nut[2] < 0.855 or self.t > 120:
                    self.goto("release")
            return tgt, rot, CLOSE, 1.0
        if ph == "release":
            if self.t > 10:
                self.goto("retreat")
            return eef, reef, OPEN, 1.0
        return np.r_[eef[0], eef[1], 1.02], reef, OPEN, 1.0


# ---------------------------------------------------------------------------------------------- transport
class _Script:
    """One arm's sequence of steps; each step: (name, target(obs)->pos, grip, done(obs, t, tgt), timeout[, rot(obs)]).
    `done` returns True (next step), False (stay) or a step name to jump to (a retry)."""

    def __init__(self, steps):
        self.steps, self.i, self.t = steps, 0, 0
        self.index = {s[0]: k for k, s in enumerate(steps)}

    @property
    def name(self):
        return self.steps[self.i][0] if self.i < len(self.steps) else "done"

    def current(self, obs):
        """(target position, grip, rotation or None) for this step, or None when the script is over."""
        self.t += 1
        if self.i >= len(self.steps):
            return None
        step = self.steps[self.i]
        name, tgt_fn, grip, done_fn, timeout = step[:5]
        rot = step[5](obs) if len(step) > 5 and step[5] is not None else None
        tgt = tgt_fn(obs)
        d = done_fn(obs, self.t, tgt)
        if isinstance(d, str):
            self.i, self.t = self.index[d], 0
        elif d or self.t > timeout:
            self.i, self.t = self.i + 1, 0
        return tgt, grip, rot


class TransportExpert:
    """Two arms, delta actions in each robot's base frame (the bases are rotated +-90 deg about z).

    robot0 (start table, y < 0): lifts the lid off the start bin and puts it down beside the bin,
    grasps the hammer's handle near its -y end (the handle lies roughly along y, +-30 deg), lifts it,
    turns it about z so the handle points along y and carries it to the hand-over point over the gap
    between the tables: the handle's centre near y = 0, robot0's hand at y ~ -0.07, so the handle
    reaches across to robot1. robot1 (target table, y > 0), meanwhile: trash cube from the target bin
    into the trash bin, then waits above the hand-over point. Hand-over: robot1 grasps the handle
    straight down near its +y end (~0.13 m from robot0's grasp), robot0 opens only once robot1 has
    closed on it and backs off upwards, and robot1 carries the hammer over the target bin, lowers it
    to just above the walls and lets go. Success (robosuite's `_check_success`): a hammer geom touching
    the target bin's base and the trash touching the trash bin's base.

    Why it works where straight-down grasps everywhere did not: both arms reach y = -+0.05 at z
    1.05-1.25 within 1 mm from their reset posture (measured), but with the gripper straight down near
    the robot the wrist self-motion drifts (see `pitch` below) and, after the lid, robot0 was twisted
    against joints 6 and 7 and stopped at y ~ -0.28. A grasp that closes on nothing (gripper fully
    shut) is retried, for either arm. mh varies the tilt, the hand-over point, grasp points along the
    handle, approach and carrying heights, lid drop spot, robot1's waiting pose and carrying path
    (direct or a high waypoint), plus the common speed (here 50-100 %) / noise / hesitation /
    first-approach-miss operator traits."""

    task = "transport"
    # phases in which an operator never pauses (grasps, the hand-over and releases)
    _no_pause = ("lid_grasp", "ham_grasp", "ham_check", "ham_hold", "ham_release", "ho_grasp", "ho_wait",
                 "tr_grasp", "release", "lid_release", "tr_release")

    def __init__(self, env, obs, style="ph", seed=0):
        self.env, self.style = env, style
        self.rng = np.random.default_rng(seed)
        self.op = Operator(style, self.rng)
        self.op1 = Operator(style, np.random.default_rng(seed + 7919))  # the second arm's operator traits
        if style == "mh":
            # one pace per demonstration, as one person drives both arms; transport is long (two arms
            # in sequence), so the slowest operators are left out to fit the 700-step limit
            self.op.speed = self.op1.speed = float(self.rng.uniform(0.5, 1.0))
        self.ctl = [ArmCtl(env, 0), ArmCtl(env, 1)]
        op = self.op
        # near the robot (lid, trash, picking the hammer) the grippers point down tilted back towards
        # their own base by `pitch` about the finger axis: straight down, the forearm and the flange are
        # nearly aligned there (joint 6 near pi), the wrist self-motion (joints 5 and 7) drifts freely
        # under OSC and the arm ends up twisted against joint limits and cannot reach the hand-over
        # point. robot0 keeps its tilt while it holds the hammer (untilting would tilt the handle with
        # it); robot1 takes the handle straight down (the tilt costs reach).
        self.pitch = op.uniform(0.30, 0.45, 0.35)
        self.rot_down = [R.from_quat(obs[f"robot{i}_eef_quat"]) for i in (0, 1)]  # straight down (reset)
        self.rot = [R.from_rotvec([sgn * self.pitch, 0, 0]) * r for r, sgn in zip(self.rot_down, (-1.0, 1.0))]
        self.steps = 0
        # hand-over: where the handle's centre is held; grasp distances from the handle centre
        self.ho = np.array([op.uniform(-0.04, 0.08, 0.02), op.uniform(-0.02, 0.02, 0.0), op.uniform(1.08, 1.16, 1.12)])
        self.g0 = op.uniform(0.06, 0.075, 0.07)   # robot0 grasps at the -y end, this far from the centre
        self.g1 = op.uniform(0.05, 0.065, 0.06)   # robot1 at the +y end
        # approach heights above the trash and the handle (both lie inside bins 0.15 m deep): clear of the walls
        self.above_dz = op.uniform(0.13, 0.17, 0.15)
        self.lift_z = op.uniform(1.05, 1.15, 1.08)
        self.carry_z = op.uniform(1.02, 1.12, 1.05)   # robot1 carrying height of the handle
        self.drop_z = op.uniform(0.95, 1.00, 0.97)    # handle height when robot1 lets go (bin walls top 0.956)
        self.lid_drop = np.array([op.choice([-0.15, -0.05]), op.uniform(-0.50, -0.42, -0.46)])
        self.standby = np.array([op.uniform(-0.05, 0.10, 0.02), op.uniform(0.18, 0.30, 0.25), op.uniform(1.15, 1.25, 1.20)])
        self.path1 = op.choice(["direct", "high"])
        self.miss0 = (op.rng.uniform(-1, 1, 2) * 0.03) if op.rng.random() < op.miss_p else None
        self.rot0_grasp = self.rot0_carry = self.rot1_grasp = None
        self.r1_closed = False
        self.retries = self.retries1 = 0
        self._latched = {}
        self.arm0 = self._script0()
        self.arm1 = self._script1()

    # the handle axis (payload local z, s > 0 towards the head) and points along it
    @staticmethod
    def _axis(obs):
        return R.from_quat(obs["payload_quat"]).as_matrix()[:, 2]

    def _end(self, obs, dist, sign):
        """The handle point `dist` from its centre towards -y (sign -1) or +y (sign +1)."""
        ax = self._axis(obs)
        s = dist * sign * (1.0 if ax[1] >= 0 else -1.0)
        return obs["payload_pos"] + s * ax

    def _yaw_rot(self, i, axis, r0=None):
        """Arm i's rotation `r0` (default: tilted down) turned about z so eef x is along `axis` (the fingers,
        eef y, across it), and that turn."""
        r0 = self.rot[i] if r0 is None else r0
        d0 = yaw_between(r0.as_matrix()[:, 0], axis, np.pi)
        return R.from_rotvec([0, 0, d0]) * r0, d0

    def _latch(self, key, fn):
        if key not in self._latched:
            self._latched[key] = fn()
        return self._latched[key]

    def _closed_on_nothing(self, i, obs):
        return float(np.sum(np.abs(obs[f"robot{i}_gripper_qpos"]))) < 0.01

    def _script0(self):
        E = "robot0_eef_pos"
        near = lambda tol, tmin=0: (lambda o, t, g: np.linalg.norm(g - o[E]) < tol and t > tmin)
        after = lambda n: (lambda o, t, g: t > n)
        here = lambda o: o[E]
        lid = lambda dz: (lambda o: o["lid_handle_pos"] + np.r_[0, 0, dz])

        def grasp_rot(o):
            if self.rot0_grasp is None:
                self.rot0_grasp, self.yaw0 = self._yaw_rot(0, self._axis(o))
            return self.rot0_grasp

        def carry_rot(o):
            if self.rot0_carry is None:  # turned about z so the handle points along y (tilt kept: the
                d = yaw_between(self._axis(o), [0, 1, 0], np.pi)  # handle turns with the hand, stays level)
                self.rot0_carry = R.from_rotvec([0, 0, d]) * self.rot0_grasp
            return self.rot0_carry

        def ham_above(o):
            off = np.r_[self.miss0, 0] if self.miss0 is not None else 0
            return self._end(o, self.g0, -1) + np.r_[0, 0, self.above_dz] + off

        def ham_above_done(o, t, g):
            if np.linalg.norm(g - o[E]) < 0.012 and t > 5:
                if self.miss0 is not None:  # noticed the miss: correct it
                    self.miss0 = None
                    return False
                return True
            return False

        def ham_check(o, t, g):
            if t < 2:
                return False
            if self._closed_on_nothing(0, o) and self.retries < 3:
                self.retries += 1
                self.rot0_grasp = None
                return "ham_reopen"
            return "ham_lift"

        def ham_lifted(o, t, g):
            return o["payload_pos"][2] > self.lift_z - 0.05 and t > 5

        def ho_target(o):  # robot0's eef, so that the handle centre is at self.ho with the handle along y
            return self.ho + np.r_[0, -self.g0, 0]

        return _Script([
            ("settle", here, OPEN, after(5), 5),
            ("lid_above", lid(0.08), OPEN, near(0.012), 80),
            ("lid_descend", lid(0.0), OPEN, near(0.007), 50),
            ("lid_grasp", here, CLOSE, after(12), 12),
            ("lid_lift", lambda o: self._latch("lid_up", lambda: np.r_[o[E][:2], 1.12]), CLOSE, near(0.02), 60),
            ("lid_carry", lambda o: np.r_[self.lid_drop, 1.12], CLOSE, near(0.03), 100),
            ("lid_lower", lambda o: np.r_[self.lid_drop, 0.98], CLOSE, near(0.02), 60),
            ("lid_release", here, OPEN, after(8), 8),
            ("lid_up", lambda o: self._latch("lid_clear", lambda: np.r_[o[E][:2], 1.10]), OPEN, near(0.03), 40),
            ("ham_above", ham_above, OPEN, ham_above_done, 100, grasp_rot),
            ("ham_descend", lambda o: self._end(o, self.g0, -1) + np.r_[0, 0, -0.002], OPEN, near(0.007), 60, grasp_rot),
            ("ham_grasp", here, CLOSE, after(12), 12, grasp_rot),
            ("ham_check", here, CLOSE, ham_check, 5, grasp_rot),
            ("ham_reopen", lambda o: np.r_[o[E][:2], o["payload_pos"][2] + 0.10], OPEN,
             lambda o, t, g: "ham_above" if t > 15 else False, 20),
            ("ham_lift", lambda o: self._latch("ham_up", lambda: np.r_[o[E][:2], self.lift_z]), CLOSE, ham_lifted, 80,
             grasp_rot),
            ("ham_carry", ho_target, CLOSE, near(0.015, 10), 150, carry_rot),
            ("ham_hold", ho_target, CLOSE, lambda o, t, g: self.r1_closed, 400, carry_rot),
            ("ham_release", here, OPEN, after(10), 10, carry_rot),
            ("ham_clear", lambda o: self._latch("clear", lambda: o[E] + np.r_[0, 0, 0.08]), OPEN, near(0.02), 40,
             carry_rot),
            ("retreat", lambda o: np.r_[o[E][0], -0.30, 1.15], OPEN, near(0.03), 400),
        ])

    def _script1(self):
        E = "robot1_eef_pos"
        near = lambda tol, tmin=0: (lambda o, t, g: np.linalg.norm(g - o[E]) < tol and t > tmin)
        after = lambda n: (lambda o, t, g: t > n)
        here = lambda o: o[E]
        up = lambda z: (lambda o: np.r_[o[E][:2], z])
        trash = lambda dz: (lambda o: o["trash_pos"] + np.r_[0, 0, dz])
        tbin = lambda z: (lambda o: np.r_[o["trash_bin_pos"][:2], z])

        def grasp_rot(o):
            if self.rot1_grasp is None:  # straight down at the hand-over
                self.rot1_grasp, _ = self._yaw_rot(1, self._axis(o), self.rot_down[1])
            return self.rot1_grasp

        ready = lambda o, t, g: self.arm0.name == "ham_hold" and self.arm0.t > 5 and t > 5

        def closed(o, t, g):
            if t < 12:
                return False
            if self._closed_on_nothing(1, o) and self.retries1 < 3:  # missed the handle: again
                self.retries1 += 1
                self.rot1_grasp = None
                return "ho_reopen"
            self.r1_closed = True
            return True

        def by_payload(z):
            """eef target moving the handle centre over the target bin at height z."""
            def f(o):
                d = np.r_[o["target_bin_pos"][:2] - o["payload_pos"][:2], z - o["payload_pos"][2]]
                return o[E] + d
            return f

        def over_bin(o, t, g):
            return np.linalg.norm(o["payload_pos"][:2] - o["target_bin_pos"][:2]) < 0.03 and t > 5

        def high_mid(o):
            tb = o["target_bin_pos"]
            return self._latch("mid1", lambda: np.r_[(o[E][0] + tb[0]) / 2, (o[E][1] + tb[1]) / 2, o[E][2] + 0.08])

        carry = [("carry_mid", high_mid, CLOSE, near(0.04), 80, grasp_rot)] if self.path1 == "high" else []
        return _Script([
            ("settle", here, OPEN, after(5), 5),
            ("tr_above", trash(self.above_dz), OPEN, near(0.012), 80),
            ("tr_descend", trash(-0.003), OPEN, near(0.007), 50),
            ("tr_grasp", here, CLOSE, after(12), 12),
            ("tr_lift", up(1.05), CLOSE, near(0.02), 60),
            ("tr_carry", tbin(1.05), CLOSE, near(0.02), 100),
            ("tr_lower", tbin(0.95), CLOSE, near(0.02), 40),
            ("tr_release", here, OPEN, after(8), 8),
            ("standby", lambda o: self.standby, OPEN, ready, 600),
            ("ho_above", lambda o: self._end(o, self.g1, +1) + np.r_[0, 0, 0.08], OPEN, near(0.012, 3), 100, grasp_rot),
            ("ho_descend", lambda o: self._end(o, self.g1, +1) + np.r_[0, 0, -0.002], OPEN, near(0.007), 60, grasp_rot),
            ("ho_grasp", here, CLOSE, closed, 15, grasp_rot),
            ("ho_wait", here, CLOSE, lambda o, t, g: self.arm0.name in ("ham_clear", "retreat", "done") and t > 5, 80,
             grasp_rot),
            *carry,
            ("carry", by_payload(self.carry_z), CLOSE, over_bin, 200, grasp_rot),
            ("lower", by_payload(self.drop_z), CLOSE, lambda o, t, g: o["payload_pos"][2] < self.drop_z + 0.015, 60,
             grasp_rot),
            ("release", here, OPEN, after(10), 10, grasp_rot),
            ("up", up(1.10), OPEN, lambda o, t, g: False, 10 ** 6, grasp_rot),  # the end: stays up
            # reached only by a jump (a missed hand-over grasp): open, back up, try again
            ("ho_reopen", lambda o: self._latch(f"reopen{self.retries1}", lambda: o[E] + np.r_[0, 0, 0.08]), OPEN,
             lambda o, t, g: "ho_above" if t > 12 else False, 20),
        ])

    @property
    def phase(self):
        return f"{self.arm0.name}/{self.arm1.name}"

    def act(self, obs):
        self.steps += 1
        out = []
        for i, (sc, op) in enumerate(((self.arm0, self.op), (self.arm1, self.op1))):
            if sc.name not in self._no_pause and op.hesitate():
                out.append(self.ctl[i].hold(CLOSE if self._holding(i) else OPEN))
                continue
            cur = sc.current(obs)
            if cur is None:
                out.append(self.ctl[i].hold(OPEN))
                continue
            tgt, g, rot = cur
            out.append(self.ctl[i].action(obs, tgt, rot if rot is not None else self.rot[i], g, op))
        return np.concatenate(out)

    def _holding(self, i):
        n = (self.arm0 if i == 0 else self.arm1).name
        hold0 = ("lid_grasp", "lid_lift", "lid_carry", "lid_lower", "ham_grasp", "ham_check", "ham_lift", "ham_carry",
                 "ham_hold")
        hold1 = ("tr_grasp", "tr_lift", "tr_carry", "tr_lower", "ho_grasp", "ho_wait", "carry_mid", "carry", "lower")
        return n in (hold0 if i == 0 else hold1)


EXPERTS = {"lift": LiftExpert, "can": CanExpert, "square": SquareExpert, "transport": TransportExpert}


def make_expert(task, env, style="ph", seed=0):
    """The expert for `task` on `env` (an envs.Env just reset), seeded by `seed`."""
    return EXPERTS[task](env, env.env._get_observations(), style=style, seed=seed)


def raw_obs(env):
    return env.raw_obs


def run_episode(env, task, seed, style="ph", max_steps=None, on_step=None):
    """Resets `env` to `seed`, runs the expert until success or max_steps. Returns (success, steps)."""
    max_steps = max_steps or envs.TASKS[task]["max_steps_mh" if style == "mh" else "max_steps"]
    env.reset(seed)
    ex = make_expert(task, env, style=style, seed=seed)
    ok = False
    for t in range(max_steps):
        a = ex.act(env.raw_obs)
        if on_step is not None:
            on_step(t, a)
        _, _, _, succ = env.step(a)
        if on_step is not None:
            on_step(t, None)
        if succ:
            ok = True
            break
    return ok, t + 1, ex


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, choices=sorted(envs.TASKS))
    ap.add_argument("--style", default="ph", choices=["ph", "mh"])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=None)
    a = ap.parse_args(argv)
    env = envs.Env(a.task, seed=a.seed)
    succ, lens, t0 = [], [], time.time()
    for s in range(a.seed, a.seed + a.episodes):
        t1 = time.time()
        ok, n, ex = run_episode(env, a.task, s, a.style, a.max_steps)
        succ.append(ok)
        lens.append(n)
        print(f"seed {s}: success={ok} len={n} phase={getattr(ex, 'phase', '?')} ({time.time() - t1:.1f}s)",
              file=sys.stderr, flush=True)
    ok_lens = [n for n, o in zip(lens, succ) if o]
    print(json.dumps({"task": a.task, "style": a.style, "seeds": [a.seed, a.seed + a.episodes - 1],
                      "episodes": a.episodes, "successes": int(sum(succ)), "success_rate": float(np.mean(succ)),
                      "len_success_mean": float(np.mean(ok_lens)) if ok_lens else None,
                      "len_success_min": int(min(ok_lens)) if ok_lens else None,
                      "len_success_max": int(max(ok_lens)) if ok_lens else None,
                      "wall_s": round(time.time() - t0, 1)}))


if __name__ == "__main__":
    main()
