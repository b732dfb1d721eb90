"""A fake simulator worker for the bridge tests: the protocol of crates/robomimic/BRIDGE.md with
trivial dynamics, Python standard library only (run with python3).

Per slot: t (steps since reset), eef = [0, 0, 0] at reset, eef += action[:3] at each step (first
arm). Observations (f64 unless said):
  object              = [seed, t, eef[0]]         (sent as robosuite 1.5's `object-state`)
  robot0_eef_pos      = eef
  robot0_eef_quat     = [0, 0, 0, 1]
  robot0_gripper_qpos = [last action[6], -last action[6]]   (0 at reset)
  <camera>_image      = u8 (image_size, image_size, 3), element i = (seed + t + i) % 256
reward = 1.0 if eef[0] >= 1 else 0.0; success = reward > 0; done = t >= --max-steps.
render: u8 (video_size, video_size, 3), element i = (seed * 7 + t + i) % 256.
state: f64 [t, eef..., seed]; model_xml "<mujoco model='fake slot k seed s'/>".

Misbehaviour, from the command line (each on the slot whose seed matches, so that only its
worker misbehaves):
  --crash-seed S --crash-at T   exit(3) (after a line on stderr) when that slot's step makes t == T
  --hang-on CMD                 sleep forever on CMD
  --garbage-on CMD              answer CMD with a frame whose header is not JSON
  --refuse-seed S               answer reset of that seed with ok=false
  --step-delay SECONDS          sleep that long in every step
  --f32-object                  send `object-state` as f32 (the protocol says f64)
"""
import json
import os
import struct
import sys
import time

args = sys.argv[1:]


def opt(name, default=None, cast=str):
    if name in args:
        return cast(args[args.index(name) + 1])
    return default


CRASH_SEED = opt("--crash-seed", None, int)
CRASH_AT = opt("--crash-at", 1, int)
HANG_ON = opt("--hang-on")
GARBAGE_ON = opt("--garbage-on")
REFUSE_SEED = opt("--refuse-seed", None, int)
STEP_DELAY = opt("--step-delay", 0.0, float)
MAX_STEPS = opt("--max-steps", 1000, int)
OBJECT_DTYPE = "f32" if "--f32-object" in args else "f64"

stdin = sys.stdin.buffer
stdout = sys.stdout.buffer
ITEMSIZE = {"f64": 8, "f32": 4, "u8": 1}
FORMAT = {"f64": "d", "f32": "f"}


def log(msg):
    sys.stderr.write("fake worker %d: %s\n" % (os.getpid(), msg))
    sys.stderr.flush()


def read_exact(n):
    buf = b""
    while len(buf) < n:
        chunk = stdin.read(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


def read_frame():
    head = read_exact(4)
    if head is None:
        return None, None
    (n,) = struct.unpack("<I", head)
    header = json.loads(read_exact(n).decode("utf-8"))
    arrays = {}
    for a in header.get("arrays", []):
        count = 1
        for d in a["shape"]:
            count *= d
        raw = read_exact(count * ITEMSIZE[a["dtype"]])
        if a["dtype"] == "u8":
            values = list(raw)
        else:
            values = list(struct.unpack("<%d%s" % (count, FORMAT[a["dtype"]]), raw))
        arrays[a["name"]] = (a["shape"], values)
    return header, arrays


def write_frame(header, arrays=()):
    header = dict(header)
    payload = b""
    if arrays:
        header["arrays"] = []
        for name, dtype, shape, values in arrays:
            header["arrays"].append({"name": name, "dtype": dtype, "shape": shape})
            if dtype == "u8":
                payload += bytes(values)
            else:
                payload += struct.pack("<%d%s" % (len(values), FORMAT[dtype]), *values)
    head = json.dumps(header).encode("utf-8")
    stdout.write(struct.pack("<I", len(head)) + head + payload)
    stdout.flush()


config = {}
slots = {}  # k -> dict(seed, t, eef, grip)


def obs_arrays(k):
    s = slots[k]
    out = [
        ("%d/object-state" % k, OBJECT_DTYPE, [3], [float(s["seed"]), float(s["t"]), s["eef"][0]]),
        ("%d/robot0_eef_pos" % k, "f64", [3], list(s["eef"])),
        ("%d/robot0_eef_quat" % k, "f64", [4], [0.0, 0.0, 0.0, 1.0]),
        ("%d/robot0_gripper_qpos" % k, "f64", [2], [s["grip"], -s["grip"]]),
    ]
    size = config.get("image_size", 84)
    for cam in config.get("cameras", []):
        n = size * size * 3
        out.append(("%d/%s_image" % (k, cam), "u8", [size, size, 3], [(s["seed"] + s["t"] + i) % 256 for i in range(n)]))
    return out


def obs_keys():
    keys = {"object": [3], "robot0_eef_pos": [3], "robot0_eef_quat": [4], "robot0_gripper_qpos": [2]}
    size = config.get("image_size", 84)
    for cam in config.get("cameras", []):
        keys[cam + "_image"] = [size, size, 3]
    return keys


log("started with %r" % (args,))
while True:
    header, arrays = read_frame()
    if header is None:
        log("stdin closed")
        break
    cmd = header.get("cmd")
    if cmd == HANG_ON:
        log("hanging on %s on purpose" % cmd)
        time.sleep(3600)
    if cmd == GARBAGE_ON:
        log("writing garbage on %s on purpose" % cmd)
        stdout.write(struct.pack("<I", 5) + b"nope!")
        stdout.flush()
        continue
    if cmd == "init":
        config = header
        write_frame({"ok": True, "robosuite": "fake-1.5.2", "mujoco": "fake-3.3.7", "action_dim": 14 if header["task"] == "transport" else 7, "obs_keys": obs_keys(), "pid": os.getpid()})
    elif cmd == "reset":
        refused = [e for e in header["slots"] if e["seed"] == REFUSE_SEED]
        if refused:
            write_frame({"ok": False, "error": "slot %d seed %d: refused on purpose" % (refused[0]["slot"], refused[0]["seed"])})
            continue
        out = []
        for e in header["slots"]:
            slots[e["slot"]] = {"seed": e["seed"], "t": 0, "eef": [0.0, 0.0, 0.0], "grip": 0.0}
            out += obs_arrays(e["slot"])
        write_frame({"ok": True}, out)
    elif cmd == "step":
        if STEP_DELAY:
            time.sleep(STEP_DELAY)
        shape, values = arrays["action"]
        a_dim = shape[1]
        out, infos = [], []
        for row, k in enumerate(header["slots"]):
            if k not in slots:
                write_frame({"ok": False, "error": "slot %d was never reset" % k})
                break
            s = slots[k]
            a = values[row * a_dim:(row + 1) * a_dim]
            s["t"] += 1
            if s["seed"] == CRASH_SEED and s["t"] == CRASH_AT:
                log("crashing on purpose at step %d of slot %d seed %d" % (s["t"], k, s["seed"]))
                os._exit(3)
            for i in range(3):
                s["eef"][i] = s["eef"][i] + a[i]
            s["grip"] = a[6]
            reward = 1.0 if s["eef"][0] >= 1.0 else 0.0
            infos.append({"slot": k, "reward": reward, "done": s["t"] >= MAX_STEPS, "success": reward > 0})
            out += obs_arrays(k)
        else:
            write_frame({"ok": True, "slots": infos}, out)
    elif cmd == "render":
        size = config.get("video_size", 256)
        out = []
        for k in header["slots"]:
            s = slots[k]
            out.append(("%d/video" % k, "u8", [size, size, 3], [(s["seed"] * 7 + s["t"] + i) % 256 for i in range(size * size * 3)]))
        write_frame({"ok": True}, out)
    elif cmd == "state":
        out, xml = [], {}
        for k in header["slots"]:
            s = slots[k]
            out.append(("%d/states" % k, "f64", [5], [float(s["t"])] + list(s["eef"]) + [float(s["seed"])]))
            xml[str(k)] = "<mujoco model='fake slot %d seed %d'/>" % (k, s["seed"])
        write_frame({"ok": True, "model_xml": xml}, out)
    elif cmd == "close":
        write_frame({"ok": True})
        log("closing")
        break
    else:
        write_frame({"ok": False, "error": "unknown cmd %r" % cmd})
