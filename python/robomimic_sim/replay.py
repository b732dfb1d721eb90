"""Replay check: re-run a demo's stored actions from its stored first state and measure how far the
sim state drifts from the recorded states, under several ways of restoring the env.

    python -m robomimic_sim.replay FILE.hdf5 [--demo demo_0] [--other-seed 12345] [--json OUT]

Cases (each prints the first step whose state differs by more than 1e-9, the error after step 1,
the max error over the episode, and whether the replay succeeds):
  same_seed            env reset with the demo's own seed, then set_state_from_flattened(states[0])
  other_seed           env reset with another seed, then set_state_from_flattened(states[0])
  other_seed_xml       as other_seed, after reset_from_xml_string(model_file)
  other_seed_ctrl      as other_seed, and the arm controllers' nullspace posture target
                       (`initial_joint`, set from the robot's randomised initial joints at reset) reset
                       to the joint positions in states[0] (`update_initial_joints`)
  other_seed_xml_ctrl  both
  abs_same_seed        absolute OSC input, same seed: step `actions_abs` (does it reach success?)
  abs_other_seed_ctrl  absolute input, other seed, controller target restored
The state compared is the flattened sim state without its time entry [0].
"""

import argparse
import contextlib
import json
import sys

import numpy as np

from . import envs


def restore(env, state, xml=None, ctrl=False):
    sim = env.env.sim
    if xml is not None:
        with contextlib.redirect_stdout(sys.stderr):
            env.env.reset_from_xml_string(xml)
        env.env.sim.reset()
        sim = env.env.sim
    sim.set_state_from_flattened(state)
    sim.forward()
    if ctrl:
        for c in env.arm_controllers():
            c.update_initial_joints(np.array(sim.data.qpos[c.qpos_index]))
    for r in env.env.robots:  # controller state follows the restored sim state
        r.composite_controller.update_state()
        r.composite_controller.reset()


def replay(env, S, A):
    err, first, ok = [], None, False
    for t, a in enumerate(A):
        e = float(np.abs(env.get_state()[1:] - S[t][1:]).max())
        err.append(e)
        if first is None and e > 1e-9:
            first = t
        env.step(a)
        ok = ok or env.success()
    return {"first_divergence_step": first, "err_step1": err[1] if len(err) > 1 else None,
            "max_err": max(err), "err_last": err[-1], "success": ok, "steps": len(A)}


def check(path, demo="demo_0", other_seed=12345):
    import h5py
    with h5py.File(path, "r") as f:
        meta = json.loads(f["data"].attrs["env_args"])
        g = f[f"data/{demo}"]
        S, A = g["states"][()], g["actions"][()]
        Aabs = g["actions_abs"][()] if "actions_abs" in g else None
        xml = g.attrs["model_file"]
        xml = xml.decode() if isinstance(xml, bytes) else xml
        seed = int(g.attrs["seed"]) if "seed" in g.attrs else 0
    task = envs.ENV_NAME_TO_TASK[meta["env_name"]]
    out = {"file": path, "demo": demo, "task": task, "seed": seed, "other_seed": other_seed}
    cases = [("same_seed", seed, False, False), ("other_seed", other_seed, False, False),
             ("other_seed_xml", other_seed, True, False), ("other_seed_ctrl", other_seed, False, True),
             ("other_seed_xml_ctrl", other_seed, True, True)]
    env = envs.Env(task, seed=seed)
    for name, s, use_xml, ctrl in cases:
        env.reset(s)
        restore(env, S[0], xml if use_xml else None, ctrl)
        out[name] = replay(env, S, A)
        print(f"replay {name}: {out[name]}", file=sys.stderr, flush=True)
    env.close()
    if Aabs is not None:
        envA = envs.Env(task, seed=seed, abs_action=True)
        for name, s, ctrl in (("abs_same_seed", seed, False), ("abs_other_seed_ctrl", other_seed, True)):
            envA.reset(s)
            restore(envA, S[0], None, ctrl)
            out[name] = replay(envA, S, Aabs)
            print(f"replay {name}: {out[name]}", file=sys.stderr, flush=True)
        envA.close()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file")
    ap.add_argument("--demo", default="demo_0")
    ap.add_argument("--other-seed", type=int, default=12345)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    out = check(a.file, a.demo, a.other_seed)
    print(json.dumps(out))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
