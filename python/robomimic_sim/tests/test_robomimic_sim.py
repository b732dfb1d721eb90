"""Fast tests (< 60 s on one core) of the robomimic simulator side. Run from python/:

    $VENV/bin/python -m unittest discover -s robomimic_sim/tests -t .
"""

import json
import os
import struct
import subprocess
import sys
import tempfile
import unittest

import numpy as np

PYDIR = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, PYDIR)

from robomimic_sim import envs  # noqa: E402

DT = {"f64": "<f8", "f32": "<f4", "u8": "u1"}


class Client:
    """A minimal client of crates/robomimic/BRIDGE.md, talking to a real worker process."""

    def __init__(self):
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
        self.p = subprocess.Popen([sys.executable, "-m", "robomimic_sim.worker"], cwd=PYDIR, env=env,
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)

    def finish(self):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()
        self.p.stdin.close()
        self.p.stdout.close()

    def send(self, header, arrays=()):
        specs, blobs = [], []
        for name, a in arrays:
            a = np.ascontiguousarray(a, dtype="<f8")
            specs.append({"name": name, "dtype": "f64", "shape": list(a.shape)})
            blobs.append(a.tobytes())
        if specs:
            header = dict(header, arrays=specs)
        hb = json.dumps(header).encode()
        self.p.stdin.write(struct.pack("<I", len(hb)) + hb + b"".join(blobs))
        self.p.stdin.flush()
        return self.recv()

    def send_raw(self, raw):
        self.p.stdin.write(raw)
        self.p.stdin.flush()
        return self.recv()

    def _read(self, n):
        b = b""
        while len(b) < n:
            c = self.p.stdout.read(n - len(b))
            if not c:
                raise EOFError("worker closed stdout")
            b += c
        return b

    def recv(self):
        (n,) = struct.unpack("<I", self._read(4))
        h = json.loads(self._read(n).decode())
        arrays = {}
        for spec in h.get("arrays", []):
            dt = np.dtype(DT[spec["dtype"]])
            nb = int(np.prod(spec["shape"])) * dt.itemsize
            arrays[spec["name"]] = np.frombuffer(self._read(nb), dtype=dt).reshape(spec["shape"])
        return h, arrays


class TestProtocol(unittest.TestCase):
    def test_round_trip(self):
        c = Client()
        try:
            h, _ = c.send({"cmd": "reset", "slots": [{"slot": 0, "seed": 1}]})
            self.assertFalse(h["ok"])  # before init
            h, _ = c.send({"cmd": "init", "task": "lift", "abs_action": False, "cameras": ["agentview"],
                           "image_size": 84, "video_camera": "agentview", "video_size": 64})
            self.assertTrue(h["ok"], h)
            self.assertEqual(h["mujoco"], "3.3.7")
            self.assertEqual(h["action_dim"], 7)
            self.assertEqual(h["obs_keys"]["object"], [10])
            self.assertEqual(h["obs_keys"]["agentview_image"], [84, 84, 3])
            h, arr = c.send({"cmd": "reset", "slots": [{"slot": 0, "seed": 3}, {"slot": 1, "seed": 4}]})
            self.assertTrue(h["ok"], h)
            self.assertEqual(arr["0/robot0_eef_pos"].shape, (3,))
            self.assertEqual(arr["1/agentview_image"].dtype, np.uint8)
            first = arr["0/object"].copy()
            act = np.zeros((2, 7))
            act[:, 6] = -1
            h, arr = c.send({"cmd": "step", "slots": [0, 1]}, [("action", act)])
            self.assertTrue(h["ok"], h)
            self.assertEqual([s["slot"] for s in h["slots"]], [0, 1])
            self.assertIn("success", h["slots"][0])
            # a bad request: wrong action shape -> ok=false, and the worker keeps serving
            h, _ = c.send({"cmd": "step", "slots": [0]}, [("action", np.zeros((1, 3)))])
            self.assertFalse(h["ok"])
            self.assertIn("shape", h["error"])
            h, _ = c.send({"cmd": "step", "slots": [7]}, [("action", np.zeros((1, 7)))])
            self.assertFalse(h["ok"])
            self.assertIn("slot 7", h["error"])
            h, _ = c.send({"cmd": "fly"})
            self.assertFalse(h["ok"])
            h, arr = c.send({"cmd": "render", "slots": [1]})
            self.assertTrue(h["ok"], h)
            self.assertEqual(arr["1/video"].shape, (64, 64, 3))
            h, arr = c.send({"cmd": "state", "slots": [0]})
            self.assertTrue(h["ok"], h)
            self.assertIn("<mujoco", h["model_xml"]["0"])
            self.assertEqual(arr["0/states"].dtype, np.float64)
            # the same seed again gives the same layout
            h, arr = c.send({"cmd": "reset", "slots": [{"slot": 0, "seed": 3}]})
            np.testing.assert_array_equal(arr["0/object"], first)
            # a header that is not JSON: error reply (the stream cannot resync, so the worker exits)
            h, _ = c.send({"cmd": "close"})
            self.assertTrue(h["ok"])
            self.assertEqual(c.p.wait(timeout=30), 0)
        finally:
            c.finish()

    def test_bad_json_header(self):
        c = Client()
        try:
            h, _ = c.send_raw(struct.pack("<I", 5) + b"{oops")
            self.assertFalse(h["ok"])
            self.assertEqual(c.p.wait(timeout=30), 2)
        finally:
            c.finish()


class TestEnvs(unittest.TestCase):
    def test_seeded_and_keys(self):
        e = envs.Env("can", seed=0)
        o1 = e.reset(5)
        s1 = e.get_state()
        for _ in range(3):
            e.step(np.random.default_rng(0).uniform(-1, 1, 7))
        e.reset(9)
        o2 = e.reset(5)
        np.testing.assert_array_equal(s1, e.get_state())
        np.testing.assert_array_equal(o1["object"], o2["object"])
        self.assertEqual(list(o1), envs.lowdim_keys("can"))
        self.assertEqual({k: v.shape for k, v in o1.items()},
                         {"object": (14,), "robot0_eef_pos": (3,), "robot0_eef_quat": (4,), "robot0_gripper_qpos": (2,)})
        f = envs.Env("can", seed=5)
        f.reset(5)
        np.testing.assert_array_equal(s1, f.get_state())
        e.reset(6)
        self.assertGreater(np.abs(e.get_state() - s1).max(), 1e-3)

    def test_abs_goal_round_trip(self):
        e = envs.Env("lift", seed=0)
        e.reset(2)
        a = np.array([0.3, -0.2, 0.1, 0.0, 0.0, 0.1, -1.0])
        e.step(a)
        g = e.goal_for_last_action(a)
        self.assertEqual(g.shape, (7,))
        ea = envs.Env("lift", seed=0, abs_action=True)
        self.assertEqual(ea.arm_controllers()[0].input_type, "absolute")
        ea.reset(2)
        ea.step(g)
        np.testing.assert_allclose(ea.arm_controllers()[0].goal_pos, e.arm_controllers()[0].goal_pos, atol=1e-12)
        np.testing.assert_allclose(e.get_state()[1:], ea.get_state()[1:], atol=1e-9)


class TestExperts(unittest.TestCase):
    def test_transport_ph_hand_over(self):
        """One Transport ph episode (~370 steps, ~6 s): lid, trash, hand-over, hammer into the target bin."""
        from robomimic_sim import experts
        e = envs.Env("transport", seed=0)
        ok, n, ex = experts.run_episode(e, "transport", 0, "ph")
        self.assertTrue(ok, f"transport ph seed 0 failed at {ex.phase} after {n} steps")
        self.assertTrue(ex.r1_closed)  # success came through the hand-over
        self.assertLess(n, envs.TASKS["transport"]["max_steps"])
        e.close()


class TestDemos(unittest.TestCase):
    def test_can_ph_two_demos(self):
        import h5py
        from robomimic_sim import demos
        with tempfile.TemporaryDirectory() as d:
            out = os.path.join(d, "can.hdf5")
            demos.main(["--task", "can", "--style", "ph", "--episodes", "2", "--seed", "0", "--out", out,
                        "--stats", os.path.join(d, "s.json")])
            with h5py.File(out, "r") as f:
                data = f["data"]
                meta = json.loads(data.attrs["env_args"])
                self.assertEqual(meta["env_name"], "PickPlaceCan")
                self.assertEqual(meta["type"], 1)
                names = sorted(data.keys())
                self.assertEqual(names, ["demo_0", "demo_1"])
                total = 0
                for n in names:
                    g = data[n]
                    N = int(g.attrs["num_samples"])
                    total += N
                    self.assertIn("<mujoco", g.attrs["model_file"])
                    self.assertEqual(g["actions"].shape, (N, 7))
                    self.assertEqual(g["actions"].dtype, np.float64)
                    self.assertEqual(g["actions_abs"].shape, (N, 7))
                    self.assertEqual(g["rewards"].shape, (N,))
                    self.assertEqual(g["dones"].shape, (N,))
                    self.assertEqual(int(g["dones"][-1]), 1)
                    self.assertEqual(g["states"].shape[0], N)
                    for part in ("obs", "next_obs"):
                        self.assertEqual(sorted(g[part].keys()), sorted(envs.lowdim_keys("can")))
                        self.assertEqual(g[part]["object"].shape, (N, 14))
                    np.testing.assert_array_equal(g["obs/robot0_eef_pos"][1:], g["next_obs/robot0_eef_pos"][:-1])
                self.assertEqual(int(data.attrs["total"]), total)
                self.assertEqual([x.decode() for x in f["mask/train"][()]], ["demo_0"])
                self.assertEqual([x.decode() for x in f["mask/valid"][()]], ["demo_1"])


if __name__ == "__main__":
    unittest.main()
