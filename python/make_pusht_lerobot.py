"""Writes a diffusion_policy Push-T zarr replay buffer as a LeRobot v3.0 dataset, with LeRobot's
own writer (AV1 video through its encoder), laid out as `lerobot/pusht`: `observation.image`
(96x96 video), `observation.state` (the agent position, data/state[:, :2]) and `action`, at 10 fps.

    python python/make_pusht_lerobot.py --zarr ../shared/data/pusht_expert_v0.zarr --out runs/pusht_lerobot

Needs lerobot (0.4.x) and zarr 2 in the same Python; not part of the test suite. Used to give the
loader benchmark (`diffpolicy dataset bench` against python/bench_lerobot_dataset.py) a dataset
of realistic size, and as a LeRobot-format copy of our Push-T demonstrations.
"""
import argparse
import shutil
from pathlib import Path

import numpy as np
import zarr


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--zarr", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=None, help="only the first N episodes")
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = zarr.open(args.zarr, mode="r")
    ends = np.asarray(root["meta/episode_ends"])
    img, state, action = root["data/img"], root["data/state"], root["data/action"]
    out = Path(args.out)
    if out.exists():
        if not args.overwrite:
            raise SystemExit(f"{out} exists (pass --overwrite)")
        shutil.rmtree(out)
    features = {
        "observation.image": {"dtype": "video", "shape": (96, 96, 3), "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": {"motors": ["x", "y"]}},
        "action": {"dtype": "float32", "shape": (2,), "names": {"motors": ["x", "y"]}},
    }
    ds = LeRobotDataset.create("diffpolicy/pusht", fps=10, features=features, root=out, use_videos=True)
    n = len(ends) if args.episodes is None else min(args.episodes, len(ends))
    start = 0
    for e in range(n):
        end = int(ends[e])
        im = np.asarray(img[start:end])
        # The replay buffer stores images as float 0..255 or uint8; LeRobot wants uint8 HWC.
        im = np.clip(im, 0, 255).astype(np.uint8)
        st = np.asarray(state[start:end, :2], dtype=np.float32)
        ac = np.asarray(action[start:end], dtype=np.float32)
        for t in range(end - start):
            ds.add_frame({"observation.image": im[t], "observation.state": st[t], "action": ac[t], "task": "Push the T-shaped block onto the T-shaped target."})
        ds.save_episode()
        print(f"episode {e + 1}/{n}: {end - start} frames", flush=True)
        start = end
    ds.finalize()
    print(f"wrote {out}: {n} episodes, {start} frames")


if __name__ == "__main__":
    main()
