"""`ServedPlanner`: a planner service, reached over the protocol, behind the `Planner` interface.

`svvla train verifier --planner-connect ENDPOINT` trains a verifier against whatever planner a
server serves (a lab's own VLA behind `svvla-planner-server --model NAME`) without loading it here:
each batch of observations goes out as concurrent requests, which the server gathers into batched
passes. One server is pinned for the whole run, so every F0 comes from the same weights.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from svvla.client.planner_client import PlannerClient
from svvla.protocol import Observation, ServerInfo
from svvla.server.planner import PlanBatch, Planner, PlannerSpec


class ServedPlanner(Planner):
    """The planner a server serves, for trainers that need chunks and F0 of many observations."""

    def __init__(
        self,
        connect: Sequence[str],
        model: str = "oft",
        timeout: float = 30.0,
        wait: float = 30.0,
        concurrency: int = 16,
    ) -> None:
        self.client = PlannerClient(connect, model=model, timeout=timeout, max_async=concurrency)
        try:
            self.client.server_id = self.client.wait_for_server(timeout=wait)  # pinned from here on
            self.info: ServerInfo = self.client.info()
        except BaseException:
            self.client.close()
            raise

    def spec(self) -> PlannerSpec:
        i = self.info
        return PlannerSpec(
            model=i.model,
            chunk_size=i.chunk_size,
            action_dim=i.action_dim,
            proprio_dim=i.proprio_dim,
            action_low=tuple(i.action_low),
            action_high=tuple(i.action_high),
            image_shapes={cam: tuple(shape) for cam, shape in i.image_shapes.items()},  # type: ignore[misc]
            context_dim=i.context_dim,
            trained=i.trained,
            checkpoint=i.checkpoint,
            device=f"served by {i.server_id}",
        )

    def plan(self, observations: Sequence[Observation]) -> PlanBatch:
        futures = [self.client.plan_async(obs) for obs in observations]
        plans = [f.result() for f in futures]  # a failed request raises its PlannerException here
        return PlanBatch(
            actions=np.stack([p.actions for p in plans]).astype(np.float32),
            contexts=np.stack([p.context for p in plans]).astype(np.float32),
        )

    def close(self) -> None:
        self.client.close()
