"""What the edge runtime needs from a planner: `plan(obs)` and `info()`, and the plan it gets back."""

from __future__ import annotations

from abc import ABC, abstractmethod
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

    @abstractmethod
    def plan(self, obs: Any, *, timeout: float | None = None) -> ReceivedPlan: ...

    @abstractmethod
    def info(self) -> ServerInfo: ...
