"""Writes the diffusion_policy hybrid-image reference fixture of `crates/core/tests/dp_hybrid.rs`.

    ~/.cache/lerobot-venv/bin/python python/make_dp_hybrid_fixture.py OUT_DIR [CKPT]

With CKPT (needs omegaconf and dill), the group-norm policy is also written as a whole
diffusion_policy workspace checkpoint, as its training writes one (`torch.save` with
`pickle_module=dill` of `{cfg: OmegaConf, state_dicts: {model, ema_model, optimizer},
pickles}`; 50 MB), and CKPT's folder gets `CKPT.io.safetensors` with the inputs under
`diffpolicy predict`'s names, for `diffpolicy predict --checkpoint CKPT`.

A diffusion_policy `DiffusionUnetHybridImagePolicy` (image Push-T: `image` (3, 96, 96) and
`agent_pos` (2,), crop 84, GroupNorm, DDIM 8 steps) is assembled from the reference parts that
can be installed here (diffusion_policy itself is not on PyPI):
- the observation encoder is robomimic 0.2.0's own, built as diffusion_policy builds it
  (`config_factory('bc')` with robomimic's image-experiment, dataset and bc_rnn modifiers,
  `algo_factory`, then `policy.nets['policy'].nets['encoder'].nets['obs']`), BatchNorm replaced
  by GroupNorm(C // 16, C) as `obs_encoder_group_norm` does, and the crop randomizer's
  evaluation replaced by a centre crop as `eval_fixed_crop` does;
- the noise network is diffusion_policy's ConditionalUnet1D, run as lerobot's
  `DiffusionConditionalUnet1d` (the same network under other key names: docs/INTEROP.md);
- the sampler is diffusers' `DDIMScheduler`;
- the glue follows `DiffusionUnetHybridImagePolicy.predict_action` (docs/INTEROP.md): each
  key normalized by its LinearNormalizer field (the image by the range normalizer 2x − 1),
  the first To steps of every key through the encoder as (B·To, …), features (B, To·66)
  flattened in `shape_meta` order, the chunk's steps [To − 1, To − 1 + n_action_steps)
  unnormalized.
The weights are the one-camera LeRobot fixture's (`../shared/fixtures/lerobot_diffusion_small`,
the same ResNet-18/SpatialSoftmax/Linear encoder and a U-Net whose condition is 2·66 wide), so
nothing large is stored: `sources.json` names, for every key of the policy's state dict (in
diffusion_policy's names, robomimic's duplicated `nets.*` copies included), the fixture key it
equals, `"delta"` for the tensors stored in `delta.safetensors` (the normalizer, robomimic's
SpatialSoftmax buffers, the mask generator's dummy, and with BatchNorm its parameters and
statistics, random), or `"delta:KEY"` for a duplicate of a stored one. Two folders:
`group_norm/` (`obs_encoder_group_norm: true`, as the published configs) and `batch_norm/`. `config.json` is the cfg as
`diffpolicy_interop::dp_ckpt::convert_ckpt` writes it. `io.safetensors`: `raw.agent_pos` (B, To, 2), `raw_u8.image`
(B, To, 3, 96, 96) uint8 (the float input is value / 255), `noise` x_T (B, 16, 2),
`expected.action` (B, 8, 2) and `expected.encoder_features` (B·To, 66).
"""
import json
import sys
from pathlib import Path

import torch
import torch.nn as nn
import torchvision.transforms.functional as ttf
from diffusers import DDIMScheduler
from safetensors.torch import load_file, save_file

import robomimic.scripts.generate_paper_configs as gpc
import robomimic.utils.obs_utils as ObsUtils
from robomimic.algo import algo_factory
from robomimic.config import config_factory

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d

FIXTURE = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "lerobot_diffusion_small" / "pretrained_model"
TO, HORIZON, N_ACTION, STEPS, CROP = 2, 16, 8, 8, 84
SHAPE_META = {"obs": {"image": {"shape": [3, 96, 96], "type": "rgb"}, "agent_pos": {"shape": [2], "type": "low_dim"}}, "action": {"shape": [2]}}
SCHEDULER = dict(num_train_timesteps=100, beta_start=0.0001, beta_end=0.02, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                 set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon")


def robomimic_obs_encoder(group_norm: bool):
    """diffusion_policy's `get_robomimic_config('bc_rnn', 'image', 'square', 'ph')` + `algo_factory`."""
    config = config_factory(algo_name="bc")
    config = gpc.modify_config_for_default_image_exp(config)
    config = gpc.modify_config_for_dataset(config=config, task_name="square", dataset_type="ph", hdf5_type="image",
                                           base_dataset_dir="/tmp/null", filter_key=None)
    config = gpc.modify_bc_rnn_config_for_dataset(config=config, task_name="square", dataset_type="ph", hdf5_type="image")
    obs_config = {"low_dim": [], "rgb": [], "depth": [], "scan": []}
    obs_key_shapes = {}
    for key, attr in SHAPE_META["obs"].items():
        obs_key_shapes[key] = list(attr["shape"])
        obs_config["rgb" if attr["type"] == "rgb" else "low_dim"].append(key)
    with config.unlocked():
        config.observation.modalities.obs = obs_config
        for _, modality in config.observation.encoder.items():
            if modality.obs_randomizer_class == "CropRandomizer":
                modality.obs_randomizer_kwargs.crop_height = CROP
                modality.obs_randomizer_kwargs.crop_width = CROP
    ObsUtils.initialize_obs_utils_with_config(config)
    policy = algo_factory(algo_name=config.algo_name, config=config, obs_key_shapes=obs_key_shapes, ac_dim=2, device="cpu")
    enc = policy.nets["policy"].nets["encoder"].nets["obs"]
    # obs_encoder_group_norm: every BatchNorm2d becomes GroupNorm(C // 16, C).
    def replace(module):
        for name, child in module.named_children():
            if isinstance(child, nn.BatchNorm2d):
                setattr(module, name, nn.GroupNorm(num_groups=child.num_features // 16, num_channels=child.num_features))
            else:
                replace(child)
    if group_norm:
        replace(enc)
    # eval_fixed_crop: diffusion_policy's CropRandomizer centre-crops in eval.
    for r in enc.obs_randomizers.values():
        if r is not None:
            r.forward_in = lambda x, r=r: ttf.center_crop(x, (r.crop_height, r.crop_width))
    return enc


def lerobot_to_dp_unet(key: str) -> str:
    """diffusion_policy's name of a lerobot U-Net key."""
    parts = key.split(".")
    out = []
    i = 0
    while i < len(parts):
        p = parts[i]
        if p in ("conv1", "conv2"):
            out += ["blocks", "0" if p == "conv1" else "1"]
        else:
            out.append(p)
        i += 1
    k = ".".join(out)
    for mod in ("down_modules", "up_modules"):
        for n in range(8):
            for w in ("weight", "bias"):
                k = k.replace(f"{mod}.{n}.2.{w}", f"{mod}.{n}.2.conv.{w}")
    return k


def make(out: Path, group_norm: bool, ckpt: Path | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    fx = load_file(str(FIXTURE / "model.safetensors"))
    sources, delta = {}, {}

    # The encoder, with the fixture's weights; with BatchNorm, its own (random) statistics.
    enc = robomimic_obs_encoder(group_norm)
    sd = enc.state_dict()
    bn = torch.Generator().manual_seed(5)
    if not group_norm:
        for m in enc.modules():
            if isinstance(m, nn.BatchNorm2d):
                with torch.no_grad():
                    m.weight.copy_(torch.rand(m.num_features, generator=bn) + 0.5)
                    m.bias.copy_(torch.randn(m.num_features, generator=bn) * 0.1)
                    m.running_mean.copy_(torch.randn(m.num_features, generator=bn) * 0.1)
                    m.running_var.copy_(torch.rand(m.num_features, generator=bn) + 0.5)
        sd = enc.state_dict()
        fx = {k: v for k, v in fx.items() if not (k.startswith("diffusion.rgb_encoder.backbone.") and fx[k].dim() == 1)}
    for k in sd:
        rest = k[len("obs_nets.image."):]
        src = None
        for a, b in (("backbone.nets.", "backbone."), ("nets.0.nets.", "backbone."), ("pool.nets.", "pool.nets."), ("nets.1.nets.", "pool.nets."), ("nets.3.", "out.")):
            if rest.startswith(a):
                src = "diffusion.rgb_encoder." + b + rest[len(a):]
        full = "obs_encoder." + k
        if src is not None and src in fx:
            assert fx[src].shape == sd[k].shape, (k, src)
            sd[k] = fx[src]
            sources[full] = src
        else:
            delta[full] = sd[k].clone()
            sources[full] = "delta"
    # robomimic's duplicated copies are the same tensors: store each once, under its first name.
    stored = {}
    for k in sorted(delta):
        dup = next((s for s in stored if delta[s].data_ptr() == delta[k].data_ptr() or (delta[s].shape == delta[k].shape and torch.equal(delta[s], delta[k]) and s.replace("backbone.nets.", "nets.0.nets.") == k)), None)
        if dup is not None:
            sources[k] = "delta:" + dup
        else:
            stored[k] = delta[k]
    delta = stored
    enc.load_state_dict(sd)
    enc.eval()

    # The U-Net: the fixture's, run by lerobot's implementation of the same network.
    cfg = DiffusionConfig(down_dims=(32, 64, 128), diffusion_step_embed_dim=128, kernel_size=5, n_groups=8, use_film_scale_modulation=True,
                          output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))})
    unet = DiffusionConditionalUnet1d(cfg, global_cond_dim=TO * 66)
    usd = {k[len("diffusion.unet."):]: v for k, v in fx.items() if k.startswith("diffusion.unet.")}
    unet.load_state_dict(usd)
    unet.eval()
    for k in usd:
        sources["model." + lerobot_to_dp_unet(k)] = "diffusion.unet." + k

    # diffusion_policy's LinearNormalizer: limits mode for agent_pos and action, the image range one.
    def limits(lo, hi):
        lo, hi = torch.tensor(lo), torch.tensor(hi)
        scale = 2 / (hi - lo)
        return {"scale": scale, "offset": -1 - scale * lo, "input_stats.min": lo, "input_stats.max": hi,
                "input_stats.mean": (lo + hi) / 2, "input_stats.std": (hi - lo) / 4}
    norm = {
        "agent_pos": limits([13.456424, 32.938293], [496.14618, 510.9579]),
        "action": limits([12.0, 25.0], [511.0, 511.0]),
        "image": {"scale": torch.tensor([2.0]), "offset": torch.tensor([-1.0]), "input_stats.min": torch.tensor([0.0]),
                  "input_stats.max": torch.tensor([1.0]), "input_stats.mean": torch.tensor([0.5]), "input_stats.std": torch.tensor([(1 / 12) ** 0.5])},
    }
    for field, d in norm.items():
        for k, v in d.items():
            key = f"normalizer.params_dict.{field}.{k}"
            delta[key] = v.float().contiguous()
            sources[key] = "delta"
    delta["mask_generator._dummy_variable"] = torch.zeros(0)
    sources["mask_generator._dummy_variable"] = "delta"

    # predict_action, on random windows.
    g = torch.Generator().manual_seed(3)
    b = 3
    agent_pos = torch.rand(b, TO, 2, generator=g) * 400 + 50
    image_u8 = (torch.rand(b, TO, 3, 96, 96, generator=g) * 256).clamp(max=255).to(torch.uint8)
    noise = torch.randn(b, HORIZON, 2, generator=g)
    nobs = {
        "image": image_u8.float() / 255 * norm["image"]["scale"] + norm["image"]["offset"],
        "agent_pos": agent_pos * norm["agent_pos"]["scale"] + norm["agent_pos"]["offset"],
    }
    with torch.no_grad():
        this = {k: v[:, :TO].reshape(-1, *v.shape[2:]) for k, v in nobs.items()}
        feats = enc(this)
        global_cond = feats.reshape(b, -1)
        sched = DDIMScheduler(**SCHEDULER)
        sched.set_timesteps(STEPS)
        x = noise.clone()
        for t in sched.timesteps:
            eps = unet(x, torch.full((b,), t, dtype=torch.long), global_cond=global_cond)
            x = sched.step(eps, t, x).prev_sample
        action_pred = (x - norm["action"]["offset"]) / norm["action"]["scale"]
        action = action_pred[:, TO - 1:TO - 1 + N_ACTION]
    assert torch.allclose(feats[:, 64:], nobs["agent_pos"][:, :TO].reshape(-1, 2)), "the last two features are agent_pos"

    cfg_json = {
        "name": "train_diffusion_unet_hybrid",
        "policy": {
            "_target_": "diffusion_policy.policy.diffusion_unet_hybrid_image_policy.DiffusionUnetHybridImagePolicy",
            "shape_meta": SHAPE_META,
            "noise_scheduler": {"_target_": "diffusers.schedulers.scheduling_ddim.DDIMScheduler", **SCHEDULER},
            "horizon": HORIZON, "n_action_steps": N_ACTION, "n_obs_steps": TO, "num_inference_steps": STEPS,
            "obs_as_global_cond": True, "crop_shape": [CROP, CROP], "diffusion_step_embed_dim": 128, "down_dims": [32, 64, 128],
            "kernel_size": 5, "n_groups": 8, "cond_predict_scale": True, "obs_encoder_group_norm": group_norm, "eval_fixed_crop": True,
        },
        "shape_meta": SHAPE_META,
        "training": {"use_ema": True},
        "_converted": {"source": "python/make_dp_hybrid_fixture.py", "state_dict": "ema_model", "global_step": None, "epoch": None},
    }
    (out / "config.json").write_text(json.dumps(cfg_json, indent=1) + "\n")
    (out / "sources.json").write_text(json.dumps(dict(sorted(sources.items())), indent=1) + "\n")
    save_file(delta, str(out / "delta.safetensors"))
    save_file({"raw.agent_pos": agent_pos, "raw_u8.image": image_u8, "noise": noise, "expected.action": action.contiguous(),
               "expected.encoder_features": feats.contiguous()}, str(out / "io.safetensors"))
    if ckpt is not None:
        import dill
        from omegaconf import OmegaConf
        state = {}
        for k, src in sources.items():
            if src.startswith("delta"):
                state[k] = delta[src[len("delta:"):] if ":" in src else k]
            else:
                state[k] = load_file(str(FIXTURE / "model.safetensors"))[src] if src not in fx else fx[src]
        cfg = {k: v for k, v in cfg_json.items() if k != "_converted"}
        payload = {"cfg": OmegaConf.create(cfg), "state_dicts": {"model": state, "ema_model": state, "optimizer": {}},
                   "pickles": {"global_step": dill.dumps(0), "epoch": dill.dumps(0)}}
        torch.save(payload, str(ckpt), pickle_module=dill)
        save_file({"image": image_u8.float() / 255, "agent_pos": agent_pos, "noise": noise, "expected.action": action.contiguous()},
                  str(ckpt) + ".io.safetensors")
        print(f"wrote {ckpt} and {ckpt}.io.safetensors")
    dup = sum(1 for k in sources if ".nets.0.nets." in k or ".nets.1.nets." in k)
    print(f"{out}: {len(sources)} weights ({dup} robomimic duplicates), {len(delta)} stored; action {tuple(action.shape)} up to {action.abs().max():.4g}")


def main() -> int:
    if len(sys.argv) not in (2, 3):
        print(__doc__)
        return 2
    root = Path(sys.argv[1])
    make(root / "group_norm", group_norm=True, ckpt=Path(sys.argv[2]) if len(sys.argv) == 3 else None)
    make(root / "batch_norm", group_norm=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
