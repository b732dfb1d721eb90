"""Batch-1 latency of an exported diffpolicy network in onnxruntime, as a side row for
`diffpolicy bench policy` (scripts/native-bench.sh): `bench_onnx.py EXPORT_DIR [THREADS] [REPS]`.

Times one network call (`model.onnx` on zeros, t = 10) and a DDIM-10 chunk's worth of calls
(10 calls plus the scheduler's arithmetic in numpy, which is negligible next to them), with the
session's intra-op threads set, graph optimizations on (onnxruntime's default), after warm-up;
prints one JSON line with the medians in ms.
"""
import json
import os
import statistics
import sys
import time

import numpy as np
import onnxruntime as ort


def main(export_dir: str, threads: int = 2, reps: int = 30) -> None:
    side = json.load(open(os.path.join(export_dir, "policy.json")))
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(os.path.join(export_dir, side["model"]), opts, providers=["CPUExecutionProvider"])
    h, da, g = side["horizon"], side["action_dim"], side["n_obs_steps"] * side["obs_dim"]
    feeds = {"sample": np.zeros((1, h, da), np.float32), "timestep": np.full((1,), 10.0, np.float32), "global_cond": np.zeros((1, g), np.float32)}
    if any(i.name == "stop_time" for i in sess.get_inputs()):
        feeds["stop_time"] = np.zeros((1,), np.float32)
    for _ in range(5):
        sess.run(None, feeds)
    calls = []
    for _ in range(reps):
        t0 = time.perf_counter()
        sess.run(None, feeds)
        calls.append((time.perf_counter() - t0) * 1e3)
    chunks = []
    for _ in range(max(reps // 3, 3)):
        t0 = time.perf_counter()
        x = feeds["sample"]
        for _ in range(10):
            x = sess.run(None, {**feeds, "sample": x})[0]
        chunks.append((time.perf_counter() - t0) * 1e3)
    print(json.dumps({"engine": "onnxruntime", "version": ort.__version__, "threads": threads, "export": export_dir,
                      "call_ms": statistics.median(calls), "ddim10_chunk_ms": statistics.median(chunks)}))


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1], *(int(a) for a in sys.argv[2:]))
