"""Writes the two-camera LeRobot reference fixtures of `crates/core/tests/lerobot_two_cameras.rs`.

    ~/.cache/lerobot-venv/bin/python python/make_two_camera_fixture.py OUT_DIR

lerobot (0.4.4 was used, in its own venv) builds a `DiffusionPolicy` with two cameras,
`observation.images.left` and `observation.images.right`, twice: one shared ResNet-18 encoder
(`shared/`) and one encoder per camera (`separate/`). Every weight whose name and shape exist in
the shared one-camera fixture (`../shared/fixtures/lerobot_diffusion_small`) is taken from it, so
that these fixtures stay small; the rest keep lerobot's own random initialisation (seed 0) and
are stored: the FiLM condition weights, which grow by a camera's 64 features per step, and in
`separate/` the right camera's `out` layer, so that the two encoders differ. The right camera
gets its own MEAN_STD statistics. lerobot then saves the policy and its processors
(`save_pretrained`), reloads them (`from_pretrained`, `make_pre_post_processors`) and computes
the action chunk for random windows and x_T (DDIM, so x_T is the only noise), as
`python/check_lerobot_export.py` does.

Each folder holds lerobot's `config.json`, processor JSON and statistics, `delta.safetensors`
(the weights not in the one-camera fixture), `sources.json` (each weight of model.safetensors:
`"delta"` or the one-camera fixture's key it equals) and `io.safetensors`: `raw.observation.state`
(B, 2, 2) float, `raw_u8.observation.images.{left,right}` (B, 2, 3, 96, 96) uint8 (the float
input is value / 255), `noise` (B, 16, 2) and `expected.actions` (B, 8, 2), unnormalized.
"""
import json
import shutil
import sys
import tempfile
from pathlib import Path

import draccus
import torch
from safetensors.torch import load_file, save_file
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.factory import make_pre_post_processors

FIXTURE = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "lerobot_diffusion_small"
CAMERAS = ["observation.images.left", "observation.images.right"]


def one_camera_key(key: str) -> str:
    for i in range(len(CAMERAS)):
        key = key.replace(f"diffusion.rgb_encoder.{i}.", "diffusion.rgb_encoder.")
    return key


def make(out: Path, separate: bool) -> None:
    fixture = FIXTURE / "pretrained_model"
    one = load_file(str(fixture / "model.safetensors"))
    cfg = draccus.parse(DiffusionConfig, config_path=str(fixture / "config.json"), args=[])
    state = cfg.input_features["observation.state"]
    image = cfg.input_features["observation.image"]
    cfg.input_features = {"observation.state": state, **{c: PolicyFeature(type=FeatureType.VISUAL, shape=image.shape) for c in CAMERAS}}
    cfg.use_separate_rgb_encoder_per_camera = separate
    cfg.push_to_hub = False

    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg)
    sd = policy.state_dict()
    sources = {}
    for k, v in sd.items():
        src = one_camera_key(k)
        own = separate and k.startswith("diffusion.rgb_encoder.1.out.")
        if not own and src in one and one[src].shape == v.shape:
            sd[k] = one[src].clone()
            sources[k] = src
        else:
            sources[k] = "delta"
    policy.load_state_dict(sd)

    fstats = load_file(str(fixture / "policy_preprocessor_step_3_normalizer_processor.safetensors"))
    stats = {
        "observation.state": {"min": fstats["observation.state.min"], "max": fstats["observation.state.max"]},
        "action": {"min": fstats["action.min"], "max": fstats["action.max"]},
        CAMERAS[0]: {"mean": fstats["observation.image.mean"], "std": fstats["observation.image.std"]},
        CAMERAS[1]: {"mean": torch.tensor([0.45, 0.5, 0.55]).view(3, 1, 1), "std": torch.tensor([0.2, 0.25, 0.3]).view(3, 1, 1)},
    }
    pre, post = make_pre_post_processors(policy_cfg=cfg, dataset_stats=stats)

    with tempfile.TemporaryDirectory() as tmp:
        policy.save_pretrained(tmp)
        pre.save_pretrained(tmp)
        post.save_pretrained(tmp)
        saved = load_file(str(Path(tmp) / "model.safetensors"))
        assert set(saved) == set(sources), "save_pretrained wrote other keys"
        for k, src in sources.items():
            assert src == "delta" or torch.equal(saved[k], one[src]), k

        # Reload as a user would, and predict.
        policy = DiffusionPolicy.from_pretrained(tmp)
        policy.eval()
        pre, post = make_pre_post_processors(policy_cfg=policy.config, pretrained_path=tmp)
        g = torch.Generator().manual_seed(1 + separate)
        b = 2
        raw = {"observation.state": torch.rand(b, 2, 2, generator=g) * 400 + 40}
        u8 = {c: (torch.rand(b, 2, 3, 96, 96, generator=g) * 256).clamp(max=255).to(torch.uint8) for c in CAMERAS}
        raw.update({c: u8[c].float() / 255 for c in CAMERAS})
        noise = torch.randn(b, cfg.horizon, 2, generator=g)
        batch = dict(pre(dict(raw)))
        batch["observation.images"] = torch.stack([batch[c] for c in policy.config.image_features], dim=-4)
        with torch.no_grad():
            actions = post(policy.diffusion.generate_actions(batch, noise=noise))

        out.mkdir(parents=True, exist_ok=True)
        for f in Path(tmp).iterdir():
            if f.name != "model.safetensors":
                shutil.copy(f, out / f.name)
    save_file({k: saved[k].contiguous() for k, s in sources.items() if s == "delta"}, str(out / "delta.safetensors"))
    (out / "sources.json").write_text(json.dumps(dict(sorted(sources.items())), indent=1) + "\n")
    io = {"raw.observation.state": raw["observation.state"], "noise": noise, "expected.actions": actions.contiguous()}
    io.update({f"raw_u8.{c}": u8[c] for c in CAMERAS})
    save_file(io, str(out / "io.safetensors"))
    n_delta = sum(s == "delta" for s in sources.values())
    print(f"{out}: {len(sources)} weights, {n_delta} stored; actions {tuple(actions.shape)} up to {actions.abs().max():.4g}")


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__)
        return 2
    root = Path(sys.argv[1])
    make(root / "shared", separate=False)
    make(root / "separate", separate=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
