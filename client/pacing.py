"""How the edge loop meets time: paused (the paper's: the world waits for each plan) or on the wall clock.

`EdgeRuntime.run_episode` is given one of these and asks it the questions that depend on time: how a
request goes out (blocking, or on a background thread while the robot keeps stepping), whether to ask
before the chunk runs out (prefetch), where a late chunk starts, how fast the held chunk runs while the
next one computes, whether a deviation stops the robot, and how long to wait for the next tick. The
decisions that do not (check, accept, replan) are the `StepRule`'s, the same under either pacing.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from concurrent.futures import Future
from typing import Any, Protocol

import numpy as np
from svvla.client.config import RealtimeConfig
from svvla.client.errors import PlannerException
from svvla.client.plan_source import PlanSource


class Pacing(Protocol):
    """What the loop asks of its pacing (`Paused`, `WallClock`)."""

    blocking: bool  # a request is answered before the step goes on (its chunk starts now)
    keep_moving: bool  # a deviation replan lets the robot go on with the chunk it holds until the new one comes
    hz: float | None  # the control rate on the wall clock (None: paused)

    def request(self, planner: PlanSource, obs: Mapping[str, Any], timeout: float) -> Future: ...

    def prefetch_due(self, remaining: int, horizon: int, latency_s: float | None) -> bool: ...

    def start_index(self, actions: np.ndarray, horizon: int, offset: int, at_ask: Any, now: Any) -> int: ...

    def stretch(self, moving_on: bool) -> int: ...

    def wait_tick(self, start: float, t: int) -> None: ...


class Paused:
    """The paper's pacing: a request blocks, the environment waits, the chunk starts at its index 0."""

    blocking = True
    keep_moving = False
    hz = None

    def request(self, planner: PlanSource, obs: Mapping[str, Any], timeout: float) -> Future:
        future: Future = Future()
        try:
            future.set_result(planner.plan(obs, timeout=timeout))
        except PlannerException as exc:
            future.set_exception(exc)
        return future

    def prefetch_due(self, remaining: int, horizon: int, latency_s: float | None) -> bool:
        return False

    def start_index(self, actions: np.ndarray, horizon: int, offset: int, at_ask: Any, now: Any) -> int:
        return offset

    def stretch(self, moving_on: bool) -> int:
        return 1

    def wait_tick(self, start: float, t: int) -> None:
        return None


class WallClock:
    """The environment steps at `hz` whatever the planner does: requests go out on a background thread, a
    chunk that arrives late starts at the index the robot has reached (or, with `align` "position", where its
    planned path is nearest the robot), `prefetch` asks `lead` steps before the chunk ends, `keep_moving` goes
    on with the held chunk after a deviation, and `stretch` slows what runs while the next chunk computes."""

    blocking = False

    def __init__(self, config: RealtimeConfig) -> None:
        self.config = config
        self.keep_moving = config.keep_moving
        self.hz = config.hz

    def request(self, planner: PlanSource, obs: Mapping[str, Any], timeout: float) -> Future:
        return planner.plan_async(obs, timeout=timeout)

    def lead(self, latency_s: float | None) -> int:
        """Steps before the chunk's end at which a prefetch goes out: fixed, or from the measured latency
        (counted in the slowed actions of a stretch)."""
        if self.config.lead_steps is not None:
            return self.config.lead_steps
        if latency_s is None:
            return 1
        return math.ceil(latency_s * self.config.hz / self.config.stretch) + 1

    def prefetch_due(self, remaining: int, horizon: int, latency_s: float | None) -> bool:
        """Whether to ask for the next chunk now, `remaining` actions before the held one ends (not when the
        lead is not shorter than the horizon: a reply slower than the whole horizon would start past it)."""
        if not self.config.prefetch:
            return False
        return remaining <= self.lead(latency_s) < horizon

    def start_index(self, actions: np.ndarray, horizon: int, offset: int, at_ask: Any, now: Any) -> int:
        """Where a chunk that arrives `offset` moves after its observation starts: at that index, or with
        `align` "position" at the action within the horizon whose planned end-effector position (the
        asked-from position plus the chunk's position deltas before it) is nearest the robot's now, the
        earliest of equals. Proprio and actions start with the position (x, y, z)."""
        if offset == 0 or self.config.align != "position":
            return offset
        if at_ask is None or now is None or len(now) < 3:
            raise ValueError("position alignment needs proprio that starts with the end-effector position")
        deltas = np.asarray(actions[:horizon, :3], np.float64) * self.config.position_scale
        path = np.asarray(at_ask[:3], np.float64) + np.cumsum(np.vstack([np.zeros(3), deltas[:-1]]), axis=0)
        return int(np.argmin(np.linalg.norm(path - np.asarray(now[:3], np.float64), axis=1)))

    def stretch(self, moving_on: bool) -> int:
        """Steps each action of the held chunk takes now: `stretch` while the next chunk computes and this one
        runs on (a prefetch, or a deviation replan with `keep_moving`), else 1."""
        return self.config.stretch if moving_on else 1

    def wait_tick(self, start: float, t: int) -> None:
        delay = start + t / self.config.hz - time.perf_counter()
        if delay > 0:
            time.sleep(delay)


def pacing_for(realtime: RealtimeConfig | None) -> Paused | WallClock:
    return Paused() if realtime is None else WallClock(realtime)
