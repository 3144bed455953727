"""A planner that takes at least a given time per forward pass: a heavy VLA's latency, for real.

The CPU-sized `oft` answers in ~10 ms; a 7B VLA on a GPU takes ~1.4 s per call (paper Table 2) and,
being bound by weight reads rather than arithmetic, costs about the same at batch 8 as at batch 1.
Wrapping a planner in `PaddedPlanner` makes the service really take that long (it sleeps out the
rest of each pass), so real-time execution, deadlines and batching are measured against a planner
whose cost has that shape, not against a pause in a simulation.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from svvla.protocol import Observation
from svvla.server.planner import PlanBatch, Planner, PlannerSpec


class PaddedPlanner(Planner):
    """`inner`, with every `plan()` call lasting at least `min_latency_ms` (compute + sleep)."""

    def __init__(self, inner: Planner, min_latency_ms: float) -> None:
        if min_latency_ms < 0:
            raise ValueError("min_latency_ms must be >= 0")
        self.inner = inner
        self.min_latency_s = min_latency_ms / 1000.0

    def spec(self) -> PlannerSpec:
        return self.inner.spec()

    def plan(self, observations: Sequence[Observation]) -> PlanBatch:
        start = time.perf_counter()
        out = self.inner.plan(observations)
        rest = self.min_latency_s - (time.perf_counter() - start)
        if rest > 0:
            time.sleep(rest)
        return out
