"""`RealtimeRuntime`: the edge loop against the wall clock, with the planner's latency left in.

The paper pauses the simulator while the planner computes. Here the environment steps at a fixed
rate (20 Hz) whatever the planner does: a step with no valid action is a stall (the robot holds
still, gripper as it was). Requests go out on a background thread, so the loop never blocks.

With `prefetch`, the edge asks for the next chunk `lead` steps before the current one runs out
(`lead` from the measured latency unless fixed) and keeps executing meanwhile; not when `lead` is
not shorter than the horizon itself, whose reply would start past the horizon, unusable. A chunk is planned
for the observation it was asked with; when it arrives, the actions for the steps the robot has
executed since then are skipped (it starts at index = moves since the request), and it replaces the
rest of the current chunk. Cancel-on-deviation stays: when E_t > tau the chunk is dropped, an
in-flight request (asked from an older observation) is cancelled, and a fresh one goes out. With
`keep_moving` the chunk is not dropped but executed on, unchecked, until the new one arrives and takes
over at the index the robot has reached; past the chunk's end the robot holds as always.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np
from svvla.client.errors import PlannerCancelled, PlannerException
from svvla.client.runtime import EdgeRuntime, EpisodeStats


@dataclass(frozen=True)
class RealtimeConfig:
    """Wall-clock stepping and prefetching."""

    hz: float = 20.0
    prefetch: bool = False
    lead_steps: int | None = None  # prefetch this many steps before the chunk's end (None: measured latency + 1)
    # sv: on a deviation, ask for a new chunk but keep executing the current one (unchecked) until it arrives,
    # then start the new one where the robot is (index = moves since the request); hold only past its end
    keep_moving: bool = False

    def __post_init__(self) -> None:
        if self.hz <= 0:
            raise ValueError("hz must be positive")
        if self.lead_steps is not None and self.lead_steps < 1:
            raise ValueError("lead_steps must be >= 1")


@dataclass
class _Pending:
    future: Future
    asked_at: int  # step whose observation the request carries
    moves_at_ask: int  # moves executed before it
    reason: str
    sent: float


class RealtimeRuntime(EdgeRuntime):
    """Algorithm 1 (policy `sv`) or BASE (`open-loop`) stepping at `realtime.hz` of wall time."""

    def __init__(self, *args: Any, realtime: RealtimeConfig | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self.config.policy == "verifier-action":
            raise ValueError("the real-time runtime runs policies 'sv' and 'open-loop'")
        self.realtime = realtime or RealtimeConfig()

    def _lead(self, latency_s: float | None) -> int:
        if self.realtime.lead_steps is not None:
            return self.realtime.lead_steps
        if latency_s is None:
            return 1
        return math.ceil(latency_s * self.realtime.hz) + 1

    def run_episode(self, seed: int, on_frame: Callable[[Mapping[str, Any]], None] | None = None) -> EpisodeStats:
        cfg, rt = self.config, self.realtime
        obs, stats = self.start_episode(seed)
        limit = cfg.horizon
        chunk: np.ndarray | None = None
        context: np.ndarray | None = None
        idx = first = 0
        pending: _Pending | None = None
        latency: float | None = None  # EMA of request-to-arrival seconds
        moves = 0
        last_action = np.zeros(self.info.action_dim, np.float32)
        last_action[cfg.gripper_index] = -1.0
        consecutive_faults = 0
        start = time.perf_counter()
        period = 1.0 / rt.hz
        t = 0
        try:
            while True:
                if on_frame is not None:
                    on_frame(obs)
                # 1. a reply that has arrived replaces what is left of the current chunk
                if pending is not None and pending.future.done():
                    done, pending = pending, None
                    try:
                        plan = done.future.result()
                    except PlannerCancelled:
                        pass
                    except PlannerException as exc:
                        stats.faults += 1
                        consecutive_faults += 1
                        self.emit("planner_fault", t, error=type(exc).__name__, message=str(exc))
                    else:
                        consecutive_faults = 0
                        waited = time.perf_counter() - done.sent
                        latency = waited if latency is None else 0.7 * latency + 0.3 * waited
                        offset = moves - done.moves_at_ask  # actions the robot has executed since its observation
                        if offset >= limit:
                            self.count_plan(plan, t, stats, used=False)  # paid for, though too late to use
                            self.emit("chunk_stale", t, request_id=plan.request_id, skipped=offset)
                        else:
                            self.count_plan(plan, t, stats)
                            chunk, context, idx, first = plan.actions[: cfg.chunk], plan.context, offset, offset
                            self.start_chunk(obs, chunk[idx], context, t, stats)
                            self.emit(
                                "chunk_received",
                                t,
                                reason=done.reason,
                                request_id=plan.request_id,
                                server_id=plan.server_id,
                                rtt_ms=round(plan.rtt_ms, 3),
                                asked_at=done.asked_at,
                                start_index=offset,
                            )
                if consecutive_faults >= cfg.max_consecutive_faults:
                    stats.aborted = f"{consecutive_faults} planner faults in a row"
                    break
                # 2. the chunk runs out, or the verifier rejects its next action
                reason: str | None = None
                if chunk is not None and idx >= limit:
                    chunk, reason = None, "exhausted"
                override: np.ndarray | None = None
                checking = not (rt.keep_moving and pending is not None and pending.reason == "deviation")
                due = idx > first and idx % cfg.verify_every == 0
                if chunk is not None and cfg.policy == "sv" and checking and due:
                    assert context is not None
                    override = self.verify(obs, chunk[idx], context, idx, idx - first, t, stats, chunk=chunk)
                    if override is None:
                        reason = "deviation"
                        if rt.keep_moving:  # go on with this chunk while the new one is computed
                            override = chunk[idx]
                        else:
                            chunk = None
                        if pending is not None:  # asked from an older observation than this one
                            self.planner.cancel(pending.future)
                            pending = None
                # 3. ask: nothing to execute, or (prefetch) the chunk ends within the lead
                if pending is None:
                    if chunk is None or reason == "deviation":
                        ask = reason or ("start" if stats.planner_calls == 0 and stats.faults == 0 else "retry")
                    elif rt.prefetch and limit - idx <= self._lead(latency) < limit:
                        ask = "prefetch"  # (a reply slower than the whole horizon would start past it: unusable)
                    else:
                        ask = None
                    if ask is not None:
                        future = self.planner.plan_async(obs, timeout=cfg.plan_timeout)
                        pending = _Pending(future, t, moves, ask, time.perf_counter())
                        self.emit("plan_requested", t, reason=ask)
                # 4. act (or stall) and wait for the next tick
                if chunk is None:
                    action = self.hold_action(last_action)
                    stats.hold_steps += 1
                else:
                    action = chunk[idx] if override is None else override
                    if cfg.verifier_gripper:
                        assert context is not None
                        action = self.with_verifier_gripper(action, obs, context, t, stats)
                    idx += 1
                    moves += 1
                last_action = np.asarray(action, np.float32)
                obs, ended = self.step_env(action, t, stats)
                t += 1
                if ended:
                    break
                delay = start + t * period - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        finally:
            if pending is not None:
                self.planner.cancel(pending.future)
        return self.finish_episode(stats, t, start, stall_steps=stats.hold_steps)
