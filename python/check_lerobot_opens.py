"""Opens a LeRobot dataset written by `diffpolicy dataset convert` with lerobot itself and checks
its items against the replay buffer it came from: state, keypoints and action exactly, pad flags
as LeRobot's rule gives them, and the camera within the AV1 loss.

    diffpolicy dataset convert --input ../shared/data/pusht_expert_v0.zarr --output runs/pusht_lerobot_ours
    python python/check_lerobot_opens.py --root runs/pusht_lerobot_ours --zarr ../shared/data/pusht_expert_v0.zarr

Needs lerobot (0.4.x) and zarr 2 in the same Python (lerobot pins its own torch, so use a
separate venv); not part of the test suite. Prints one JSON line and exits non-zero on a mismatch.
"""
import argparse
import json
import sys

import numpy as np
import zarr


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", required=True)
    ap.add_argument("--zarr", required=True)
    ap.add_argument("--samples", type=int, default=200)
    args = ap.parse_args()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    z = zarr.open(args.zarr, mode="r")
    img, state, action = z["data/img"], np.asarray(z["data/state"]), np.asarray(z["data/action"])
    keypoint = np.asarray(z["data/keypoint"]).reshape(len(state), -1)
    ends = np.asarray(z["meta/episode_ends"])
    starts = np.concatenate([[0], ends[:-1]])
    fps = 10
    delta = {"observation.image": [-1 / fps, 0.0], "observation.state": [-1 / fps, 0.0], "observation.keypoint": [0.0], "action": [i / fps for i in range(16)]}
    ds = LeRobotDataset("local/pusht_ours", root=args.root, delta_timestamps=delta)
    assert ds.num_episodes == len(ends), (ds.num_episodes, len(ends))
    assert ds.num_frames == len(state), (ds.num_frames, len(state))
    rng = np.random.default_rng(0)
    picks = sorted(set(rng.integers(0, len(state), args.samples).tolist()) | {0, int(ends[0]) - 1, int(starts[1])})
    mads, worst = [], 0.0
    for i in picks:
        item = ds[i]
        ep = int(np.searchsorted(ends, i, side="right"))
        lo, hi = int(starts[ep]), int(ends[ep])
        obs_rows = [min(max(i + d, lo), hi - 1) for d in (-1, 0)]
        act_rows = [min(max(i + d, lo), hi - 1) for d in range(16)]
        assert np.array_equal(item["observation.state"].numpy(), state[obs_rows]), i
        assert np.array_equal(item["observation.keypoint"].numpy()[0], keypoint[i]), i
        assert np.array_equal(item["action"].numpy(), action[act_rows]), i
        assert item["observation.state_is_pad"].tolist() == [i - 1 < lo, False], i
        assert item["action_is_pad"].tolist() == [i + d >= hi for d in range(16)], i
        assert item["task"] == "Push the T-shaped block onto the target.", item["task"]
        got = (item["observation.image"].numpy().transpose(0, 2, 3, 1) * 255.0)
        want = img[obs_rows].astype(np.float64)
        m = float(np.abs(got - want).mean())
        mads.append(m)
        worst = max(worst, m)
    out = {"items": len(picks), "state_action_keypoint_exact": True, "pads_exact": True, "image_mad_levels_mean": float(np.mean(mads)), "image_mad_levels_max": worst,
           "stats_keys": sorted(ds.meta.stats.keys()), "lerobot_version": __import__("lerobot").__version__}
    print(json.dumps(out))
    sys.exit(0 if worst < 3.0 else 1)


if __name__ == "__main__":
    main()
