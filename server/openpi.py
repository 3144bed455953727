"""`svvla-planner-server --model openpi`: a bridge to an openpi policy server (π0, π0.5, ... as openpi serves them).

openpi serves a policy over a websocket (`openpi_server.WebsocketPolicyServer`): on connect the server sends
its metadata; then each message the client sends is an observation dict and each reply the policy's output
dict (`actions`, `server_timing`), both in msgpack with numpy arrays as maps (`__ndarray__`, `data`, `dtype`,
`shape`); a failure is a text frame (the traceback) and a close; `GET /healthz` answers OK. This bridge is a
`Planner`: the svvla service in front of it keeps its batching, deadlines, liveliness and typed errors, and
each observation of a batch goes to openpi mapped to a layout of keys (`libero`: openpi's LIBERO example's),
the returned `actions` cut to the chunk size, openpi's own `server_timing.infer_ms` passed on as the reply's
`inference_ms` (the websocket hop then counts as transport). No F0 (`context_dim` 0). A connection that
fails, times out or closes is dropped and the request fails (the edge holds still and asks again); the next
request reconnects.

    svvla-planner-server --model openpi --option url=ws://gpu-host:8000 --option layout=libero --option chunk=10

openpi-client pins numpy<2 and is not needed: the wire format is written here (`pack`, `unpack`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from svvla.protocol import Observation
from svvla.server.planner import PlanBatch, Planner, PlannerSpec

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Layout:
    """How an svvla observation maps to an openpi policy's input keys."""

    images: dict[str, str]  # svvla camera -> openpi key
    state: str
    prompt: str
    image_size: int
    state_dim: int


LAYOUTS = {
    # openpi's LIBERO example (examples/libero/main.py): 224x224 agent and wrist images, 8-D state
    # (end-effector position, axis-angle, gripper fingers), the task's language instruction
    "libero": Layout(
        images={"agentview": "observation/image", "wrist": "observation/wrist_image"},
        state="observation/state",
        prompt="prompt",
        image_size=224,
        state_dim=8,
    ),
}


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "VOc":
            raise ValueError(f"cannot send an array of dtype {obj.dtype}")
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send {type(obj).__name__}")


def _unpack_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return np.frombuffer(obj[b"data"], dtype=np.dtype(obj[b"dtype"])).reshape(obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def pack(obj: Any) -> bytes:
    """msgpack with numpy arrays, as openpi's `msgpack_numpy` writes them."""
    return msgpack.packb(obj, default=_pack_default)


def unpack(data: bytes) -> Any:
    return msgpack.unpackb(data, object_hook=_unpack_hook)


class OpenpiBridge(Planner):
    """Plans by asking an openpi policy server (see the module's docstring)."""

    def __init__(
        self,
        checkpoint: Path | None = None,
        device: str = "cpu",
        seed: int = 0,
        url: str = "ws://127.0.0.1:8000",
        layout: str = "libero",
        chunk: str = "10",
        timeout_s: str = "5",
        api_key: str | None = None,
    ) -> None:
        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"url={url!r}: an openpi server's address is ws://HOST:PORT")
        if layout not in LAYOUTS:
            raise ValueError(f"layout={layout!r}: known layouts are {', '.join(LAYOUTS)}")
        self.url, self.layout = url, LAYOUTS[layout]
        self.chunk, self.timeout = int(chunk), float(timeout_s)
        if self.chunk < 1 or self.timeout <= 0:
            raise ValueError("chunk must be >= 1 and timeout_s positive")
        self.api_key = api_key
        self.metadata: dict[Any, Any] = {}
        self._ws: Any = None

    def spec(self) -> PlannerSpec:
        size = self.layout.image_size
        return PlannerSpec(
            model="openpi",
            chunk_size=self.chunk,
            action_dim=7,
            proprio_dim=self.layout.state_dim,
            action_low=(-1.0,) * 7,
            action_high=(1.0,) * 7,
            image_shapes={cam: (size, size, 3) for cam in self.layout.images},
            context_dim=0,
            trained=True,
            checkpoint=f"openpi policy server at {self.url}",
        )

    def _connect(self) -> Any:
        from websockets.sync.client import connect

        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        ws = connect(self.url, open_timeout=self.timeout, max_size=None, compression=None, additional_headers=headers)
        try:
            self.metadata = unpack(ws.recv(timeout=self.timeout))  # the server speaks first: its metadata
        except BaseException:
            ws.close()
            raise
        log.info("connected to the openpi server at %s (metadata %s)", self.url, self.metadata)
        return ws

    def _drop(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:  # already broken: nothing more to close
                pass
            self._ws = None

    def _request(self, obs: Observation) -> dict[Any, Any]:
        layout = self.layout
        message: dict[str, Any] = {key: obs.images[cam] for cam, key in layout.images.items()}
        message[layout.state] = np.asarray(obs.proprio, np.float32)
        message[layout.prompt] = obs.instruction
        return message

    def _infer(self, obs: Observation) -> tuple[np.ndarray, float]:
        try:
            if self._ws is None:
                self._ws = self._connect()
            self._ws.send(pack(self._request(obs)))
            reply = self._ws.recv(timeout=self.timeout)
        except TimeoutError:
            self._drop()
            raise RuntimeError(f"the openpi server at {self.url} did not answer within {self.timeout:g} s") from None
        except Exception as exc:  # refused, reset, closed: the next request reconnects
            self._drop()
            raise RuntimeError(f"the openpi server at {self.url} is unreachable: {exc}") from None
        if isinstance(reply, str):  # openpi's failure frame: the policy's traceback, then a close
            self._drop()
            last = reply.strip().splitlines()[-1] if reply.strip() else "no message"
            raise RuntimeError(f"the openpi policy failed: {last}")
        out = unpack(reply)
        timing = {str(k): float(v) for k, v in (out.get("server_timing") or {}).items()}
        actions = np.asarray(out.get("actions", np.zeros(0)), np.float32)
        if actions.ndim != 2 or actions.shape[1] != 7 or actions.shape[0] < self.chunk:
            raise ValueError(
                f"the openpi server returned actions of shape {actions.shape}; this bridge serves chunks of "
                f"{self.chunk} x 7 (--option chunk=N)"
            )
        if not np.all(np.isfinite(actions)):
            raise ValueError("the openpi server returned non-finite actions")
        return actions[: self.chunk], max(timing.get("infer_ms", 0.0), 0.0)

    def plan(self, observations: Sequence[Observation]) -> PlanBatch:
        start = time.perf_counter()
        answers = [self._infer(obs) for obs in observations]  # one connection: one at a time
        log.debug("openpi: %d observations in %.1f ms", len(observations), (time.perf_counter() - start) * 1000)
        return PlanBatch(
            actions=np.stack([a for a, _ in answers]),
            contexts=np.zeros((len(observations), 0), np.float32),
            inference_ms=np.asarray([ms for _, ms in answers], np.float64),  # openpi's own `server_timing.infer_ms`
        )


def serve(checkpoint: Path | None = None, device: str = "cpu", seed: int = 0, **options: str) -> OpenpiBridge:
    """The `svvla.planners` entry point: `svvla-planner-server --model openpi --option url=ws://...`."""
    if checkpoint is not None:
        raise ValueError("the openpi bridge loads no checkpoint: the openpi server holds the policy (--option url=)")
    return OpenpiBridge(checkpoint, device, seed, **options)
