"""Derives a two-camera LeRobot diffusion checkpoint from a one-camera one, for benchmarks.

    python python/make_two_camera_lerobot.py SRC_pretrained_model DST_dir

`observation.image` becomes `observation.images.left` and `observation.images.right`, sharing
the ResNet-18 encoder (`use_separate_rgb_encoder_per_camera` false). The U-Net's FiLM condition
grows by one camera's 64 features per observation step: the new columns of every
`cond_encoder.1.weight` are zero, so the derived policy acts exactly as the source policy on
its left camera. The point is a checkpoint of the right shapes for timing two 96x96 cameras end
to end (`diffpolicy bench serve --cameras 2`); it is not a trained two-camera policy.
"""
import json
import shutil
import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

OLD = "observation.image"
NEW = ["observation.images.left", "observation.images.right"]


def split_features(features: dict) -> dict:
    out = {}
    for k, v in features.items():
        if k == OLD:
            for n in NEW:
                out[n] = v
        else:
            out[k] = v
    return out


def main(src: Path, dst: Path) -> None:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    cfg = json.loads((src / "config.json").read_text())
    if OLD not in cfg["input_features"]:
        raise SystemExit(f"{src}/config.json: expected one camera named {OLD}")
    state_dim = cfg["input_features"]["observation.state"]["shape"][0]
    n_obs = cfg["n_obs_steps"]
    feat = cfg["spatial_softmax_num_keypoints"] * 2
    cfg["input_features"] = split_features(cfg["input_features"])
    (dst / "config.json").write_text(json.dumps(cfg, indent=4))

    for proc in dst.glob("policy_*processor.json"):
        p = json.loads(proc.read_text())
        for step in p["steps"]:
            feats = step.get("config", {}).get("features")
            if feats is not None:
                step["config"]["features"] = split_features(feats)
        proc.write_text(json.dumps(p, indent=2))
    for stats in dst.glob("policy_*_processor.safetensors"):
        d = load_file(str(stats))
        for suffix in ("mean", "std", "min", "max"):
            if f"{OLD}.{suffix}" in d:
                v = d.pop(f"{OLD}.{suffix}")
                for n in NEW:
                    d[f"{n}.{suffix}"] = v
        save_file(d, str(stats))

    model = load_file(str(src / "model.safetensors"))
    per_step_old = state_dim + feat
    widened = 0
    for k, w in list(model.items()):
        if k.endswith("cond_encoder.1.weight"):
            t = w.shape[1] - n_obs * per_step_old  # the diffusion-step embedding's width
            cols = [w[:, :t]]
            for s in range(n_obs):
                block = w[:, t + s * per_step_old: t + (s + 1) * per_step_old]
                cols += [block, np.zeros((w.shape[0], feat), dtype=w.dtype)]
            model[k] = np.ascontiguousarray(np.concatenate(cols, axis=1))
            widened += 1
    save_file(model, str(dst / "model.safetensors"), metadata={"format": "pt"})
    print(f"wrote {dst}: cameras {NEW}, {widened} FiLM layers widened")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]))
