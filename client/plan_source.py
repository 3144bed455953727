"""What the edge runtime needs from a planner: `plan(obs)` and `info()`, and the plan it gets back."""

from __future__ import annotations

from abc import ABC, abstractmethod
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from svvla.protocol import ServerInfo, ServerTiming


@dataclass(frozen=True)
class ReceivedPlan:
    """A validated plan plus the client's own timing of it."""

    request_id: str
    server_id: str
    actions: np.ndarray  # (K, action_dim) float32, environment units
    context: np.ndarray  # F0, float32
    server_timing: ServerTiming
    rtt_ms: float

    @property
    def transport_ms(self) -> float:
        """Round trip minus the server's own queue and inference time."""
        st = self.server_timing
        return max(0.0, self.rtt_ms - st.queue_ms - st.inference_ms)


class PlanSource(ABC):
    """A source of action chunks; `PlannerClient` is the real one, tests subclass it with scripts."""

    _pool: ThreadPoolExecutor | None = None

    @abstractmethod
    def plan(self, obs: Any, *, timeout: float | None = None) -> ReceivedPlan: ...

    @abstractmethod
    def info(self) -> ServerInfo: ...

    def plan_async(self, obs: Any, *, timeout: float | None = None) -> Future:
        """`plan` on a background thread (the real-time runtime keeps stepping meanwhile)."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="svvla-plan-source")
        return self._pool.submit(self.plan, obs, timeout=timeout)

    def cancel(self, request: Future) -> bool:
        """Give up on a request from `plan_async`; True when it was still in flight. Sources that can
        tell their server to drop the work (`PlannerClient`) do so; the default only forgets it."""
        return request.cancel() or not request.done()
