"""`RealtimeRuntime`: `EdgeRuntime` on the wall clock, the planner's latency left in.

The paper pauses the simulator while the planner computes. Here the environment steps at a fixed
rate (20 Hz) whatever the planner does; the loop, its safety rules and its decisions are
`EdgeRuntime`'s (`client/runtime.py` describes prefetch, late-chunk alignment and `keep_moving`).
"""

from __future__ import annotations

from typing import Any

from svvla.client.config import RealtimeConfig
from svvla.client.runtime import EdgeRuntime

__all__ = ["RealtimeConfig", "RealtimeRuntime"]


class RealtimeRuntime(EdgeRuntime):
    """Algorithm 1 (policy `sv`) or BASE (`open-loop`) stepping at `realtime.hz` of wall time."""

    def __init__(self, *args: Any, realtime: RealtimeConfig | None = None, **kwargs: Any) -> None:
        super().__init__(*args, realtime=realtime or RealtimeConfig(), **kwargs)
