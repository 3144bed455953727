"""How the edge executes chunks (`EdgeConfig`): one schema the runtime, `svvla-edge` and `svvla eval` share."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Literal

Policy = Literal["sv", "open-loop", "verifier-action"]
Align = Literal["time", "position"]


@dataclass(frozen=True)
class EdgeConfig:
    """How the edge executes chunks."""

    policy: Policy = "sv"
    tau: float = 0.2
    chunk: int = 64  # at most this many actions of each plan are used
    execute_horizon: int | None = None  # actions executed per chunk at most (default: chunk); sv replans after them
    verify_every: int = 1  # sv: check every N-th action of a chunk (the paper's official code: 8)
    # sv: a chunk younger than this many actions executes a'_t instead of replanning (a replan gate leaves it unchecked)
    min_replan_gap: int = 0
    # sv: after a replan of a chunk no older than the current gap, double the gap (1, 2, 4, ... up to this
    # many actions; 0: off) and make no check of a chunk younger than it; a chunk that outlives it resets it
    replan_backoff: int = 0
    # sv with replan_backoff: a deviation replan's own plan says whether it was needed (its first action against
    # the a_t it replaced: E*_t, known when it arrives, at no extra call). One that lies within this of a_t was a
    # false alarm and doubles the gap as a quick replan does, whatever the chunk's age (0: off)
    confirm_tau: float = 0.0
    # sv: a budget of deviation replans, a token bucket: at most this many in a burst (0: no budget), one more
    # earned every `budget_refill` steps; a replan it denies is deferred (the chunk runs on, corrected by a
    # correcting gate) and the next check may ask again. A used-up chunk is replanned whatever the budget.
    replan_budget: int = 0
    budget_refill: int = 24
    verifier_gripper: bool = False  # every executed action takes its gripper command from the verifier
    gripper_check: bool = False  # sv: E_t compares the gripper command alone (where the verifier is sharpest)
    relative_check: bool = False  # sv: E_t measures the change of a'_t - a_t since the chunk's first action
    gate_miss: float = 0.1  # a replan gate: the miss rate its calibrated replan threshold was chosen for
    # a replan gate with a correction head: every action of a chunk past its first executes the gate's
    # estimate of what a fresh plan would do now (the planned a_t plus a residual), replans as before
    gate_correct: bool = False
    correct_min: float = 0.0  # gate_correct: keep a_t as planned where the correction moves it by E_t <= this
    plan_timeout: float = 5.0
    max_consecutive_faults: int = 100  # hold steps in a row before the episode is given up
    gripper_index: int = 6

    def __post_init__(self) -> None:
        if self.policy not in ("sv", "open-loop", "verifier-action"):
            raise ValueError(f"policy must be 'sv', 'open-loop' or 'verifier-action', not {self.policy!r}")
        if not 0.0 < self.tau < 1.0:
            raise ValueError("tau must lie in (0, 1)")
        if self.chunk < 1:
            raise ValueError("chunk must be >= 1")
        if self.execute_horizon is not None and not 1 <= self.execute_horizon <= self.chunk:
            raise ValueError("execute_horizon must lie in [1, chunk]")
        if not 1 <= self.verify_every <= self.chunk:
            raise ValueError("verify_every must lie in [1, chunk]")
        if not 0 <= self.min_replan_gap <= self.chunk:
            raise ValueError("min_replan_gap must lie in [0, chunk]")
        if not 0 <= self.replan_backoff <= self.chunk:
            raise ValueError("replan_backoff must lie in [0, chunk]")
        if not 0.0 <= self.confirm_tau < 1.0:
            raise ValueError("confirm_tau must lie in [0, 1)")
        if self.confirm_tau and not self.replan_backoff:
            raise ValueError("confirm_tau moves the replan backoff: it needs replan_backoff")
        if self.replan_budget < 0 or self.budget_refill < 1:
            raise ValueError("replan_budget must be >= 0 and budget_refill >= 1")
        if self.replan_budget and self.policy != "sv":
            raise ValueError("replan_budget limits deviation replans: it needs policy 'sv'")
        if self.relative_check and self.policy != "sv":
            raise ValueError("relative_check is a way of checking: it needs policy 'sv'")
        if not 0.0 <= self.gate_miss < 1.0:
            raise ValueError("gate_miss must lie in [0, 1)")
        if self.gate_correct and (self.policy != "sv" or self.verifier_gripper or self.relative_check):
            raise ValueError(
                "gate_correct (a correcting replan gate) runs with policy 'sv' only, and has no reference action "
                "for verifier_gripper or relative_check"
            )
        if not 0.0 <= self.correct_min < 1.0:
            raise ValueError("correct_min must lie in [0, 1)")
        if self.gripper_check and self.verifier_gripper:
            raise ValueError("gripper_check compares the gripper alone; verifier_gripper leaves it out: pick one")

    @property
    def horizon(self) -> int:
        return self.execute_horizon or self.chunk


@dataclass(frozen=True)
class RealtimeConfig:
    """Wall-clock pacing: the environment steps at `hz` whatever the planner does."""

    hz: float = 20.0
    prefetch: bool = False
    lead_steps: int | None = None  # prefetch this many actions before the chunk's end (None: from the measured latency)
    # sv: on a deviation, ask for a new chunk but keep executing the current one (unchecked) until it arrives,
    # then start the new one where the robot is (index = moves since the request); hold only past its end
    keep_moving: bool = False
    # where a late chunk starts: "time", at the index of the moves made since its observation (right when
    # the robot stood still or ran that chunk's own prefix); "position", at the action whose planned
    # end-effector position (the observation's, plus the chunk's position deltas) is nearest where the
    # robot is now (right when it ran another chunk meanwhile: keep_moving, prefetch)
    align: Align = "time"
    # with prefetch or keep_moving: each action executed while the next chunk computes is spread over this many
    # steps (its motion split in equal parts, the gripper as planned), so the robot creeps along the chunk it
    # holds and uses fewer of its actions before the new one arrives (1: at full speed)
    stretch: int = 1
    position_scale: float = 0.05  # metres per unit of an action's first three dimensions (LIBERO's OSC_POSE)

    def __post_init__(self) -> None:
        if self.hz <= 0:
            raise ValueError("hz must be positive")
        if self.align not in ("time", "position"):
            raise ValueError(f"align must be 'time' or 'position', not {self.align!r}")
        if self.position_scale <= 0:
            raise ValueError("position_scale must be positive")
        if self.stretch < 1:
            raise ValueError("stretch must be >= 1")
        if self.stretch > 1 and not (self.keep_moving or self.prefetch):
            raise ValueError("stretch slows moves made while the next chunk computes: it needs prefetch or keep_moving")
        if self.lead_steps is not None and self.lead_steps < 1:
            raise ValueError("lead_steps must be >= 1")


SETTABLE = {f.name: f for f in fields(EdgeConfig) if f.name not in ("plan_timeout",)}
"""EdgeConfig fields `--set key=value` reaches (the plan timeout has its own flag)."""


def parse_settings(items: list[str]) -> dict[str, Any]:
    """`key=value` strings -> EdgeConfig field values, typed by the field's default (int, float, bool,
    str, or an int that may be `none`); a clear error for an unknown key or a value of the wrong kind."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in SETTABLE:
            raise ValueError(f"--set {item!r}: want key=value with key one of {', '.join(sorted(SETTABLE))}")
        default = SETTABLE[key].default
        text = raw.strip()
        try:
            if isinstance(default, bool):
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                value: Any = text.lower() in ("true", "1")
            elif isinstance(default, int) or (default is None and key == "execute_horizon"):
                value = None if text.lower() == "none" else int(text)
            elif isinstance(default, float):
                value = float(text)
            else:
                value = text
        except ValueError:
            raise ValueError(f"--set {item!r}: {key} takes a {type(default).__name__}") from None
        out[key] = value
    return out
