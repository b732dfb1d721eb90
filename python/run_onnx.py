"""Runs an exported diffpolicy network in onnxruntime: `run_onnx.py MODEL INPUTS OUTPUTS`.

INPUTS is a safetensors file whose tensors are named as the graph's inputs (`sample`,
`timestep`, `global_cond`, `stop_time`); OUTPUTS gets the graph's outputs under their names.
The model is checked with onnx.checker first. Used by crates/core/tests/onnx_export.rs, which
compares the outputs with tch's network.
"""
import sys

import onnx
import onnxruntime as ort
from safetensors.numpy import load_file, save_file


def main(model_path: str, inputs_path: str, outputs_path: str) -> None:
    onnx.checker.check_model(onnx.load(model_path), full_check=True)
    opts = ort.SessionOptions()
    # No graph rewrites: the test compares the graph as written, to 1e-5.
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    session = ort.InferenceSession(model_path, opts, providers=["CPUExecutionProvider"])
    feeds = load_file(inputs_path)
    wanted = {i.name for i in session.get_inputs()}
    missing = wanted - feeds.keys()
    if missing:
        sys.exit(f"{inputs_path}: no tensor for the graph inputs {sorted(missing)}")
    names = [o.name for o in session.get_outputs()]
    outs = session.run(names, {k: v for k, v in feeds.items() if k in wanted})
    save_file(dict(zip(names, outs)), outputs_path)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(*sys.argv[1:])
