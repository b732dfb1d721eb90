#!/usr/bin/env python3
"""Convert a diffusion_policy workspace checkpoint (.ckpt) into safetensors + JSON.

    python python/convert_dp_ckpt.py path/to/latest.ckpt OUT_DIR

A diffusion_policy checkpoint is `torch.save(..., pickle_module=dill)` of
`{cfg: OmegaConf DictConfig, state_dicts: {model, ema_model, optimizer}, pickles: {...}}`.
Neither dill nor omegaconf needs to be installed: unknown classes are stubbed by a custom
`Unpickler.find_class`, OmegaConf containers are turned back into plain dicts and lists, and
dill's `_load_type` is answered from `builtins`/`types`. Only torch and safetensors are needed
(the project's venv has both).

Writes:
- OUT_DIR/model.safetensors: the policy state dict, `ema_model` when `cfg.training.use_ema` is
  true (as diffusion_policy's eval does), else `model`; keys unchanged (`model.*`,
  `normalizer.params_dict.*`, ...);
- OUT_DIR/config.json: the cfg as plain JSON, plus `_converted` = {source, state_dict,
  global_step, epoch}.
"""
import builtins
import json
import pickle
import sys
import types
from pathlib import Path

import torch
from safetensors.torch import save_file


class _Stub:
    """Stands in for a class that cannot be imported (OmegaConf nodes, dill helpers, ...)."""

    def __init__(self, *args, **kwargs):
        self._args = args
        self._kwargs = kwargs
        self._state = None

    def __setstate__(self, state):
        self._state = state

    def __call__(self, *args, **kwargs):
        return type(self)(*args, **kwargs)


def _dill_load_type(name):
    for mod in (builtins, types):
        for candidate in (name, name + "Type"):
            t = getattr(mod, candidate, None)
            if isinstance(t, type):
                return t
    raise pickle.UnpicklingError(f"dill type {name!r} is not known to this converter")


class _Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) == ("dill._dill", "_load_type"):
            return _dill_load_type
        try:
            return super().find_class(module, name)
        except (ImportError, AttributeError):
            return type(name, (_Stub,), {"__module__": module})


class _PickleModule:
    Unpickler = _Unpickler
    __name__ = "convert_dp_ckpt_pickle"


def plain(obj):
    """OmegaConf stubs (DictConfig/ListConfig `_content`, nodes' `_val`) to plain Python."""
    if isinstance(obj, _Stub):
        state = obj._state
        if isinstance(state, dict) and "_content" in state:
            return plain(state["_content"])
        if isinstance(state, dict) and "_val" in state:
            return plain(state["_val"])
        raise ValueError(f"cannot convert {type(obj).__module__}.{type(obj).__name__} to JSON")
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise ValueError(f"cannot convert {type(obj).__name__} to JSON")


def _unpickle_bytes(b):
    try:
        return _Unpickler(__import__("io").BytesIO(b)).load()
    except Exception:
        return None


def main(argv):
    if len(argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    ckpt, out = Path(argv[1]), Path(argv[2])
    payload = torch.load(ckpt, map_location="cpu", pickle_module=_PickleModule, weights_only=False)
    for key in ("cfg", "state_dicts"):
        if key not in payload:
            raise SystemExit(f"{ckpt}: not a diffusion_policy workspace checkpoint (no `{key}`)")
    cfg = plain(payload["cfg"])
    use_ema = bool(cfg.get("training", {}).get("use_ema", False))
    which = "ema_model" if use_ema else "model"
    state = payload["state_dicts"].get(which)
    if state is None:
        raise SystemExit(f"{ckpt}: cfg.training.use_ema is {use_ema} but state_dicts has no `{which}`")
    # Each tensor gets its own storage: robomimic's VisualCore (the hybrid image policies) registers
    # its backbone and pool twice, so their state-dict entries share memory, which safetensors refuses.
    tensors = {k: v.detach().clone().contiguous() for k, v in state.items() if isinstance(v, torch.Tensor)}
    pickles = payload.get("pickles", {}) or {}
    cfg["_converted"] = {
        "source": str(ckpt),
        "state_dict": which,
        "global_step": _unpickle_bytes(pickles["global_step"]) if "global_step" in pickles else None,
        "epoch": _unpickle_bytes(pickles["epoch"]) if "epoch" in pickles else None,
    }
    out.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(out / "model.safetensors"))
    (out / "config.json").write_text(json.dumps(cfg, indent=1))
    print(json.dumps({"state_dict": which, "tensors": len(tensors), "out": str(out)}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
