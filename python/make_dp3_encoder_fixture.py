"""Writes crates/core/tests/data/dp3_encoder.{safetensors,json}: DP3's point-cloud encoder (`DP3Encoder`
with `PointNetEncoderXYZ`, and with `PointNetEncoderXYZRGB` for use_pc_color) on fixed inputs,
for the parity test of crates/nn/src/nn/pointnet.rs (crates/core/tests/parity/dp3_encoder_parity.rs).

The modules below restate DP3's `diffusion_policy_3d/model/vision/pointnet_extractor.py`
(YanjieZe/3D-Diffusion-Policy; DP3 itself needs pytorch3d and its simulators to import) layer for
layer, with its Sequential indices, so the state-dict keys are DP3's. Defaults are `config/dp3.yaml`'s:
out_channels 64, use_layernorm true, final_norm layernorm, state_mlp_size (64, 64).

    python python/make_dp3_encoder_fixture.py    # needs torch and safetensors
"""
import json

import torch
from torch import nn
from safetensors.torch import save_file


def pointnet(in_channels, out_channels, use_layernorm=True, final_norm="layernorm"):
    blocks = [64, 128, 256] if in_channels == 3 else [64, 128, 256, 512]
    layers, width = [], in_channels
    for i, b in enumerate(blocks):
        layers.append(nn.Linear(width, b))
        if in_channels == 6 and i == len(blocks) - 1:
            break  # XYZRGB: no norm or activation after the 4th Linear
        layers += [nn.LayerNorm(b) if use_layernorm else nn.Identity(), nn.ReLU()]
        width = b
    m = nn.Module()
    m.mlp = nn.Sequential(*layers)
    if final_norm == "layernorm":
        m.final_projection = nn.Sequential(nn.Linear(blocks[-1], out_channels), nn.LayerNorm(out_channels))
    else:
        m.final_projection = nn.Linear(blocks[-1], out_channels)
    return m


class DP3Encoder(nn.Module):
    def __init__(self, in_channels, state_dim, cfg):
        super().__init__()
        self.extractor = pointnet(in_channels, cfg["out_channels"], cfg["use_layernorm"], cfg["final_norm"])
        hidden, out = cfg["state_mlp_size"][:-1], cfg["state_mlp_size"][-1]
        mods, w = [], state_dim
        for h in hidden:
            mods += [nn.Linear(w, h), nn.ReLU()]
            w = h
        mods.append(nn.Linear(w, out))
        self.state_mlp = nn.Sequential(*mods)

    def forward(self, points, state):
        x = self.extractor.mlp(points)
        x = torch.max(x, 1)[0]
        x = self.extractor.final_projection(x)
        return torch.cat([x, self.state_mlp(state)], dim=-1)


out, configs = {}, {}
for name, channels in [("xyz", 3), ("xyzrgb", 6)]:
    torch.manual_seed(0 if channels == 3 else 1)
    cfg = {"in_channels": channels, "out_channels": 64, "use_layernorm": True, "final_norm": "layernorm",
           "use_projection": True, "state_mlp_size": [64, 64]}
    enc = DP3Encoder(channels, 2, cfg)
    # Non-trivial LayerNorm affines, so that a swapped weight/bias is caught.
    for mod in enc.modules():
        if isinstance(mod, nn.LayerNorm):
            nn.init.normal_(mod.weight, 1.0, 0.2)
            nn.init.normal_(mod.bias, 0.0, 0.2)
    points = torch.randn(3, 100, channels) * 2.0
    state = torch.randn(3, 2)
    with torch.no_grad():
        y = enc(points, state)
    for k, v in enc.state_dict().items():
        out[f"{name}.params.obs_encoder.{k}"] = v.contiguous()
    out[f"{name}.io.points"], out[f"{name}.io.state"], out[f"{name}.io.output"] = points, state, y
    configs[name] = cfg
save_file(out, "crates/core/tests/data/dp3_encoder.safetensors", metadata={"torch": torch.__version__})
with open("crates/core/tests/data/dp3_encoder.json", "w") as f:
    json.dump({"state_dim": 2, "configs": configs, "torch": torch.__version__}, f, indent=1)
print("wrote crates/core/tests/data/dp3_encoder.{safetensors,json} with torch", torch.__version__)
