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
    # sv with replan_backoff: a replan also counts as quick (the gap doubles) when the chunk it drops executed at
    # most this many actions, however small the gap was (0: only a replan made as soon as the gap allowed)
    backoff_quick_age: int = 0
    # sv with replan_backoff: a chunk that outlives the gap halves it instead of resetting it to 1, so one calm
    # chunk does not send the edge back up the whole ladder of quick replans (1, 2, 4, ...)
    backoff_halve: bool = False
    # sv with replan_backoff: a deviation replan's own plan says whether it was needed (its first action against
    # the a_t it replaced: E*_t, known when it arrives, at no extra call). One that lies within this of a_t was a
    # false alarm and doubles the gap as a quick replan does, whatever the chunk's age (0: off)
    confirm_tau: float = 0.0
    # with confirm_tau: a replan its plan confirms (E*_t above confirm_tau) sets the gap back to 1, so the checks
    # stay close where fresh plans really change (a grasp, a slip), and only false alarms back off
    confirm_reset: bool = False
    # with confirm_tau and a replan gate: a false alarm also moves the gate's replan head up by this much (tau 0.1 to
    # 0.15, ..., up to its largest head calibrated at gate_miss), so the next replan needs stronger evidence; a
    # confirmed replan brings it back to tau (0: off)
    confirm_raise: float = 0.0
    # sv: a budget of deviation replans, a token bucket: at most this many in a burst (0: no budget), one more
    # earned every `budget_refill` steps; a replan it denies is deferred (the chunk runs on, corrected by a
    # correcting gate) and the next check may ask again. A used-up chunk is replanned whatever the budget.
    replan_budget: int = 0
    budget_refill: int = 24
    # the budget holds once the episode has executed this many actions (0: from the start; holds while a plan
    # computes do not count): the early replans that rescue an episode stay free, and only an episode still
    # running by then (a stuck one, mostly) is paced
    budget_after: int = 0
    verifier_gripper: bool = False  # every executed action takes its gripper command from the verifier
    gripper_check: bool = False  # sv: E_t compares the gripper command alone (where the verifier is sharpest)
    relative_check: bool = False  # sv: E_t measures the change of a'_t - a_t since the chunk's first action
    gate_miss: float = 0.1  # a replan gate: the miss rate its calibrated replan threshold was chosen for
    # a replan gate with a correction head: every action of a chunk past its first executes the gate's
    # estimate of what a fresh plan would do now (the planned a_t plus a residual), replans as before
    gate_correct: bool = False
    correct_min: float = 0.0  # gate_correct: keep a_t as planned where the correction moves it by E_t <= this
    # gate_correct: a replan the gate asks for goes out only where its correction head's estimate of the fresh plan
    # differs from a_t by more than this (E_t); elsewhere the step executes the correction and the chunk runs on, a
    # replan the gate's own estimate says would change little (0: off)
    replan_min: float = 0.0
    # sv: no deviation replan while the chunk holds the gripper closed at a_t and opens it within its next this
    # many actions: the object is being set down where the chunk meant to, and a fresh plan would only move the
    # release by millimetres (the step runs on, corrected with a correcting gate; 0: off)
    release_hold: int = 0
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
        if not 0 <= self.backoff_quick_age <= self.chunk:
            raise ValueError("backoff_quick_age must lie in [0, chunk]")
        if self.backoff_halve and not self.replan_backoff:
            raise ValueError("backoff_halve changes the replan backoff: it needs replan_backoff")
        if not 0.0 <= self.confirm_tau < 1.0:
            raise ValueError("confirm_tau must lie in [0, 1)")
        if self.confirm_tau and not self.replan_backoff:
            raise ValueError("confirm_tau moves the replan backoff: it needs replan_backoff")
        if self.confirm_reset and not self.confirm_tau:
            raise ValueError("confirm_reset acts on confirmed replans: it needs confirm_tau")
        if not 0.0 <= self.confirm_raise < 1.0:
            raise ValueError("confirm_raise must lie in [0, 1)")
        if self.confirm_raise and not self.confirm_tau:
            raise ValueError("confirm_raise acts on false alarms: it needs confirm_tau")
        if self.replan_budget < 0 or self.budget_refill < 1 or self.budget_after < 0:
            raise ValueError("replan_budget and budget_after must be >= 0 and budget_refill >= 1")
        if self.budget_after and not self.replan_budget:
            raise ValueError("budget_after says when the replan budget starts to hold: it needs replan_budget")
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
        if not 0.0 <= self.replan_min < 1.0:
            raise ValueError("replan_min must lie in [0, 1)")
        if self.replan_min and not self.gate_correct:
            raise ValueError("replan_min reads a correcting gate's estimate of the fresh plan: it needs gate_correct")
        if self.release_hold < 0:
            raise ValueError("release_hold must be >= 0")
        if self.release_hold and self.policy != "sv":
            raise ValueError("release_hold holds back deviation replans: it needs policy 'sv'")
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
