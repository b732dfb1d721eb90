"""The bridge worker: hosts several robosuite envs ("slots") and serves the protocol of
crates/robomimic/BRIDGE.md over stdin/stdout.

    cd python && $VENV/bin/python -m robomimic_sim.worker

stdout carries protocol frames only: at start the real stdout is moved to a private descriptor and
descriptor 1 is pointed at stderr, so anything a library prints (robosuite warns at import, C code
may write to fd 1) lands in stderr.

Additions to BRIDGE.md (all optional, defaults keep the documented behaviour):
- `init` may carry `abs_ref_frame`: "base" (default, the controller's frame as BRIDGE.md says) or
  "world" (robosuite 1.2's, as in robomimic/diffusion_policy `*_abs.hdf5` datasets);
- `init` may carry `fast_render` (default true: shadows, reflections, multisampling off);
- `step` replies carry `done` = `success` (robomimic's dataset convention; the env itself never
  ends an episode: `ignore_done=True`, the caller owns max_steps);
- every reply to `step`/`reset` carries `t` per slot (steps since that slot's reset).
"""

import json
import os
import struct
import sys
import traceback

MAX_FRAME = 256 * 1024 * 1024
DTYPES = {"f64": "<f8", "f32": "<f4", "u8": "u1"}


def _take_stdout():
    """Returns a binary writer on the real stdout; fd 1 (and sys.stdout) now go to stderr."""
    fd = os.dup(1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    return os.fdopen(fd, "wb", buffering=0)


class ProtocolError(Exception):
    pass


class FatalStreamError(Exception):
    """The input stream can no longer be parsed (the frame boundaries are lost)."""


def _read_exact(f, n):
    chunks, got = [], 0
    while got < n:
        b = f.read(n - got)
        if not b:
            return None if got == 0 else b"".join(chunks)
        chunks.append(b)
        got += len(b)
    return b"".join(chunks)


def read_frame(f, np):
    """(header dict, {name: array}) or None at EOF."""
    raw = _read_exact(f, 4)
    if raw is None:
        return None
    if len(raw) < 4:
        raise FatalStreamError("truncated frame length")
    (n,) = struct.unpack("<I", raw)
    if n > MAX_FRAME:
        raise FatalStreamError(f"frame header of {n} bytes is over the 256 MiB limit")
    body = _read_exact(f, n)
    if body is None or len(body) < n:
        raise FatalStreamError("truncated frame header")
    try:
        header = json.loads(body.decode("utf-8"))
    except Exception as e:  # the arrays (if any) cannot be skipped: their sizes are in the header
        raise FatalStreamError(f"header is not UTF-8 JSON: {e}")
    if not isinstance(header, dict):
        raise FatalStreamError("header is not a JSON object")
    arrays, total = {}, 0
    specs = header.get("arrays", []) or []
    parsed = []
    for spec in specs:
        try:
            name, dt, shape = spec["name"], DTYPES[spec["dtype"]], [int(x) for x in spec["shape"]]
        except Exception:
            raise FatalStreamError(f"bad array entry {spec!r}")
        if any(x < 0 for x in shape):
            raise FatalStreamError(f"bad array shape {shape!r}")
        nb = int(np.prod(shape, dtype=np.int64)) * np.dtype(dt).itemsize
        total += nb
        if total > MAX_FRAME:
            raise FatalStreamError("frame arrays are over the 256 MiB limit")
        parsed.append((name, dt, shape, nb))
    for name, dt, shape, nb in parsed:
        b = _read_exact(f, nb) if nb else b""
        if b is None or len(b) < nb:
            raise FatalStreamError(f"truncated array {name!r}")
        arrays[name] = np.frombuffer(b, dtype=dt).reshape(shape)
    return header, arrays


def write_frame(out, header, arrays, np):
    """arrays: list of (name, ndarray)."""
    specs, blobs = [], []
    rev = {"float64": "f64", "float32": "f32", "uint8": "u8"}
    for name, a in arrays:
        a = np.ascontiguousarray(a)
        if a.dtype == np.bool_:
            a = a.astype(np.uint8)
        if a.dtype.name not in rev:
            a = a.astype(np.float64)
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
        specs.append({"name": name, "dtype": rev[a.dtype.name], "shape": list(a.shape)})
        blobs.append(a.tobytes())
    if specs:
        header = dict(header, arrays=specs)
    hb = json.dumps(header).encode("utf-8")
    if len(hb) + sum(len(b) for b in blobs) > MAX_FRAME:
        hb = json.dumps({"ok": False, "error": "reply is over the 256 MiB frame limit"}).encode()
        blobs = []
    out.write(struct.pack("<I", len(hb)) + hb + b"".join(blobs))
    out.flush()


class Worker:
    def __init__(self, np):
        self.np = np
        self.cfg = None
        self.slots = {}      # slot -> envs.Env
        self.spare = None    # env made at init, handed to the first slot that resets
        self.t = {}

    # -------------------------------------------------------------- helpers
    def _seed(self, k):
        e = self.slots.get(k)
        return None if e is None else e.seed

    def _env(self, k):
        if self.cfg is None:
            raise ProtocolError("no `init` yet")
        if not isinstance(k, int) or isinstance(k, bool):
            raise ProtocolError(f"slot {k!r} is not an integer")
        if k not in self.slots:
            raise ProtocolError(f"slot {k} has not been reset")
        return self.slots[k]

    def _slot_list(self, req):
        slots = req.get("slots")
        if not isinstance(slots, list):
            raise ProtocolError("`slots` must be a list")
        if len(set(map(repr, slots))) != len(slots):
            raise ProtocolError("`slots` has duplicates")
        return slots

    def _obs_arrays(self, k, env):
        return [(f"{k}/{key}", v) for key, v in env.obs().items()]

    def _new_env(self, seed):
        from . import envs
        c = self.cfg
        return envs.Env(c["task"], seed=seed, abs_action=c["abs_action"], cameras=c["cameras"],
                        image_size=c["image_size"], offscreen=c["video_camera"] is not None,
                        abs_ref_frame=c["abs_ref_frame"], fast_render=c["fast_render"],
                        render_size=c["video_size"])

    def _close_all(self):
        for e in list(self.slots.values()) + ([self.spare] if self.spare else []):
            try:
                e.close()
            except Exception:
                pass
        self.slots, self.spare, self.t = {}, None, {}

    # -------------------------------------------------------------- commands
    def cmd_init(self, req, arrays):
        from . import envs
        task = req.get("task")
        if task not in envs.TASKS:
            raise ProtocolError(f"unknown task {task!r} (one of {sorted(envs.TASKS)})")
        cameras = req.get("cameras") or []
        if not isinstance(cameras, list) or not all(isinstance(c, str) for c in cameras):
            raise ProtocolError("`cameras` must be a list of camera names")
        frame = req.get("abs_ref_frame", "base")
        if frame not in ("base", "world"):
            raise ProtocolError(f"abs_ref_frame must be base or world, got {frame!r}")
        cfg = dict(task=task, abs_action=bool(req.get("abs_action", False)), cameras=cameras,
                   image_size=int(req.get("image_size", 84) or 84), video_camera=req.get("video_camera"),
                   video_size=int(req.get("video_size", 256) or 256), abs_ref_frame=frame,
                   fast_render=bool(req.get("fast_render", True)))
        self._close_all()
        self.cfg = cfg
        try:
            env = self._new_env(0)
            env.reset(0)
            valid = set(env.env.sim.model.camera_names)
            bad = [c for c in cameras + ([cfg["video_camera"]] if cfg["video_camera"] else []) if c not in valid]
            if bad:
                env.close()
                raise ProtocolError(f"unknown camera(s) {bad} for task {task} (it has {sorted(valid)})")
        except Exception:
            self.cfg = None
            raise
        self.spare = env
        import mujoco
        import robosuite
        shapes = env.obs_shapes()
        return {"ok": True, "robosuite": robosuite.__version__, "mujoco": mujoco.__version__,
                "action_dim": int(env.action_dim), "obs_keys": shapes}, []

    def cmd_reset(self, req, arrays):
        if self.cfg is None:
            raise ProtocolError("no `init` yet")
        items = req.get("slots")
        if not isinstance(items, list):
            raise ProtocolError("`slots` must be a list of {slot, seed}")
        out, reps = [], []
        for it in items:
            if not isinstance(it, dict) or not isinstance(it.get("slot"), int) or not isinstance(it.get("seed"), int):
                raise ProtocolError(f"bad reset entry {it!r}: want {{\"slot\": int, \"seed\": int}}")
            k, s = it["slot"], it["seed"]
            if s < 0:
                raise ProtocolError(f"slot {k}: seed {s} is negative")
            try:
                if k not in self.slots:
                    if self.spare is not None:
                        self.slots[k], self.spare = self.spare, None
                    else:
                        self.slots[k] = self._new_env(s)
                self.slots[k].reset(s)
                self.t[k] = 0
            except Exception as e:
                raise ProtocolError(f"slot {k} seed {s}: reset failed: {type(e).__name__}: {e}")
            out += self._obs_arrays(k, self.slots[k])
            reps.append({"slot": k, "seed": s, "t": 0})
        return {"ok": True, "slots": reps}, out

    def cmd_step(self, req, arrays):
        np = self.np
        slots = self._slot_list(req)
        envs_ = [self._env(k) for k in slots]
        if "action" not in arrays:
            raise ProtocolError("`step` needs an array named `action`")
        act = arrays["action"].astype(np.float64)
        A = envs_[0].action_dim if envs_ else 0
        if act.ndim != 2 or act.shape[0] != len(slots) or (slots and act.shape[1] != A):
            raise ProtocolError(f"action has shape {list(act.shape)}, want [{len(slots)}, {A}]")
        if not np.all(np.isfinite(act)):
            bad = [slots[i] for i in range(len(slots)) if not np.all(np.isfinite(act[i]))]
            raise ProtocolError(f"non-finite action for slot(s) {bad} (seeds {[self._seed(k) for k in bad]})")
        reps, out = [], []
        for i, (k, env) in enumerate(zip(slots, envs_)):
            try:
                _, r, _, succ = env.step(act[i])
            except Exception as e:
                raise ProtocolError(f"slot {k} seed {env.seed}: step failed: {type(e).__name__}: {e}")
            self.t[k] = self.t.get(k, 0) + 1
            reps.append({"slot": k, "reward": r, "done": succ, "success": succ, "t": self.t[k]})
            out += self._obs_arrays(k, env)
        return {"ok": True, "slots": reps}, out

    def cmd_render(self, req, arrays):
        slots = self._slot_list(req)
        cam = self.cfg["video_camera"] if self.cfg else None
        envs_ = [self._env(k) for k in slots]
        if cam is None:
            raise ProtocolError("`render` needs a `video_camera` in `init`")
        out = []
        for k, env in zip(slots, envs_):
            try:
                out.append((f"{k}/video", env.render(cam, self.cfg["video_size"])))
            except Exception as e:
                raise ProtocolError(f"slot {k} seed {env.seed}: render failed: {type(e).__name__}: {e}")
        return {"ok": True}, out

    def cmd_state(self, req, arrays):
        slots = self._slot_list(req)
        envs_ = [self._env(k) for k in slots]
        xml = {str(k): env.model_xml() for k, env in zip(slots, envs_)}
        return {"ok": True, "model_xml": xml}, [(f"{k}/states", env.get_state()) for k, env in zip(slots, envs_)]

    def cmd_close(self, req, arrays):
        return {"ok": True}, []

    # -------------------------------------------------------------- loop
    def serve(self, inp, out):
        np = self.np
        while True:
            try:
                fr = read_frame(inp, np)
            except FatalStreamError as e:
                write_frame(out, {"ok": False, "error": f"unreadable request, worker exits: {e}"}, [], np)
                return 2
            if fr is None:
                return 0
            req, arrays = fr
            cmd = req.get("cmd")
            fn = getattr(self, f"cmd_{cmd}", None) if isinstance(cmd, str) else None
            try:
                if fn is None:
                    raise ProtocolError(f"unknown cmd {cmd!r}")
                rep, rarr = fn(req, arrays)
            except ProtocolError as e:
                rep, rarr = {"ok": False, "error": str(e)}, []
            except Exception as e:
                traceback.print_exc(file=sys.stderr)
                rep, rarr = {"ok": False, "error": f"{cmd}: {type(e).__name__}: {e}"}, []
            write_frame(out, rep, rarr, np)
            if cmd == "close":
                # Nothing is left to save, and closing every env's renderer one by one (and
                # tearing the interpreter down) took over 10 s on a busy machine: leave now.
                sys.stderr.flush()
                os._exit(0)


def bench(argv):
    """python -m robomimic_sim.worker --bench TASK [SLOTS] [STEPS]: drives one worker subprocess over the
    protocol with random actions, S slots stepped together; prints env steps/s (JSON)."""
    import subprocess, time
    import numpy as np
    task = argv[0]
    S = int(argv[1]) if len(argv) > 1 else 1
    steps = int(argv[2]) if len(argv) > 2 else 200
    p = subprocess.Popen([sys.executable, "-m", "robomimic_sim.worker"], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    def call(h, arrs=()):
        write_frame(p.stdin, h, list(arrs), np)
        return read_frame(p.stdout, np)
    t0 = time.time()
    h, _ = call({"cmd": "init", "task": task, "abs_action": False, "cameras": [], "image_size": 84,
                 "video_camera": None, "video_size": 256})
    assert h["ok"], h
    h, _ = call({"cmd": "reset", "slots": [{"slot": k, "seed": k} for k in range(S)]})
    assert h["ok"], h
    t_init = time.time() - t0
    rng = np.random.default_rng(0)
    for i in range(20):  # warm-up
        call({"cmd": "step", "slots": list(range(S))}, [("action", rng.uniform(-1, 1, (S, 14 if task == "transport" else 7)))])
    t1 = time.time()
    for i in range(steps):
        call({"cmd": "step", "slots": list(range(S))}, [("action", rng.uniform(-1, 1, (S, 14 if task == "transport" else 7)))])
    dt = time.time() - t1
    call({"cmd": "close"})
    p.wait()
    print(json.dumps({"task": task, "slots": S, "steps_per_slot": steps, "env_steps_per_s": round(S * steps / dt, 1),
                      "ms_per_step_call": round(1000 * dt / steps, 2), "init_and_reset_s": round(t_init, 2)}))


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--bench":
        return bench(sys.argv[2:])
    out = _take_stdout()
    for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(v, "1")
    import numpy as np
    w = Worker(np)
    rc = w.serve(sys.stdin.buffer, out)
    sys.stderr.flush()
    os._exit(rc)  # skip interpreter teardown (GL contexts at exit can be slow or noisy)


if __name__ == "__main__":
    main()
