"""Runs a `diffpolicy export --format lerobot` folder through lerobot itself and compares actions.

    python python/check_lerobot_export.py DIR [DIR ...]

Each DIR holds `pretrained_model/` (the export) and `io.safetensors`: the raw observation windows
`raw.<feature>` (B, n_obs_steps, ...; images float in [0, 1]), the initial sample `noise` x_T
(B, horizon, action_dim) and `expected.actions`, what diffpolicy computed from them. The
`lerobot_export` tests write such folders when `DIFFPOLICY_EXPORT_DUMP=ROOT` is set:

    DIFFPOLICY_EXPORT_DUMP=/tmp/exports cargo test -p diffpolicy --test lerobot_export
    ~/.cache/lerobot-venv/bin/python python/check_lerobot_export.py /tmp/exports/*

Needs lerobot (0.4.4 was used) in its own venv: it pins its own torch. The policy is loaded with
`DiffusionPolicy.from_pretrained` (strict weight loading), its pre/post processors with
`make_pre_post_processors(pretrained_path=...)`; the windows are normalized by the
preprocessor, the cameras stacked as `select_action` stacks them, and the chunk is
`generate_actions(batch, noise)` unnormalized by the postprocessor. The checkpoint must use DDIM
(x_T is then the only noise). Exits 1 when any folder differs by more than 1e-4 of the action
scale.
"""
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors

OBS_IMAGES = "observation.images"


def check(folder: Path) -> bool:
    pretrained = folder / "pretrained_model"
    policy = DiffusionPolicy.from_pretrained(str(pretrained))
    policy.eval()
    pre, post = make_pre_post_processors(policy_cfg=policy.config, pretrained_path=str(pretrained))
    io = load_file(str(folder / "io.safetensors"))
    raw = {k[len("raw."):]: v for k, v in io.items() if k.startswith("raw.")}
    batch = pre(dict(raw))
    if policy.config.image_features:
        batch = dict(batch)
        batch[OBS_IMAGES] = torch.stack([batch[k] for k in policy.config.image_features], dim=-4)
    with torch.no_grad():
        actions = post(policy.diffusion.generate_actions(batch, noise=io["noise"]))
    want = io["expected.actions"]
    err = (actions - want).abs().max().item()
    scale = want.abs().max().item()
    ok = actions.shape == want.shape and err <= 1e-4 * max(scale, 1.0)
    cams = list(policy.config.image_features)
    print(f"{folder.name}: cameras {cams}, actions {tuple(actions.shape)}, max |lerobot - diffpolicy| = {err:.3g} "
          f"(actions up to {scale:.4g}) {'OK' if ok else 'DIFFERENT'}")
    return ok


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__)
        return 2
    results = [check(Path(d)) for d in sys.argv[1:]]
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
