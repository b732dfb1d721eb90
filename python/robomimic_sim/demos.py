"""Scripted demonstrations written in robomimic's hdf5 layout (h5py).

    python -m robomimic_sim.demos --task can --style ph --episodes 100 --seed 0 --out can_ph.hdf5 \
        [--images] [--keep-failed] [--stats stats.json] [--max-steps N]

Episode i runs the expert on seed `--seed + i` (training seeds start at 0; evaluation uses 100000+).
Only successful episodes are written unless --keep-failed; demos are numbered demo_0, demo_1, ... in
the order written. Layout:

    data                 attrs: total (sum of num_samples), env_args (JSON: env_name, type = env_type = 1,
                                env_kwargs = suite.make's keyword arguments)
    data/demo_N          attrs: num_samples, model_file (MJCF XML), seed, success, style
      obs/<key>          per step before the action: object, robot{i}_eef_pos, robot{i}_eef_quat (xyzw),
                         robot{i}_gripper_qpos (f64); with --images <camera>_image (u8, N x 84 x 84 x 3, upright)
      next_obs/<key>     the same after the action
      actions            N x A f64, delta OSC_POSE actions in [-1, 1] (what the env was stepped with)
      actions_abs        N x A f64, per arm the controller's absolute goal after that action:
                         position (3, robot base frame), axis-angle (3, base frame), gripper (1)
      rewards, dones     N, f64 / i64: 1 at steps where _check_success() holds (the last step of a success)
      states             N x D f64, env.sim.get_state().flatten() before each action
    mask/train, mask/valid   demo names as bytes, the last 10 % (at least 1 when >= 2 demos) valid

Prints progress to stderr and a JSON summary (success rate over the attempted seeds, length
mean/min/max of the written demos) to stdout, and to --stats FILE when given.
"""

import argparse
import json
import sys
import time

import numpy as np

from . import envs, experts


def record_episode(env, task, seed, style, max_steps):
    env.reset(seed)
    ex = experts.make_expert(task, env, style=style, seed=seed)
    xml = env.model_xml()
    keys = None
    rec = {"obs": [], "next_obs": [], "actions": [], "actions_abs": [], "rewards": [], "dones": [], "states": []}
    obs = env.obs()
    ok = False
    for t in range(max_steps):
        rec["states"].append(env.get_state())
        a = ex.act(env.raw_obs)
        nobs, _, _, succ = env.step(a)
        rec["actions"].append(a)
        rec["actions_abs"].append(env.goal_for_last_action(a))
        rec["obs"].append(obs)
        rec["next_obs"].append(nobs)
        rec["rewards"].append(float(succ))
        rec["dones"].append(int(succ))
        obs = nobs
        if succ:
            ok = True
            break
    return ok, rec, xml


def write_demo(grp, rec, xml, seed, ok, style):
    n = len(rec["actions"])
    grp.attrs["num_samples"] = n
    grp.attrs["model_file"] = xml
    grp.attrs["seed"] = seed
    grp.attrs["success"] = bool(ok)
    grp.attrs["style"] = style
    grp.create_dataset("actions", data=np.asarray(rec["actions"], dtype=np.float64))
    grp.create_dataset("actions_abs", data=np.asarray(rec["actions_abs"], dtype=np.float64))
    grp.create_dataset("rewards", data=np.asarray(rec["rewards"], dtype=np.float64))
    grp.create_dataset("dones", data=np.asarray(rec["dones"], dtype=np.int64))
    grp.create_dataset("states", data=np.asarray(rec["states"], dtype=np.float64))
    for part in ("obs", "next_obs"):
        og = grp.create_group(part)
        for k in rec[part][0]:
            arr = np.stack([o[k] for o in rec[part]])
            if arr.dtype == np.uint8:
                og.create_dataset(k, data=arr, compression="gzip", compression_opts=4, chunks=(1,) + arr.shape[1:])
            else:
                og.create_dataset(k, data=arr.astype(np.float64))


def env_args(task, images):
    kw = envs.env_kwargs(task, abs_action=False, cameras=envs.TASKS[task]["cameras"] if images else ())
    return {"env_name": envs.TASKS[task]["env_name"], "type": 1, "env_type": 1, "env_kwargs": kw}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True, choices=sorted(envs.TASKS))
    ap.add_argument("--style", default="ph", choices=["ph", "mh"])
    ap.add_argument("--episodes", type=int, default=10, help="seeds tried (seed, seed+1, ...)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--images", action="store_true", help="also record the task's cameras at 84x84")
    ap.add_argument("--keep-failed", action="store_true")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="per episode (default: the task's evaluation max_steps, 500 for mh single-arm)")
    ap.add_argument("--stats", default=None, help="also write the JSON summary here")
    a = ap.parse_args(argv)
    if a.seed >= 100000:
        print("demos: warning: seeds >= 100000 are the evaluation seeds", file=sys.stderr)
    import h5py

    spec = envs.TASKS[a.task]
    max_steps = a.max_steps or spec["max_steps_mh" if a.style == "mh" else "max_steps"]
    cams = spec["cameras"] if a.images else ()
    env = envs.Env(a.task, seed=a.seed, cameras=cams)
    t0 = time.time()
    succ, lens, names, steps_total = [], [], [], 0
    with h5py.File(a.out, "w") as f:
        data = f.create_group("data")
        for i in range(a.episodes):
            s = a.seed + i
            t1 = time.time()
            ok, rec, xml = record_episode(env, a.task, s, a.style, max_steps)
            n = len(rec["actions"])
            steps_total += n
            succ.append(ok)
            if ok or a.keep_failed:
                name = f"demo_{len(names)}"
                write_demo(data.create_group(name), rec, xml, s, ok, a.style)
                names.append(name)
                lens.append(n)
            print(f"demos: {a.task} {a.style} seed {s}: success={ok} len={n} "
                  f"({'kept' if ok or a.keep_failed else 'dropped'}, {time.time() - t1:.1f}s) "
                  f"[{i + 1}/{a.episodes}]", file=sys.stderr, flush=True)
        data.attrs["total"] = int(sum(lens))
        data.attrs["env_args"] = json.dumps(env_args(a.task, a.images))
        n_valid = max(1, int(round(0.1 * len(names)))) if len(names) >= 2 else 0
        train, valid = names[: len(names) - n_valid], names[len(names) - n_valid:]
        f.create_dataset("mask/train", data=np.array([x.encode() for x in train], dtype="S"))
        f.create_dataset("mask/valid", data=np.array([x.encode() for x in valid], dtype="S"))
    env.close()
    wall = time.time() - t0
    stats = {"task": a.task, "style": a.style, "seeds": [a.seed, a.seed + a.episodes - 1], "episodes": a.episodes,
             "successes": int(sum(succ)), "success_rate": float(np.mean(succ)) if succ else 0.0,
             "demos_written": len(names), "len_mean": float(np.mean(lens)) if lens else None,
             "len_min": int(min(lens)) if lens else None, "len_max": int(max(lens)) if lens else None,
             "total_samples": int(sum(lens)), "max_steps": max_steps, "images": bool(a.images),
             "wall_s": round(wall, 1), "env_steps_per_s": round(steps_total / wall, 1) if wall > 0 else None,
             "out": a.out}
    print(json.dumps(stats))
    if a.stats:
        with open(a.stats, "w") as fh:
            json.dump(stats, fh, indent=1)


if __name__ == "__main__":
    main()
