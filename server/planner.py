"""The `Planner` interface every planner model implements, and what it reports about itself."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from svvla.protocol import Observation, ServerInfo


@dataclass(frozen=True)
class PlannerSpec:
    """Model-level facts the service turns into `ServerInfo`."""

    model: str
    chunk_size: int
    action_dim: int
    proprio_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    image_shapes: dict[str, tuple[int, int, int]]
    context_dim: int
    trained: bool
    checkpoint: str | None = None
    device: str = "cpu"

    def server_info(self, server_id: str) -> ServerInfo:
        """What a server of this planner says of itself (`info`)."""
        return ServerInfo(
            model=self.model,
            server_id=server_id,
            chunk_size=self.chunk_size,
            action_dim=self.action_dim,
            proprio_dim=self.proprio_dim,
            action_low=list(self.action_low),
            action_high=list(self.action_high),
            image_shapes=self.image_shapes,
            context_dim=self.context_dim,
            trained=self.trained,
            checkpoint=self.checkpoint,
            device=self.device,
        )


@dataclass(frozen=True)
class PlanBatch:
    """Chunks (B, K, action_dim) in environment units and contexts F0 (B, context_dim), float32; for a
    planner that decodes token by token, the passes each chunk took (B, 2: target, draft)."""

    actions: np.ndarray
    contexts: np.ndarray
    passes: np.ndarray | None = None
    # a planner that times its model itself (a bridge to another server: that server's own inference time, per
    # chunk); the reply then carries it as its inference_ms, and the hop to that server counts as transport
    inference_ms: np.ndarray | None = None


class Planner(ABC):
    """A chunking policy: a batch of observations in, one action chunk and F0 per observation out."""

    @abstractmethod
    def spec(self) -> PlannerSpec: ...

    @abstractmethod
    def plan(self, observations: Sequence[Observation]) -> PlanBatch: ...
