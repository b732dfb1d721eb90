"""Writes crates/core/tests/data/color_jitter.safetensors: torchvision's adjust_brightness,
adjust_contrast, adjust_saturation and adjust_hue on fixed images, one factor per image, for the
parity test of crates/policy/src/data/augment.rs (crates/core/tests/parity/color_jitter_parity.rs).

    python python/make_color_jitter_fixture.py    # needs torch + torchvision (any recent pair)
"""
import torch
import torchvision
import torchvision.transforms.functional as F
from safetensors.torch import save_file

g = torch.Generator().manual_seed(0)
x = torch.rand(6, 3, 8, 7, generator=g)
x[0, :, 0, 0] = torch.tensor([1.0, 0.0, 0.0])  # pure colours and a gray pixel: the HSV edge cases
x[0, :, 0, 1] = torch.tensor([0.0, 1.0, 0.0])
x[0, :, 0, 2] = torch.tensor([0.0, 0.0, 1.0])
x[0, :, 0, 3] = torch.tensor([0.5, 0.5, 0.5])
factors = torch.tensor([0.0, 0.6, 0.9, 1.0, 1.3, 1.8])
hue = torch.tensor([-0.5, -0.2, -0.05, 0.0, 0.1, 0.45])
out = {"x": x, "factor": factors, "hue_delta": hue}
for name, fn, fs in [("brightness", F.adjust_brightness, factors), ("contrast", F.adjust_contrast, factors),
                     ("saturation", F.adjust_saturation, factors), ("hue", F.adjust_hue, hue)]:
    out[name] = torch.stack([fn(x[i], float(fs[i])) for i in range(len(x))])
save_file(out, "crates/core/tests/data/color_jitter.safetensors", metadata={"torchvision": torchvision.__version__, "torch": torch.__version__})
print("wrote crates/core/tests/data/color_jitter.safetensors with torchvision", torchvision.__version__)
