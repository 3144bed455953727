"""`EdgeRuntime`: Algorithm 1 of the paper against any gymnasium-style environment.

Per step: with no chunk, or the chunk used up, plan and execute its first action. Otherwise
(policy `sv`) ask the verifier for a'_t from the current image and F0, compute E_t, and either
execute the planned a_t (E_t <= tau) or drop the rest of the chunk, replan from the current
observation and execute the new chunk's first action (`verify_every` N > 1 checks only every N-th
action, as the paper's official code does with 8; `min_replan_gap` G > 0 never replans a chunk
younger than G actions: a rejected action of such a chunk is replaced by the verifier's a'_t, since
a plan made from nearly the same observation would be the same plan). With `verifier_gripper` the
gripper command of every executed action is the verifier's (its wrist-camera view of the fingers
is closer to now than the plan), and E_t compares the other dimensions; with `gripper_check` E_t
compares the gripper command alone (a plan that closes on nothing, or carries what has slipped);
with `relative_check` E_t compares a'_t - a_t with its value at the chunk's first action, so that a
verifier that disagrees with every fresh plan in some state does not replan there step after step.
Policy `open-loop` executes `execute_horizon` actions of each chunk (BASE in the paper); given to
`sv`, it caps a chunk's run, so that sv is a clock with early cancel-on-deviation.
`verifier-action` executes the verifier's a'_t instead of the planned action and replans only when
the chunk is used up (the paper's "w/o replanning" ablation). When the planner fails, the robot
holds still (zero motion, gripper as it was) and the runtime retries next step; it never executes
an action past the end of the chunk it holds.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
from svvla.client.deviation import action_gap, deviation, normalize_action
from svvla.client.errors import PlannerException
from svvla.client.plan_source import PlanSource, ReceivedPlan
from svvla.client.verifier import Verifier
from svvla.protocol import ServerInfo

log = logging.getLogger(__name__)

Policy = Literal["sv", "open-loop", "verifier-action"]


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
    verifier_gripper: bool = False  # every executed action takes its gripper command from the verifier
    gripper_check: bool = False  # sv: E_t compares the gripper command alone (where the verifier is sharpest)
    relative_check: bool = False  # sv: E_t measures the change of a'_t - a_t since the chunk's first action
    gate_miss: float = 0.1  # a replan gate: the miss rate its calibrated replan threshold was chosen for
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
        if self.relative_check and self.policy != "sv":
            raise ValueError("relative_check is a way of checking: it needs policy 'sv'")
        if not 0.0 <= self.gate_miss < 1.0:
            raise ValueError("gate_miss must lie in [0, 1)")
        if self.gripper_check and self.verifier_gripper:
            raise ValueError("gripper_check compares the gripper alone; verifier_gripper leaves it out: pick one")

    @property
    def horizon(self) -> int:
        return self.execute_horizon or self.chunk


@dataclass
class EpisodeStats:
    """What one episode cost and achieved; one JSON object per episode in reports."""

    seed: int
    task: str
    instruction: str
    suite: str = ""
    success: bool = False
    steps: int = 0
    planner_calls: int = 0
    verifier_calls: int = 0
    replans: int = 0
    fallbacks: int = 0  # rejected actions of a chunk too young to replan, replaced by the verifier's
    hold_steps: int = 0
    faults: int = 0
    planner_ms: float = 0.0
    transport_ms: float = 0.0
    verifier_ms: float = 0.0
    wall_s: float = 0.0
    aborted: str | None = None
    deviations: list[float] = field(default_factory=list)
    verify_steps: list[int] = field(default_factory=list)  # the step of each entry of `deviations`
    chunk_steps: list[int] = field(default_factory=list)  # steps at which a new chunk began
    perturbations: list[dict[str, Any]] = field(default_factory=list)  # dynamic scenes: what the scene did

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["deviations"] = [round(x, 5) for x in self.deviations]
        return d


EventSink = Callable[[dict[str, Any]], None]


class EdgeRuntime:
    """Run episodes of `env` with chunks from `planner`, checked step by step by `verifier`."""

    def __init__(
        self,
        env: Any,
        planner: PlanSource,
        verifier: Verifier | None,
        config: EdgeConfig,
        info: ServerInfo | None = None,
        sinks: tuple[EventSink, ...] = (),
    ) -> None:
        if config.policy in ("sv", "verifier-action") and verifier is None:
            raise ValueError(f"policy {config.policy!r} needs a verifier")
        if config.verifier_gripper and verifier is None:
            raise ValueError("verifier_gripper needs a verifier")
        self.env = env
        self.planner = planner
        self.verifier = verifier
        self.config = config
        self.info = info or planner.info()
        if config.chunk > self.info.chunk_size:
            raise ValueError(f"chunk {config.chunk} exceeds the planner's chunk size {self.info.chunk_size}")
        self._low = np.asarray(self.info.action_low, np.float64)
        self._high = np.asarray(self.info.action_high, np.float64)
        self._gate_p: float | None = None  # a replan gate's calibrated threshold on P(E*_t > tau)
        if getattr(verifier, "is_gate", False):
            if config.policy != "sv" or config.verifier_gripper or config.gripper_check:
                raise ValueError("a replan gate decides replans only: policy 'sv' without -vgrip or -gripcheck")
            if config.relative_check:
                raise ValueError("a replan gate has no reference action for relative_check")
            self._gate_p = verifier.threshold(config.tau, config.gate_miss)  # type: ignore[union-attr]
        self._chunk_norm: tuple[np.ndarray, np.ndarray] | None = None  # (chunk, normalised), for the gate
        self._gap = 1  # replan_backoff: the youngest chunk age that is checked
        self.sinks = sinks
        self.events: list[dict[str, Any]] = []
        self._t0 = time.perf_counter()  # events carry seconds since the episode began
        self._reference: tuple[int, np.ndarray, np.ndarray] | None = None  # (step, F0, a'_t): one call per step
        self._bias: np.ndarray | None = None  # relative_check: a'_t - a_t at the current chunk's first action

    def emit(self, kind: str, step: int, **fields: Any) -> None:
        event = {"kind": kind, "step": step, "t_s": round(time.perf_counter() - self._t0, 4), **fields}
        self.events.append(event)
        for sink in self.sinks:
            sink(event)

    def run_episode(self, seed: int, on_frame: Callable[[Mapping[str, Any]], None] | None = None) -> EpisodeStats:
        cfg = self.config
        obs, stats = self.start_episode(seed)
        chunk: np.ndarray | None = None
        context: np.ndarray | None = None
        idx = 0
        last_action = np.zeros(self.info.action_dim, np.float32)
        last_action[cfg.gripper_index] = -1.0
        consecutive_faults = 0
        start = time.perf_counter()
        t = 0
        while True:
            if on_frame is not None:
                on_frame(obs)
            need_plan: str | None = None
            override: np.ndarray | None = None
            if chunk is None:
                need_plan = "start" if stats.planner_calls == 0 else "retry"
            elif idx >= cfg.horizon:
                need_plan = "exhausted"
            elif cfg.policy == "verifier-action":  # ablation: the verifier's own action, never a replan
                assert context is not None
                override = self.to_action(self.reference(obs, context, t, stats, chunk[idx]))
            elif cfg.policy == "sv" and idx % cfg.verify_every == 0:
                assert context is not None
                override = self.verify(obs, chunk[idx], context, idx, idx, t, stats, chunk=chunk)
                if override is None:
                    need_plan = "deviation"

            if need_plan is not None:
                chunk, context, idx = None, None, 0
                try:
                    plan = self.planner.plan(obs, timeout=cfg.plan_timeout)
                except PlannerException as exc:
                    stats.faults += 1
                    consecutive_faults += 1
                    self.emit("planner_fault", t, error=type(exc).__name__, message=str(exc))
                else:
                    consecutive_faults = 0
                    self.count_plan(plan, t, stats)
                    chunk, context = plan.actions[: cfg.chunk], plan.context
                    self.start_chunk(obs, chunk[0], context, t, stats)
                    self.emit(
                        "chunk_received",
                        t,
                        reason=need_plan,
                        request_id=plan.request_id,
                        server_id=plan.server_id,
                        rtt_ms=round(plan.rtt_ms, 3),
                    )

            if chunk is None:  # no valid plan: hold still, keep the gripper as it was
                if consecutive_faults >= cfg.max_consecutive_faults:
                    stats.aborted = f"{consecutive_faults} planner faults in a row"
                    break
                action = self.hold_action(last_action)
                stats.hold_steps += 1
                self.emit("hold", t)
            else:
                action = chunk[idx] if override is None else override
                if cfg.verifier_gripper:
                    assert context is not None
                    action = self.with_verifier_gripper(action, obs, context, t, stats)
                idx += 1
            last_action = np.asarray(action, np.float32)
            obs, ended = self.step_env(action, t, stats)
            t += 1
            if ended:
                break
        return self.finish_episode(stats, t, start)

    # ---- pieces the real-time runtime shares ---------------------------------------------------

    def verify(self, obs: Mapping[str, Any], planned: np.ndarray, context: np.ndarray, idx: int, age: int, t: int,
               stats: EpisodeStats, chunk: np.ndarray | None = None) -> np.ndarray | None:  # fmt: skip
        """Algorithm 1's check of the planned action at step t (chunk index `idx`, `age` actions of the
        chunk executed): the action to execute (planned, or a'_t for a chunk too young to replan), or
        None to replan. A replan gate needs the `chunk` itself (it reads the next actions too)."""
        if self.config.replan_backoff and age < self._gap:  # replans here have kept coming back: wait
            return planned
        out = self._check(obs, planned, context, idx, age, t, stats, chunk)
        if out is None and self.config.replan_backoff:
            self._gap = min(2 * self._gap, self.config.replan_backoff) if age <= self._gap else 1
        return out

    def _check(self, obs: Mapping[str, Any], planned: np.ndarray, context: np.ndarray, idx: int, age: int, t: int,
               stats: EpisodeStats, chunk: np.ndarray | None) -> np.ndarray | None:  # fmt: skip
        """`verify` without the backoff: the gate's or the verifier's verdict."""
        if self._gate_p is not None:
            if chunk is None:
                raise ValueError("a replan gate needs the chunk being checked")
            if age < self.config.min_replan_gap:  # a replan from nearly the same observation: the same plan
                return planned
            return self._gate(obs, chunk, context, idx, t, stats)
        ref = self.reference(obs, context, t, stats, planned)
        cfg = self.config
        skip = cfg.gripper_index if cfg.verifier_gripper else None
        only = cfg.gripper_index if cfg.gripper_check else None
        e_t = deviation(ref, planned, self._low, self._high, skip=skip, only=only, offset=self._bias)
        stats.deviations.append(e_t)
        stats.verify_steps.append(t)
        if e_t <= self.config.tau:
            self.emit("step_accepted", t, index=idx, deviation=e_t)
            return planned
        if age < self.config.min_replan_gap:
            stats.fallbacks += 1
            self.emit("verifier_fallback", t, index=idx, deviation=e_t, tau=self.config.tau)
            return self.to_action(ref)
        stats.replans += 1
        self.emit("deviation_replan", t, index=idx, deviation=e_t, tau=self.config.tau)
        return None

    def _gate(
        self, obs: Mapping[str, Any], chunk: np.ndarray, context: np.ndarray, idx: int, t: int, stats: EpisodeStats
    ) -> np.ndarray | None:
        """The gate's check: P(a fresh plan now differs from chunk[idx] by more than tau) against its
        calibrated threshold; chunk[idx] to execute, or None to replan. The scores go to `deviations`."""
        assert self._gate_p is not None and self.verifier is not None
        if self._chunk_norm is None or self._chunk_norm[0] is not chunk:
            self._chunk_norm = (chunk, normalize_action(chunk, self._low, self._high))
        v0 = time.perf_counter()
        p = self.verifier.replan_probability(obs, context, self._chunk_norm[1], idx, self.config.tau)  # type: ignore[attr-defined]
        stats.verifier_ms += (time.perf_counter() - v0) * 1000.0
        stats.verifier_calls += 1
        stats.deviations.append(p)
        stats.verify_steps.append(t)
        if p <= self._gate_p:
            self.emit("step_accepted", t, index=idx, deviation=p)
            return chunk[idx]
        stats.replans += 1
        self.emit("deviation_replan", t, index=idx, deviation=p, tau=self._gate_p)
        return None

    def start_chunk(
        self, obs: Mapping[str, Any], first: np.ndarray, context: np.ndarray, t: int, stats: EpisodeStats
    ) -> None:
        """A chunk starts executing at step t with action `first`. With `relative_check`, remember how far
        the verifier is from it now: nothing is stale yet, so that gap is the verifier's own disagreement
        with the planner in this state, which later checks subtract (one verifier call per chunk)."""
        self._bias = None
        if self.config.relative_check:
            ref = self.reference(obs, context, t, stats, first)
            self._bias = action_gap(ref, first, self._low, self._high)

    def reference(
        self, obs: Mapping[str, Any], context: np.ndarray, t: int, stats: EpisodeStats, planned: np.ndarray
    ) -> np.ndarray:
        """The verifier's normalised a'_t for step t, this F0 and the planned a_t (env units; a plan-aware
        verifier sees it): one call however many uses it has."""
        assert self.verifier is not None
        if self._reference is not None and self._reference[0] == t and self._reference[1] is context:
            return self._reference[2]
        v0 = time.perf_counter()
        plan = normalize_action(planned, self._low, self._high) if self.verifier.uses_plan else None
        ref = self.verifier.reference_action(obs["images"][self.verifier.camera], context, plan)
        stats.verifier_ms += (time.perf_counter() - v0) * 1000.0
        stats.verifier_calls += 1
        self._reference = (t, context, ref)
        return ref

    def with_verifier_gripper(
        self, action: np.ndarray, obs: Mapping[str, Any], context: np.ndarray, t: int, stats: EpisodeStats
    ) -> np.ndarray:
        """`action` with the gripper command the verifier gives for step t."""
        g = self.config.gripper_index
        out = np.array(action, np.float32)
        out[g] = self.to_action(self.reference(obs, context, t, stats, action))[g]
        return out

    def to_action(self, reference: np.ndarray) -> np.ndarray:
        """The verifier's normalised a'_t in the environment's action units."""
        ref = np.clip(reference, -1.0, 1.0)
        return (0.5 * (ref + 1.0) * (self._high - self._low) + self._low).astype(np.float32)

    def count_plan(self, plan: ReceivedPlan, t: int, stats: EpisodeStats, used: bool = True) -> None:
        """A chunk that arrived at step t: its call and its time (and, `used`, that it starts there)."""
        stats.planner_calls += 1
        stats.planner_ms += plan.server_timing.inference_ms + plan.server_timing.queue_ms
        stats.transport_ms += plan.transport_ms
        if used:
            stats.chunk_steps.append(t)

    def start_episode(self, seed: int) -> tuple[Any, EpisodeStats]:
        """Reset the environment and the event log; the first observation and empty stats."""
        self.events = []
        self._t0 = time.perf_counter()
        self._reference = None
        self._bias = None
        self._gap = 1  # replan_backoff: the youngest chunk age that is checked
        obs, info = self.env.reset(seed=seed)
        stats = EpisodeStats(
            seed=seed,
            task=str(info.get("task", "")),
            instruction=str(obs.get("instruction", "")),
            suite=str(info.get("suite", "")),
        )
        return obs, stats

    def hold_action(self, last_action: np.ndarray) -> np.ndarray:
        """Hold still: no motion, the gripper as it was."""
        action = np.zeros_like(last_action)
        action[self.config.gripper_index] = last_action[self.config.gripper_index]
        return action

    def finish_episode(self, stats: EpisodeStats, t: int, start: float, **fields: Any) -> EpisodeStats:
        stats.steps = t
        stats.wall_s = time.perf_counter() - start
        self.emit("episode_end", t, success=stats.success, aborted=stats.aborted, **fields)
        return stats

    def step_env(self, action: np.ndarray, t: int, stats: EpisodeStats) -> tuple[Any, bool]:
        """Execute the action of step t; the next observation and whether the episode ended (success
        recorded), logging what a dynamic scene did meanwhile."""
        obs, _, terminated, truncated, info = self.env.step(action)
        if "perturbation" in info:
            stats.perturbations.append(info["perturbation"])
            self.emit("perturbation", t + 1, perturbation=info["perturbation"])
        if terminated or truncated:
            stats.success = bool(info.get("success", terminated))
            return obs, True
        return obs, False


def summarize(episodes: list[EpisodeStats]) -> dict[str, Any]:
    """Means per episode, and the success rate."""
    n = max(len(episodes), 1)

    def mean(attr: str) -> float:
        return round(sum(getattr(e, attr) for e in episodes) / n, 3)

    return {
        "episodes": len(episodes),
        "success_rate": round(sum(e.success for e in episodes) / n, 4),
        **{
            f"mean_{k}": mean(k)
            for k in (
                "steps",
                "planner_calls",
                "verifier_calls",
                "replans",
                "fallbacks",
                "hold_steps",
                "faults",
                "planner_ms",
                "transport_ms",
                "verifier_ms",
                "wall_s",
            )
        },
    }
