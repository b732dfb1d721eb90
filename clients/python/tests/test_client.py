"""The Python client against a real `diffpolicy serve`, started here on a free port.

Needs DIFFPOLICY_BIN (the `diffpolicy` binary; `cargo test` sets it) and the shared fixtures
(DIFFPOLICY_FIXTURES, default ../shared/fixtures beside the repository). The policy is the
LeRobot fixture checkpoint (state + one 96x96 camera, DDIM 10 steps).
"""
import os
import subprocess
import sys
import threading
import time
import unittest
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from diffpolicy_client import Client, PolicyError  # noqa: E402

import grpc  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
FIXTURES = Path(os.environ.get("DIFFPOLICY_FIXTURES", ROOT.parent / "shared" / "fixtures"))
CHECKPOINT = FIXTURES / "lerobot_diffusion_small" / "pretrained_model"
IO = FIXTURES / "lerobot_diffusion_small" / "io.safetensors"


def start_server(*extra, checkpoint=CHECKPOINT):
    binary = os.environ.get("DIFFPOLICY_BIN")
    if not binary:
        raise RuntimeError("set DIFFPOLICY_BIN to the diffpolicy binary (cargo test does)")
    if not Path(checkpoint).exists():
        raise FileNotFoundError(f"checkpoint missing: {checkpoint}")
    proc = subprocess.Popen([binary, "serve", "--checkpoint", str(checkpoint), "--listen", "127.0.0.1:0",
                             "--threads", "1", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if line.startswith("listening on "):
            addr = line.split()[-1]
            # Keep draining stdout so the server never blocks on a full pipe.
            threading.Thread(target=proc.stdout.read, daemon=True).start()
            return proc, addr
    raise RuntimeError(f"the server exited before listening: {proc.stderr.read()}")


class ClientTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.proc, cls.addr = start_server()
        from safetensors.numpy import load_file
        cls.io = load_file(str(IO))

    @classmethod
    def tearDownClass(cls):
        cls.proc.terminate()
        cls.proc.wait(timeout=30)

    def obs(self, step=1):
        return {"observation.state": self.io["raw.observation.state"][0, step],
                "observation.image": self.io["raw.observation.image"][0, step]}

    def test_info(self):
        with Client(self.addr) as c:
            info = c.info()
        keys = {f["key"]: f for f in info["features"]}
        self.assertEqual(keys["observation.state"]["shape"], (2,))
        self.assertEqual(keys["observation.image"]["dtype"], "image")
        self.assertEqual((info["n_obs_steps"], info["horizon"], info["n_action_steps"]), (2, 16, 8))
        self.assertEqual(info["action_shape"], (2,))
        self.assertEqual(len(info["model_hash"]), 64)

    def test_chunk_reproduces_the_reference_actions(self):
        window = [self.obs(0), self.obs(1)]
        with Client(self.addr) as c:
            actions = c.predict_chunk(window, noise=self.io["noise"][0])
        # Pixels (~400): float32 at batch 1 lands within a few ulp of the reference's batch.
        np.testing.assert_allclose(actions, self.io["expected.actions"][0], rtol=1e-5, atol=1e-4)
        # Not vacuous: other noise, other actions.
        other = Client(self.addr).predict_chunk(window, noise=self.io["noise"][0][::-1])
        self.assertGreater(np.abs(other - actions).max(), 1e-2)

    def test_act_keeps_the_receding_horizon(self):
        with Client(self.addr) as c:
            c.reset()
            predicted = []
            for _ in range(9):
                a = c.act(self.obs(), seed=3)
                self.assertEqual(a.shape, (2,))
                predicted.append(c.last_response.predicted)
            self.assertEqual(predicted, [True] + [False] * 7 + [True])

    def test_seeded_act_matches_the_chunk_of_the_first_window(self):
        with Client(self.addr) as c:
            c.reset()
            first = [c.act(self.obs(), seed=11) for _ in range(8)]
            chunk = c.predict_chunk([self.obs(), self.obs()], seed=11)
        np.testing.assert_allclose(np.stack(first), chunk, atol=1e-6)

    def test_uint8_hwc_images_equal_their_float_chw_values(self):
        img = (self.io["raw.observation.image"][0, 1] * 255).round().astype(np.uint8)  # CHW
        hwc = np.ascontiguousarray(img.transpose(1, 2, 0))
        state = self.io["raw.observation.state"][0, 1]
        noise = self.io["noise"][0]
        with Client(self.addr) as c:
            a = c.predict_chunk([{"observation.state": state, "observation.image": hwc}] * 2, noise=noise)
            b = c.predict_chunk([{"observation.state": state, "observation.image": img.astype(np.float32) / 255}] * 2, noise=noise)
        np.testing.assert_allclose(a, b, atol=1e-6)

    def test_errors_name_the_field_and_the_server_keeps_serving(self):
        with Client(self.addr) as c:
            with self.assertRaises(PolicyError) as e:
                c.act(self.obs())  # this session was never reset
            self.assertEqual(e.exception.code, grpc.StatusCode.NOT_FOUND)
            c.reset()
            bad = dict(self.obs(), **{"observation.state": np.zeros(3, np.float32)})
            with self.assertRaises(PolicyError) as e:
                c.act(bad)
            self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
            self.assertIn("observation.state", e.exception.details)
            self.assertEqual(c.act(self.obs()).shape, (2,))

    def test_bytes_that_are_not_protobuf_are_invalid_argument(self):
        # A raw call with a truncated varint field: the client's fault, not the server's.
        channel = grpc.insecure_channel(self.addr)
        reset = channel.unary_unary("/diffpolicy.v1.PolicyService/Reset", request_serializer=None, response_deserializer=None)
        with self.assertRaises(grpc.RpcError) as e:
            reset(b"\x0a\xff\xff\xff", timeout=30)
        self.assertEqual(e.exception.code(), grpc.StatusCode.INVALID_ARGUMENT)
        self.assertIn("protobuf", e.exception.details())
        channel.close()
        with Client(self.addr) as c:
            c.reset()
            self.assertEqual(c.act(self.obs()).shape, (2,))


    def test_async_sessions_request_chunks_early_and_rtc_needs_a_sampler_to_guide(self):
        with Client(self.addr) as c:
            n = c.info()["n_action_steps"]
            c.reset(execution="sync")
            sync = [c.act(self.obs(), seed=k) for k in range(12)]
            c.reset(execution="async", delay_steps=0)
            self.assertEqual([c.act(self.obs(), seed=k).tolist() for k in range(12)], [a.tolist() for a in sync])
            c.reset(execution="async", delay_steps=2)
            requested = []
            for k in range(2 * n):
                c.act(self.obs(), seed=k)
                requested.append(c.last_response.requested)
            self.assertEqual([k for k, r in enumerate(requested) if r], [n - 2, 2 * n - 2])
            # LeRobot's network is run by its own sampler, which real-time chunking cannot guide.
            with self.assertRaises(PolicyError) as e:
                c.reset(execution="rtc", delay_steps=2)
            self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
            self.assertIn("execution rtc", e.exception.details)
            with self.assertRaises(PolicyError) as e:
                c.reset(execution="async", delay_steps=99)
            self.assertIn("delay_steps 99", e.exception.details)


class ExecutionTest(unittest.TestCase):
    """Sessions under an inference delay on a diffusion checkpoint of ours (DIFFPOLICY_TEST_CHECKPOINT,
    which the Rust harness trains): real-time chunking with no delay is sync bit for bit; with a
    delay, each strategy's actions do not depend on when the calls come."""

    @classmethod
    def setUpClass(cls):
        ck = os.environ.get("DIFFPOLICY_TEST_CHECKPOINT")
        if not ck:
            raise RuntimeError("set DIFFPOLICY_TEST_CHECKPOINT to a diffpolicy diffusion checkpoint "
                               "(cargo test --test python_client trains one)")
        cls.proc, cls.addr = start_server("--execution", "rtc", "--delay-steps", "2", checkpoint=ck)

    @classmethod
    def tearDownClass(cls):
        cls.proc.terminate()
        cls.proc.wait(timeout=30)

    @staticmethod
    def obs(k):
        return {"obs": (256 + 150 * np.sin(0.07 * k + np.arange(20))).astype(np.float32)}

    def episode(self, c, pause=0.0, **reset):
        c.reset(**reset)
        actions, requested = [], []
        for k in range(20):
            actions.append(c.act(self.obs(k), seed=100 + k).tolist())
            requested.append(c.last_response.requested)
            time.sleep(pause)
        return actions, requested

    def test_strategies_through_the_client(self):
        with Client(self.addr) as c:
            info = c.info()
            self.assertEqual((info["execution"], info["delay_steps"]), ("rtc", 2))
            sync, _ = self.episode(c, execution="sync")
            for name in ("rtc", "rtc-inpaint", "async"):
                self.assertEqual(self.episode(c, execution=name, delay_steps=0)[0], sync, name)
            for name in ("rtc", "rtc-inpaint", "async"):
                fast, requested = self.episode(c, execution=name, delay_steps=2)
                paced, _ = self.episode(c, pause=0.03, execution=name, delay_steps=2)
                self.assertEqual(fast, paced, name)
                self.assertNotEqual(fast, sync, name)
                self.assertEqual([k for k, r in enumerate(requested) if r], [6, 14], name)
            # The server's default (rtc, d = 2) when Reset names none.
            self.assertEqual(self.episode(c)[0], self.episode(c, execution="rtc", delay_steps=2)[0])


class AuthTest(unittest.TestCase):
    """--auth-token-file and --tls-cert/--tls-key: only clients with a token get in, over TLS,
    and each client has its own share of --max-sessions."""

    @classmethod
    def setUpClass(cls):
        import tempfile
        cls.dir = tempfile.TemporaryDirectory()
        d = Path(cls.dir.name)
        cls.cert, key = d / "cert.pem", d / "key.pem"
        subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                        "-keyout", str(key), "-out", str(cls.cert), "-days", "2", "-subj", "/CN=localhost",
                        "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"], check=True, capture_output=True)
        cls.tokens = {"arm": "arm-" + "a" * 28, "cart": "cart-" + "c" * 27}
        tokens = d / "tokens"
        tokens.write_text("# clients\n" + "".join(f"{n} {t}\n" for n, t in cls.tokens.items()))
        tokens.chmod(0o600)
        cls.proc, cls.addr = start_server("--auth-token-file", str(tokens), "--tls-cert", str(cls.cert),
                                          "--tls-key", str(key), "--max-sessions", "4")
        cls.root = cls.cert.read_bytes()
        from safetensors.numpy import load_file
        cls.io = load_file(str(IO))

    @classmethod
    def tearDownClass(cls):
        cls.proc.terminate()
        cls.proc.wait(timeout=30)
        cls.dir.cleanup()

    def client(self, token=None, **kw):
        return Client(self.addr, token=token, tls_root_cert=self.root, tls_server_name="localhost", **kw)

    def obs(self):
        return {"observation.state": self.io["raw.observation.state"][0, 1],
                "observation.image": self.io["raw.observation.image"][0, 1]}

    def test_a_token_over_tls_gets_actions(self):
        with self.client(self.tokens["arm"]) as c:
            self.assertEqual(c.info()["n_obs_steps"], 2)
            c.reset()
            self.assertEqual(c.act(self.obs()).shape, (2,))

    def test_no_token_or_a_wrong_one_is_unauthenticated(self):
        for token in [None, "x" * 32, self.tokens["arm"] + "x"]:
            with self.client(token) as c:
                with self.assertRaises(PolicyError) as e:
                    c.info()
                self.assertEqual(e.exception.code, grpc.StatusCode.UNAUTHENTICATED, token)

    def test_plain_tcp_does_not_reach_a_tls_server(self):
        with Client(self.addr, token=self.tokens["arm"], timeout=5) as c:
            with self.assertRaises(PolicyError) as e:
                c.info()
            self.assertEqual(e.exception.code, grpc.StatusCode.UNAVAILABLE)

    def test_one_clients_session_flood_leaves_the_others_sessions_alone(self):
        with self.client(self.tokens["cart"], session="cart-0") as cart, self.client(self.tokens["arm"]) as arm:
            cart.reset()
            cart.act(self.obs())
            for i in range(20):  # --max-sessions 4: two each; the flood evicts only arm's own
                arm.reset(f"flood-{i}")
            self.assertEqual(cart.act(self.obs()).shape, (2,))
            # The names are the client's own: arm cannot touch cart's session.
            arm.session = "cart-0"
            with self.assertRaises(PolicyError) as e:
                arm.act(self.obs())
            self.assertEqual(e.exception.code, grpc.StatusCode.NOT_FOUND)


class ShutdownTest(unittest.TestCase):
    def test_sigterm_stops_the_server_cleanly(self):
        proc, addr = start_server()
        with Client(addr) as c:
            c.info()
        proc.terminate()  # SIGTERM
        self.assertEqual(proc.wait(timeout=30), 0)


if __name__ == "__main__":
    unittest.main()
