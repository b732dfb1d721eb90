"""End-to-end action latency: LeRobot's `select_action` (PyTorch, CPU) against `diffpolicy serve`.

    python python/bench_lerobot_select_action.py --checkpoint PRETRAINED_MODEL --server-bin target/release/diffpolicy

Needs lerobot (0.4.x) and the diffpolicy client in the same Python (`pip install lerobot==0.4.4
./clients/python`); not part of the test suite. Both sides run the same checkpoint (the LeRobot
fixture by default: U-Net 32/64/128, ResNet-18 + GroupNorm, DDIM 10 steps) at batch 1 on the same
threads, in alternating rounds in one run. One "action" is what a robot does each control step:
- LeRobot: uint8 HWC camera frame -> float CHW tensor, the preprocessor (normalization),
  `select_action` (its queues predict a chunk every n_action_steps calls), the postprocessor;
- diffpolicy: `Client.act` with the raw uint8 frame over gRPC on loopback (the server keeps the
  same queues).
Reported: the mean per-action latency, and the median of the calls that predicted a chunk and
of those served from the queue.
"""
import argparse
import json
import subprocess
import threading
import time

import numpy as np
import torch

from diffpolicy_client import Client


def lerobot_side(ckpt: str):
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    import draccus
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    # The config is parsed as DiffusionConfig directly: a config.json without lerobot's
    # `type` key (as the fixture's) cannot go through PreTrainedConfig's registry.
    config = draccus.parse(DiffusionConfig, f"{ckpt}/config.json", args=[])
    policy = DiffusionPolicy.from_pretrained(ckpt, config=config)
    policy.eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=ckpt)
    cams = [k for k in policy.config.input_features if k.startswith("observation.image")]

    def act(state: np.ndarray, frame: np.ndarray):
        batch = {"observation.state": torch.from_numpy(state)[None]}
        img = torch.from_numpy(frame).permute(2, 0, 1).float().div(255.0)[None]
        for k in cams:
            batch[k] = img
        with torch.inference_mode():
            a = policy.select_action(pre(batch))
            return post(a).numpy()

    return policy, act, cams


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="../shared/fixtures/lerobot_diffusion_small/pretrained_model")
    ap.add_argument("--server-bin", default="target/release/diffpolicy")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--calls", type=int, default=80, help="calls per round (a multiple of n_action_steps)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    policy, lerobot_act, cams = lerobot_side(args.checkpoint)
    n_act = policy.config.n_action_steps
    proc = subprocess.Popen([args.server_bin, "serve", "--checkpoint", args.checkpoint, "--listen", "127.0.0.1:0",
                             "--threads", str(args.threads)], stdout=subprocess.PIPE, text=True)
    addr = None
    for line in proc.stdout:
        if line.startswith("listening on "):
            addr = line.split()[-1]
            break
    threading.Thread(target=proc.stdout.read, daemon=True).start()
    if addr is None:
        raise SystemExit("the server did not start")
    client = Client(addr)
    info = client.info()
    assert info["num_inference_steps"] == policy.config.num_inference_steps, (info, policy.config.num_inference_steps)

    rng = np.random.default_rng(0)
    state = rng.uniform(100, 400, size=2).astype(np.float32)
    frame = rng.integers(0, 256, size=(96, 96, 3), dtype=np.uint8)
    obs = {"observation.state": state, **{k: frame for k in cams}}

    times = {"lerobot": [], "diffpolicy": []}
    for r in range(args.rounds):
        for side in ("lerobot", "diffpolicy"):
            if side == "lerobot":
                policy.reset()
                step = lambda: lerobot_act(state, frame)  # noqa: E731
            else:
                client.reset()
                step = lambda: client.act(obs)  # noqa: E731
            for i in range(args.calls):
                t0 = time.perf_counter()
                step()
                dt = (time.perf_counter() - t0) * 1e3
                if r > 0:  # round 0 warms both up
                    times[side].append((i % n_act == 0, dt))
    client.close()
    proc.terminate()
    proc.wait(timeout=30)

    report = {"checkpoint": args.checkpoint, "threads": args.threads, "num_inference_steps": info["num_inference_steps"],
              "torch": torch.__version__}
    for side, ts in times.items():
        all_ms = [t for _, t in ts]
        report[side] = {"mean_action_ms": float(np.mean(all_ms)),
                        "predict_p50_ms": float(np.median([t for p, t in ts if p])),
                        "queued_p50_ms": float(np.median([t for p, t in ts if not p])),
                        "calls": len(ts)}
    report["speedup_mean_action"] = report["lerobot"]["mean_action_ms"] / report["diffpolicy"]["mean_action_ms"]
    report["speedup_predict"] = report["lerobot"]["predict_p50_ms"] / report["diffpolicy"]["predict_p50_ms"]
    print(json.dumps(report, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
