"""Loader throughput of LeRobot's `LeRobotDataset` + torch `DataLoader`, the counterpart of
`diffpolicy dataset bench` (same windows, batch size, workers and timing rule).

    python python/bench_lerobot_dataset.py --root runs/pusht_lerobot --batch-size 64 --workers 2 --batches 50

Needs lerobot (0.4.x); not part of the test suite. Windows: every observation feature at
offsets -1, 0 frames and the action at 0..15 frames, as the diffusion policy's (T_o 2, horizon
16); shuffled batches; the first batch is a warm-up and is not timed. Prints samples/s and,
with --json, writes {samples_per_s, ...}.
"""
import argparse
import json
import time

import torch


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", required=True)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batches", type=int, default=50)
    ap.add_argument("--video-backend", default=None, help="torchcodec (LeRobot's default) or pyav")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/bench", root=args.root)
    dt = 1.0 / meta.fps
    delta = {k: [-dt, 0.0] for k in meta.features if k.startswith("observation.")}
    delta["action"] = [i * dt for i in range(16)]
    ds = LeRobotDataset("local/bench", root=args.root, delta_timestamps=delta, video_backend=args.video_backend)
    g = torch.Generator().manual_seed(args.seed)
    done, samples, epoch = 0, 0, 0
    t0 = time.perf_counter()
    while done <= args.batches:
        loader = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True, num_workers=args.workers, generator=g, prefetch_factor=2 if args.workers else None)
        for b in loader:
            if done == 0:
                t0 = time.perf_counter()  # the first batch warms up (and starts the workers)
            else:
                samples += len(b["index"])
            done += 1
            if done > args.batches:
                break
        epoch += 1
    secs = time.perf_counter() - t0
    rate = samples / secs
    print(f"{rate:.0f} samples/s ({samples} samples in {secs:.2f} s; batch {args.batch_size}, {args.workers} workers, backend {ds.video_backend})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"samples_per_s": rate, "samples": samples, "seconds": secs, "batch_size": args.batch_size, "workers": args.workers, "video_backend": ds.video_backend, "epochs_started": epoch}, f, indent=2)


if __name__ == "__main__":
    main()
