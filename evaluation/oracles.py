"""A verifier no deployment can have, as the bound a learned one is measured against.

`PlannerVerifier` (`sv-self`): a'_t is the first action of a fresh plan from the current observation,
so E_t is exactly how much a replan would change the action now. A learned verifier can at best
predict that; sv-self, its planner passes counted as verifier calls, is what verification buys with
this planner when the verifier is perfect at telling a still-valid chunk from a stale one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
from svvla.client.deviation import normalize_action
from svvla.client.plan_source import PlanSource
from svvla.client.verifier import Verifier


class Observable(Protocol):
    """What `PlannerVerifier` needs of an environment: its current observation, on demand."""

    def observation(self) -> dict[str, Any]: ...


class PlannerVerifier(Verifier):
    """a'_t = the first action `planner` plans for `env`'s current observation, normalised by the
    planner's q01/q99 bounds (`low`, `high`): one planner pass per check."""

    def __init__(self, env: Observable, planner: PlanSource, low: Sequence[float], high: Sequence[float]) -> None:
        self.env = env
        self.planner = planner
        self.low = np.asarray(low, np.float64)
        self.high = np.asarray(high, np.float64)
        self.trained = True
        self.checkpoint = "the planner itself (a fresh plan per check)"

    def reference_action(self, image: np.ndarray, context: np.ndarray, planned: np.ndarray | None = None) -> np.ndarray:
        plan = self.planner.plan(self.env.observation())
        return normalize_action(plan.actions[0], self.low, self.high).astype(np.float32)
