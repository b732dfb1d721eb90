"""`Client`: sessions, actions and chunks from a diffpolicy server, with numpy in and out."""
from __future__ import annotations

import os
import uuid
from typing import Mapping, Optional, Sequence

import grpc
import numpy as np

from ._proto import policy_pb2 as pb
from ._proto import policy_pb2_grpc as pb_grpc


class PolicyError(RuntimeError):
    """A request the server refused; `code` is the grpc.StatusCode, `details` names the field."""

    def __init__(self, code: grpc.StatusCode, details: str):
        super().__init__(f"{code.name}: {details}")
        self.code = code
        self.details = details


def _call(fn, request, timeout):
    try:
        return fn(request, timeout=timeout)
    except grpc.RpcError as e:  # a status from the server, or the connection failing
        raise PolicyError(e.code(), e.details()) from None


def _tensor(a: np.ndarray) -> pb.Tensor:
    if a.dtype == np.uint8:
        dtype, data = pb.DTYPE_UINT8, a
    elif a.dtype == np.float64:
        dtype, data = pb.DTYPE_FLOAT64, a.astype("<f8", copy=False)
    else:
        dtype, data = pb.DTYPE_FLOAT32, a.astype("<f4", copy=False)
    return pb.Tensor(shape=list(a.shape), dtype=dtype, data=np.ascontiguousarray(data).tobytes())


def _array(t: pb.Tensor) -> np.ndarray:
    kinds = {pb.DTYPE_FLOAT32: "<f4", pb.DTYPE_FLOAT64: "<f8", pb.DTYPE_UINT8: "u1"}
    return np.frombuffer(t.data, dtype=kinds[t.dtype]).reshape(tuple(t.shape)).copy()


class _BearerToken(grpc.UnaryUnaryClientInterceptor):
    """Adds `authorization: Bearer <token>` to every call (plain-TCP channels)."""

    def __init__(self, token: str):
        self._metadata = (("authorization", f"Bearer {token}"),)

    def intercept_unary_unary(self, continuation, details, request):
        metadata = tuple(details.metadata or ()) + self._metadata
        details = details._replace(metadata=metadata) if hasattr(details, "_replace") else _Details(details, metadata)
        return continuation(details, request)


class _Details(grpc.ClientCallDetails):
    def __init__(self, base, metadata):
        self.method, self.timeout, self.metadata = base.method, base.timeout, metadata
        self.credentials = base.credentials
        self.wait_for_ready = getattr(base, "wait_for_ready", None)
        self.compression = getattr(base, "compression", None)


class Client:
    """One connection to a policy server, and one session on it.

    Observations are dicts of numpy arrays keyed as `info()["features"]` lists them, in raw
    units. Images may be uint8 HWC arrays (sent as raw bytes), JPEG bytes, or float CHW arrays
    in [0, 1]; vectors are float arrays of the feature's shape.
    """

    def __init__(self, addr: str = "127.0.0.1:50051", session: Optional[str] = None,
                 timeout: Optional[float] = 30.0, max_message_bytes: int = 64 << 20,
                 token: Optional[str] = None, tls_root_cert: Optional[bytes] = None,
                 tls: bool = False, tls_server_name: Optional[str] = None):
        """`token`: the bearer token of a server started with --auth-token-file (or set
        DIFFPOLICY_TOKEN). `tls=True` (implied by `tls_root_cert`) connects over TLS, checking the
        server's certificate against `tls_root_cert` (PEM bytes; default: the system's roots);
        `tls_server_name` overrides the name checked (e.g. when connecting by IP address)."""
        self.addr = addr
        self.session = session or uuid.uuid4().hex
        self.timeout = timeout
        opts = [("grpc.max_send_message_length", max_message_bytes),
                ("grpc.max_receive_message_length", max_message_bytes)]
        if tls_server_name:
            opts.append(("grpc.ssl_target_name_override", tls_server_name))
        token = token or os.environ.get("DIFFPOLICY_TOKEN")
        if tls or tls_root_cert is not None:
            creds = grpc.ssl_channel_credentials(root_certificates=tls_root_cert)
            if token:
                creds = grpc.composite_channel_credentials(creds, grpc.access_token_call_credentials(token))
            self._channel = grpc.secure_channel(addr, creds, options=opts)
        else:
            self._channel = grpc.insecure_channel(addr, options=opts)
            if token:
                # grpc refuses call credentials on an insecure channel: send the header itself.
                self._channel = grpc.intercept_channel(self._channel, _BearerToken(token))
        self._stub = pb_grpc.PolicyServiceStub(self._channel)
        self._info: Optional[dict] = None

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def info(self) -> dict:
        """The policy's features (key, shape, dtype), action shape, windows and model hash."""
        r = _call(self._stub.Info, pb.InfoRequest(), self.timeout)
        self._info = {
            "features": [{"key": f.key, "shape": tuple(f.shape), "dtype": f.dtype} for f in r.features],
            "action_shape": tuple(r.action_shape),
            "n_obs_steps": r.n_obs_steps,
            "horizon": r.horizon,
            "n_action_steps": r.n_action_steps,
            "num_inference_steps": r.num_inference_steps,
            "model_hash": r.model_hash,
            "format": r.format,
            "policy": r.policy,
            "temporal_ensemble_coeff": r.temporal_ensemble_coeff,
            "max_batch": r.max_batch,
            "max_message_bytes": r.max_message_bytes,
            "execution": r.execution,
            "delay_steps": r.delay_steps,
        }
        return self._info

    def reset(self, session: Optional[str] = None, execution: Optional[str] = None,
              delay_steps: Optional[int] = None) -> None:
        """Starts a new episode: the server empties this session's queues.

        `execution` chooses how the session's chunks follow each other when inference takes
        time: "sync" (the call that needs a chunk waits for it), "async" (the next chunk is
        requested `delay_steps` actions early and computed while this one runs out), "rtc"
        (as async, sampled to continue the current chunk: real-time chunking), "rtc-step" (its
        guidance clipped per step), "rtc-inpaint", "rtc-trained" (a policy trained with
        policy.prefix_conditioning) or "ensemble" (ACT's temporal ensembling). `delay_steps` is the inference delay in
        control steps: at least the chunk latency times the control rate. None: the server's
        --execution and --delay-steps. After each `act`, `last_response.requested` says whether
        that call started the next chunk early, and `last_response.waited_us` how long it waited
        for one.
        """
        if session is not None:
            self.session = session
        req = pb.ResetRequest(session=self.session)
        if execution is not None:
            req.execution = execution
        if delay_steps is not None:
            req.delay_steps = delay_steps
        _call(self._stub.Reset, req, self.timeout)

    def act(self, obs: Mapping[str, object], seed: Optional[int] = None) -> np.ndarray:
        """Sends this step's observation; returns the action to execute now, (action_dim,)."""
        req = pb.ActRequest(session=self.session, observation=self._observation(obs))
        if seed is not None:
            req.seed = seed
        r = _call(self._stub.Act, req, self.timeout)
        self.last_response = r
        return np.asarray(r.action, dtype=np.float32)

    def predict_chunk(self, window: Sequence[Mapping[str, object]], seed: Optional[int] = None,
                      noise: Optional[np.ndarray] = None, full: bool = False):
        """Stateless: the chunk for n_obs_steps observations (oldest first), (n_action_steps,
        action_dim); with `full`, also the whole predicted sequence (horizon, action_dim)."""
        req = pb.PredictChunkRequest(window=[self._observation(o) for o in window])
        if seed is not None:
            req.seed = seed
        if noise is not None:
            req.noise.CopyFrom(_tensor(np.asarray(noise, dtype=np.float32)))
        r = _call(self._stub.PredictChunk, req, self.timeout)
        self.last_response = r
        actions = _array(r.actions)
        return (actions, _array(r.action_pred)) if full else actions

    def _observation(self, obs: Mapping[str, object]) -> pb.Observation:
        if self._info is None:
            self.info()
        images = {f["key"]: f["shape"] for f in self._info["features"] if f["dtype"] == "image"}
        out = pb.Observation()
        for key, value in obs.items():
            v = out.features[key]
            if isinstance(value, (bytes, bytearray)):  # a JPEG file
                v.image.jpeg = bytes(value)
                continue
            a = np.asarray(value)
            if key in images and a.dtype == np.uint8 and a.ndim == 3 and a.shape[-1] == images[key][0] \
                    and a.shape[:2] == tuple(images[key][1:]):
                h, w, c = a.shape
                v.image.height, v.image.width, v.image.channels = h, w, c
                v.image.data = np.ascontiguousarray(a).tobytes()
            else:
                v.tensor.CopyFrom(_tensor(a))
        return out
