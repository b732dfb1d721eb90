"""Writes the robomimic hdf5 fixtures of crates/robomimic/tests/hdf5.rs.

    python3 -m venv /tmp/h5venv && /tmp/h5venv/bin/pip install h5py numpy
    /tmp/h5venv/bin/python python/make_robomimic_hdf5_fixture.py crates/robomimic/tests/data

OUT_DIR/robomimic_fixture.hdf5: a small file in robomimic's layout, written with h5py as
robomimic's own scripts write it (docs/datasets/overview.md; our write_robomimic_hdf5.py):
  data                 attrs total, env_args (JSON str)
  data/demo_{0,2,10}   (3, 2 and 2 steps; demo_10 sorts after demo_2) attrs num_samples, model_file
      actions (N, 7) f64, actions_abs (N, 7) f64, rewards (N,) f64, dones (N,) int64,
      states (N, 12) f64,
      obs/object (N, 10) f64, obs/robot0_eef_pos (N, 3) f64, obs/robot0_eef_quat (N, 4) f64,
      obs/robot0_gripper_qpos (N, 2) f64, obs/robot0_joint_pos (N, 7) f32,
      obs/agentview_image (N, 8, 8, 3) u8, obs/robot0_eye_in_hand_image (N, 84, 84, 3) u8 (gzip),
      next_obs/<the same keys, but not the 84x84 one>
  mask/train [demo_0, demo_10], mask/valid [demo_2]   (numpy S strings, as robomimic writes them)
Random values (seeded), so that any mix-up of keys, demos, axes or dtypes shows.

OUT_DIR/robomimic_fixture.json: what h5py reads back from that file: every array as its dtype,
shape and raw little-endian C-order bytes in hex, and the attributes and masks.

OUT_DIR/robomimic_bad_env_args.hdf5: the same layout with one demo, but env_args stored as
fixed-length bytes that are not UTF-8.
"""
import json
import os
import sys

import h5py
import numpy as np

out_dir = sys.argv[1]
os.makedirs(out_dir, exist_ok=True)
rng = np.random.default_rng(22)

ENV_ARGS = {
    "env_name": "PickPlaceCan",
    "type": 1,
    "env_kwargs": {
        "robots": ["Panda"],
        "control_freq": 20,
        "has_renderer": False,
        "has_offscreen_renderer": True,
        "use_camera_obs": True,
        "camera_names": ["agentview", "robot0_eye_in_hand"],
        "camera_heights": 84,
        "camera_widths": 84,
        "reward_shaping": False,
        "ignore_done": True,
        "controller_configs": {"type": "BASIC", "body_parts": {"right": {"type": "OSC_POSE", "input_type": "delta"}}},
    },
}
LENGTHS = {"demo_0": 3, "demo_2": 2, "demo_10": 2}


def low_dim(n, d, dtype=np.float64):
    return rng.normal(size=(n, d)).astype(dtype)


def images(n, size):
    return rng.integers(0, 256, size=(n, size, size, 3), dtype=np.uint8)


path = os.path.join(out_dir, "robomimic_fixture.hdf5")
with h5py.File(path, "w") as f:
    data = f.create_group("data")
    for name, n in LENGTHS.items():
        g = data.create_group(name)
        g.attrs["num_samples"] = n
        g.attrs["model_file"] = "<mujoco model=\"fixture %s\"><worldbody/></mujoco>" % name
        g.create_dataset("actions", data=rng.uniform(-1, 1, size=(n, 7)))
        g.create_dataset("actions_abs", data=rng.uniform(-1, 1, size=(n, 7)))
        g.create_dataset("rewards", data=np.arange(n, dtype=np.float64) / n)
        g.create_dataset("dones", data=(np.arange(n) == n - 1).astype(np.int64))
        g.create_dataset("states", data=low_dim(n, 12))
        for part in ("obs", "next_obs"):
            og = g.create_group(part)
            og.create_dataset("object", data=low_dim(n, 10))
            og.create_dataset("robot0_eef_pos", data=low_dim(n, 3))
            og.create_dataset("robot0_eef_quat", data=low_dim(n, 4))
            og.create_dataset("robot0_gripper_qpos", data=low_dim(n, 2))
            og.create_dataset("robot0_joint_pos", data=low_dim(n, 7, np.float32))
            og.create_dataset("agentview_image", data=images(n, 8))
            if part == "obs":
                og.create_dataset("robot0_eye_in_hand_image", data=images(n, 84), compression="gzip")
    data.attrs["total"] = sum(LENGTHS.values())
    data.attrs["env_args"] = json.dumps(ENV_ARGS)
    f.create_dataset("mask/train", data=np.array([b"demo_0", b"demo_10"]))
    f.create_dataset("mask/valid", data=np.array([b"demo_2"]))

# What h5py reads back.
expected = {"env_args": None, "total": None, "demos": {}, "masks": {}}


def dump(ds):
    a = ds[()]
    return {
        "dtype": {"float64": "f64", "float32": "f32", "uint8": "u8", "int64": "i64"}[a.dtype.name],
        "shape": list(a.shape),
        "hex": np.ascontiguousarray(a).astype(a.dtype.newbyteorder("<")).tobytes().hex(),
    }


with h5py.File(path, "r") as f:
    data = f["data"]
    expected["env_args"] = json.loads(data.attrs["env_args"])
    expected["total"] = int(data.attrs["total"])
    for name in data:
        g = data[name]
        d = {"num_samples": int(g.attrs["num_samples"]), "model_file": g.attrs["model_file"], "arrays": {}}
        for key in ("actions", "actions_abs", "rewards", "dones", "states"):
            d["arrays"][key] = dump(g[key])
        for part in ("obs", "next_obs"):
            for key in g[part]:
                d["arrays"]["%s/%s" % (part, key)] = dump(g[part][key])
        expected["demos"][name] = d
    for name in f["mask"]:
        expected["masks"][name] = [x.decode("utf-8") for x in f["mask"][name][()]]

with open(os.path.join(out_dir, "robomimic_fixture.json"), "w") as fj:
    json.dump(expected, fj, indent=1, sort_keys=True)
    fj.write("\n")

bad = os.path.join(out_dir, "robomimic_bad_env_args.hdf5")
with h5py.File(bad, "w") as f:
    g = f.create_group("data/demo_0")
    g.attrs["num_samples"] = 1
    g.create_dataset("actions", data=np.zeros((1, 7)))
    f["data"].attrs["total"] = 1
    f["data"].attrs["env_args"] = np.bytes_(b'{"env_name": "Lift\xff\xfe", "type": 1}')

for p in (path, os.path.join(out_dir, "robomimic_fixture.json"), bad):
    print(p, os.path.getsize(p), "bytes")
