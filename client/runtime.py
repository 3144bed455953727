"""`EdgeRuntime`: Algorithm 1 of the paper against any gymnasium-style environment, in one loop.

Per step: with no chunk, or the chunk used up, ask for a plan and execute its first action. Otherwise
(policy `sv`) check the planned a_t — with the paper's verifier (a'_t from the current image and F0,
E_t against tau) or with a replan gate (P(a fresh plan differs) against its calibrated threshold) —
and either execute it or drop the rest of the chunk, ask for a new plan from the current observation
and execute its first action. The per-step decisions are `StepRule`'s (`client/step_rule.py`):
`verify_every`, `min_replan_gap` (a rejected step of a young chunk executes a'_t), `replan_backoff`,
`replan_budget` (a token bucket of deviation replans: a stuck episode asks at a bounded rate), the
execution horizon, and the paper's no-replanning ablation (`verifier-action`).

Pacing is a component the loop is given (`client/pacing.py`). Paused (the default, as in the paper): a
request blocks, the environment waits, the chunk starts at its index 0. Wall clock (`realtime=RealtimeConfig`):
the environment steps at `hz` whatever the planner does; requests go out on a background thread; a step
with no valid action holds still; a chunk is planned for the observation it was asked with, so on arrival
the actions for the steps the robot has executed since are skipped (index = moves since the request, or
with `align` "position" the index whose planned position is nearest the robot's), and it replaces the rest
of the current chunk; `prefetch`, `keep_moving` and `stretch` are the wall clock's (`WallClock`). The
safety rules are the loop's, not a pacing's: never an action past the end of the chunk held; hold still
(zero motion, gripper as it was) when no valid action is left; give the episode up after
`max_consecutive_faults` failed requests in a row while holding.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np
from svvla.client.checks import Checker, Step, checker_for
from svvla.client.config import EdgeConfig, Policy, RealtimeConfig
from svvla.client.deviation import deviation, normalize_action
from svvla.client.errors import PlannerCancelled, PlannerException
from svvla.client.gate import TorchGate
from svvla.client.pacing import pacing_for
from svvla.client.plan_source import PlanSource, ReceivedPlan
from svvla.client.recording import StepFrame
from svvla.client.step_rule import ChunkState, StepRule
from svvla.client.verifier import Verifier
from svvla.protocol import ServerInfo
from svvla.protocol.actions import unnormalize

log = logging.getLogger(__name__)

__all__ = ["EdgeConfig", "EdgeRuntime", "EpisodeStats", "Policy", "RealtimeConfig", "episode_means"]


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
    corrections: int = 0  # planned actions replaced by a correcting gate's estimate of a fresh plan's
    hold_steps: int = 0
    slow_steps: int = 0  # real time with a stretch: steps that ran part of an action while the next chunk computed
    faults: int = 0
    deferred: int = 0  # deviation replans the replan budget denied (the chunk ran on)
    planner_ms: float = 0.0
    target_passes: int = 0  # decoder passes the planner reported (an autoregressive planner's; 0: none reported)
    draft_passes: int = 0  # draft-model passes it reported (speculative decoding)
    decoded_tokens: int = 0  # action values (chunk length x action dim) of the chunks whose passes were reported
    transport_ms: float = 0.0
    verifier_ms: float = 0.0
    wall_s: float = 0.0
    aborted: str | None = None
    deviations: list[float] = field(default_factory=list)
    # E*_t of each deviation replan whose plan arrived: its first action against the a_t it replaced (no extra call)
    replan_needs: list[float] = field(default_factory=list)
    verify_steps: list[int] = field(default_factory=list)  # the step of each entry of `deviations`
    replan_steps: list[int] = field(default_factory=list)  # the checks that asked for a plan (past gap and backoff)
    score_name: str = "E_t"  # what `deviations` holds: E_t, or a replan gate's replan probability
    score_threshold: float | None = None  # what a score is compared with: tau, or the gate's calibrated p
    chunk_steps: list[int] = field(default_factory=list)  # steps at which a new chunk began
    perturbations: list[dict[str, Any]] = field(default_factory=list)  # dynamic scenes: what the scene did

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["deviations"] = [round(x, 5) for x in self.deviations]
        d["replan_needs"] = [round(x, 5) for x in self.replan_needs]
        return d


EventSink = Callable[[dict[str, Any]], None]


class EpisodeObserver(Protocol):
    """Sees every step and event of every episode (`client/recording.py`'s Rerun recorder); its calls
    from the control loop must return at once."""

    def begin(self, meta: dict[str, Any]) -> None: ...

    def frame(self, f: StepFrame) -> bool: ...

    def event(self, event: dict[str, Any]) -> None: ...

    def end(self, result: dict[str, Any], wait: bool = True, timeout: float = 30.0) -> None: ...


@dataclass
class _Request:
    """A plan asked for and not yet received."""

    future: Future
    asked_at: int  # step whose observation the request carries
    moves_at_ask: int  # moves executed before it
    proprio_at_ask: np.ndarray | None  # the proprio of the observation it carries (position alignment)
    reason: str
    sent: float


@dataclass
class Episode:
    """Everything one episode's loop carries from step to step."""

    obs: Any
    stats: EpisodeStats
    t: int = 0
    moves: int = 0  # actions executed (not holds)
    chunk: np.ndarray | None = None
    context: np.ndarray | None = None
    idx: int = 0
    first: int = 0
    gap: int = 1  # replan backoff
    part: int = 0  # real time with a stretch: steps already spent on chunk[idx] while the next chunk computes
    last_action: np.ndarray | None = None
    faults_in_row: int = 0
    pending: _Request | None = None
    latency_s: float | None = None  # EMA of request-to-arrival seconds (wall clock)
    credit: int = 0  # the replan budget's credit in steps at step `credit_t` (`EdgeConfig.replan_budget`)
    credit_t: int = 0
    replaced: tuple[np.ndarray, int] | None = None  # a deviation replan's a_t and youngest checked age, until its plan

    def state(self) -> ChunkState:
        return ChunkState(held=self.chunk is not None, idx=self.idx, first=self.first, gap=self.gap)


class EdgeRuntime:
    """Run episodes of `env` with chunks from `planner`, checked step by step by `checker` (a reference-
    action verifier or a replan gate, wrapped by `client/checks.py`); paused, or on the wall clock with
    `realtime`."""

    def __init__(
        self,
        env: Any,
        planner: PlanSource,
        checker: Verifier | TorchGate | Checker | None,
        config: EdgeConfig,
        info: ServerInfo | None = None,
        sinks: tuple[EventSink, ...] = (),
        realtime: RealtimeConfig | None = None,
        observer: EpisodeObserver | None = None,
    ) -> None:
        if realtime is not None and config.policy == "verifier-action":
            raise ValueError("the real-time runtime runs policies 'sv' and 'open-loop'")
        self.env = env
        self.planner = planner
        self.config = config
        self.pacing = pacing_for(realtime)
        self.info = info or planner.info()
        if config.chunk > self.info.chunk_size:
            raise ValueError(f"chunk {config.chunk} exceeds the planner's chunk size {self.info.chunk_size}")
        self._low = np.asarray(self.info.action_low, np.float64)
        self._high = np.asarray(self.info.action_high, np.float64)
        self.checker = checker_for(checker, config, self.info)
        stands_in = self.checker is None or self.checker.stands_in
        self.rule = StepRule(config, stands_in=stands_in, adjusts=self.checker is not None and self.checker.corrects)
        self.sinks = sinks
        self.observer = observer
        self.events: list[dict[str, Any]] = []
        self._t0 = time.perf_counter()  # events carry seconds since the episode began

    def emit(self, kind: str, step: int, **fields: Any) -> None:
        event = {"kind": kind, "step": step, "t_s": round(time.perf_counter() - self._t0, 4), **fields}
        self.events.append(event)
        for sink in self.sinks:
            sink(event)
        if self.observer is not None:
            self.observer.event(event)

    # ---- the loop ------------------------------------------------------------------------------

    def run_episode(self, seed: int, on_frame: Callable[[Mapping[str, Any]], None] | None = None) -> EpisodeStats:
        cfg = self.config
        ep = self.start_episode(seed)
        start = time.perf_counter()
        try:
            while True:
                if on_frame is not None:
                    on_frame(ep.obs)
                self._receive(ep)  # a reply that has arrived replaces what is left of the chunk
                reason: str | None = None
                override: np.ndarray | None = None
                state = ep.state()
                use = self.rule.use(state)
                if self.rule.exhausted(state):
                    ep.chunk, reason = None, "exhausted"
                elif use == "reference":  # ablation: the verifier's own action, never a replan
                    override = self._checker_action(ep)
                elif use == "check":
                    override, reason = self._check(ep)
                elif use == "adjust":
                    override = self._corrected(ep, self._checker().action(self._step(ep)))
                self._ask(ep, reason)
                if ep.chunk is None:  # no valid action: hold still, keep the gripper as it was
                    if ep.faults_in_row >= cfg.max_consecutive_faults:
                        ep.stats.aborted = f"{ep.faults_in_row} planner faults in a row"
                        break
                    action = self.hold_action(ep.last_action)
                    ep.stats.hold_steps += 1
                    self.emit("hold", ep.t)
                else:
                    action = ep.chunk[ep.idx] if override is None else override
                    if cfg.verifier_gripper:
                        action = self.with_verifier_gripper(action, ep)
                    stretch = self._stretch(ep)
                    if stretch > 1:  # a part of the action: the chunk moves on after `stretch` of them
                        action = self.slowed(action, stretch)
                        ep.stats.slow_steps += 1
                        ep.part += 1
                    if ep.part == 0 or ep.part >= stretch:
                        ep.part = 0
                        ep.idx += 1
                        ep.moves += 1
                ep.last_action = np.asarray(action, np.float32)
                if self.observer is not None:
                    self.observer.frame(self._frame(ep))
                ep.obs, ended = self.step_env(action, ep.t, ep.stats)
                ep.t += 1
                if ended:
                    break
                self.pacing.wait_tick(start, ep.t)  # (paused: at once)
        finally:
            if ep.pending is not None:
                self.planner.cancel(ep.pending.future)
        return self.finish_episode(ep.stats, ep.t, start)

    def _frame(self, ep: Episode) -> StepFrame:
        """What step t saw and did, for the observer (called after the action is chosen, before it runs);
        its wall time on the events' clock, so both line up on the recording's `wall` timeline."""
        assert ep.last_action is not None
        planned = new_chunk = reference = None
        if ep.chunk is not None:
            planned = ep.chunk[ep.idx - 1]  # (the index has moved on past the action executed)
            if ep.idx - 1 == ep.first:
                new_chunk = ep.chunk[ep.first : self.config.horizon]
        shown = self.checker.shown(ep.t) if self.checker is not None else None
        if shown is not None:
            reference = self.to_action(shown)
        score = threshold = None
        if ep.stats.verify_steps and ep.stats.verify_steps[-1] == ep.t:
            score = ep.stats.deviations[-1]
            threshold = self._score_threshold()
        obs = ep.obs
        return StepFrame(
            step=ep.t,
            wall_s=time.perf_counter() - self._t0,
            images=dict(obs.get("images", {})),
            proprio=np.asarray(obs.get("proprio", ()), np.float32),
            executed=ep.last_action,
            planned=planned,
            reference=reference,
            score=score,
            threshold=threshold,
            score_name=self._score_name(),
            new_chunk=new_chunk,
        )

    def _score_name(self) -> str:
        """What a check's score is: the deviation E_t, or a replan gate's replan probability."""
        return "E_t" if self.checker is None else self.checker.score_name

    def _score_threshold(self) -> float:
        """What a check's score is compared with: tau, or the gate's calibrated threshold."""
        return self.config.tau if self.checker is None else self.checker.threshold

    def _checker(self) -> Checker:
        assert self.checker is not None  # (the rule checks, adjusts and asks for references only with one)
        return self.checker

    def _step(self, ep: Episode) -> Step:
        assert ep.chunk is not None and ep.context is not None
        return Step(t=ep.t, obs=ep.obs, context=ep.context, chunk=ep.chunk, idx=ep.idx)

    def _checker_action(self, ep: Episode) -> np.ndarray:
        """The checker's own action for this step, in env units (the verifier's a'_t)."""
        action = self._checker().action(self._step(ep))
        assert action is not None
        return self.to_action(action)

    def _check(self, ep: Episode) -> tuple[np.ndarray | None, str | None]:
        """This step's check: (the action to execute instead of the planned one, the reason to ask for a
        plan). A replan drops the chunk, or with `keep_moving` goes on with it while the new one comes."""
        checker, step = self._checker(), self._step(ep)
        if self.pacing.keep_moving and ep.pending is not None:
            if ep.pending.reason == "deviation":  # the replan is on its way: go on unchecked (corrected)
                return (self._corrected(ep, checker.action(step)) if checker.corrects else None), None
        state = ep.state()
        found = checker.assess(step)
        ep.stats.deviations.append(found.score)
        ep.stats.verify_steps.append(ep.t)
        verdict = self.rule.judge(found.score, found.threshold, state)
        if verdict == "accept":
            self.emit("step_accepted", ep.t, index=ep.idx, deviation=found.score)
            return self._corrected(ep, found.action), None
        if verdict == "correct":
            assert found.action is not None
            ep.stats.fallbacks += 1
            self.emit("verifier_fallback", ep.t, index=ep.idx, deviation=found.score, tau=found.threshold)
            return self.to_action(found.action), None
        if self.config.replan_budget:
            allowed, ep.credit = self.rule.budget_spend(ep.credit, ep.t - ep.credit_t)
            ep.credit_t = ep.t
            if not allowed:  # over budget: run on with the chunk, ask again later
                ep.stats.deferred += 1
                self.emit("replan_deferred", ep.t, index=ep.idx, deviation=found.score, credit=ep.credit)
                return self._corrected(ep, found.action), None
        ep.stats.replans += 1
        ep.stats.replan_steps.append(ep.t)
        ep.gap = self.rule.gap_after_replan(state)
        ep.replaced = (np.asarray(step.planned, np.float64), self.rule.youngest_checked(state))
        self.emit("deviation_replan", ep.t, index=ep.idx, deviation=found.score, tau=found.threshold)
        if ep.pending is not None:  # asked from an older observation than this one
            self.planner.cancel(ep.pending.future)
            ep.pending = None
        if self.pacing.keep_moving:
            moved = self._corrected(ep, found.action)
            return (step.planned if moved is None else moved), "deviation"
        ep.chunk = None
        return None, "deviation"

    def _corrected(self, ep: Episode, fresh: np.ndarray | None) -> np.ndarray | None:
        """With a correcting gate, the action to execute for the chunk's a_t in its place: the gate's estimate
        of a fresh plan's (normalised `fresh`), where it differs from a_t by more than `correct_min`
        (None: execute a_t as planned). Only ever a_t of the chunk held, never one past its end."""
        cfg = self.config
        if self.checker is None or not self.checker.corrects or fresh is None:
            return None
        assert ep.chunk is not None and ep.idx < cfg.horizon
        if cfg.correct_min > 0 and deviation(fresh, ep.chunk[ep.idx], self._low, self._high) <= cfg.correct_min:
            return None
        ep.stats.corrections += 1
        return self.to_action(fresh)

    def _ask(self, ep: Episode, reason: str | None) -> None:
        """Ask for a plan when there is none to execute, after a deviation, or (prefetch) when the chunk
        ends within the lead. Paused: the request blocks and its chunk starts now."""
        if ep.pending is not None:
            return
        horizon = self.config.horizon
        if ep.chunk is None or reason == "deviation":
            ask = reason or ("start" if ep.stats.planner_calls == 0 and ep.stats.faults == 0 else "retry")
        elif self.pacing.prefetch_due(horizon - ep.idx, horizon, ep.latency_s):
            ask = "prefetch"
        else:
            return
        sent = time.perf_counter()
        future = self.pacing.request(self.planner, ep.obs, self.config.plan_timeout)
        if self.pacing.blocking:
            ep.pending = _Request(future, ep.t, ep.moves, None, ask, sent)
            self._receive(ep)
        else:
            proprio = np.asarray(ep.obs.get("proprio", ()), np.float64)
            ep.pending = _Request(future, ep.t, ep.moves, proprio, ask, sent)
            self.emit("plan_requested", ep.t, reason=ask)

    def _receive(self, ep: Episode) -> None:
        """Take a reply that has arrived: a fault (counted), a cancelled request (nothing), a chunk too
        late to use (paid for), or the new chunk, started at the index the robot has reached."""
        done = ep.pending
        if done is None or not done.future.done():
            return
        ep.pending = None
        try:
            plan = done.future.result()
        except PlannerCancelled:
            return
        except PlannerException as exc:
            ep.stats.faults += 1
            ep.faults_in_row += 1
            self.emit("planner_fault", ep.t, error=type(exc).__name__, message=str(exc))
            return
        ep.faults_in_row = 0
        waited = time.perf_counter() - done.sent
        ep.latency_s = waited if ep.latency_s is None else 0.7 * ep.latency_s + 0.3 * waited
        offset = ep.moves - done.moves_at_ask  # actions the robot has executed since its observation
        if offset >= self.config.horizon:
            self.count_plan(plan, ep.t, ep.stats, used=False)  # paid for, though too late to use
            self.emit("chunk_stale", ep.t, request_id=plan.request_id, skipped=offset)
            return
        self.count_plan(plan, ep.t, ep.stats)
        if done.reason == "deviation" and ep.replaced is not None:
            self._confirm(ep, plan.actions[0])
        offset = self.pacing.start_index(
            plan.actions, self.config.horizon, offset, done.proprio_at_ask, ep.obs.get("proprio")
        )
        ep.chunk, ep.context, ep.idx, ep.first = plan.actions[: self.config.chunk], plan.context, offset, offset
        ep.part = 0
        if self.checker is not None:
            self.checker.start_chunk(self._step(ep))
        fields = {} if self.pacing.blocking else {"asked_at": done.asked_at, "start_index": offset}
        self.emit(
            "chunk_received",
            ep.t,
            reason=done.reason,
            request_id=plan.request_id,
            server_id=plan.server_id,
            rtt_ms=round(plan.rtt_ms, 3),
            inference_ms=round(plan.server_timing.inference_ms, 3),
            transport_ms=round(plan.transport_ms, 3),
            **fields,
        )

    def _confirm(self, ep: Episode, fresh_first: np.ndarray) -> None:
        """A deviation replan's plan has come: its first action (planned from the observation the replan saw)
        against the a_t it replaced is that replan's E*_t, recorded, and with `confirm_tau` it moves the gap."""
        assert ep.replaced is not None
        planned, youngest = ep.replaced
        ep.replaced = None
        skip = None if self.checker is None else self.checker.replan_skip
        needed = deviation(
            normalize_action(fresh_first, self._low, self._high), planned, self._low, self._high, skip=skip
        )
        ep.stats.replan_needs.append(needed)
        ep.gap = self.rule.gap_after_plan(ep.gap, youngest, needed)

    # ---- pieces --------------------------------------------------------------------------------

    def _stretch(self, ep: Episode) -> int:
        """Steps each action of the chunk held takes now (the pacing's stretch while the next chunk computes
        and this one runs on: a prefetch, or a deviation replan with `keep_moving`)."""
        moving_on = ep.chunk is not None and ep.pending is not None and ep.pending.reason in ("prefetch", "deviation")
        return self.pacing.stretch(moving_on)

    def slowed(self, action: np.ndarray, parts: int) -> np.ndarray:
        """One of `parts` equal parts of `action`'s motion (every dimension but the gripper's is a delta),
        the gripper command as it is."""
        out = np.asarray(action, np.float32) / parts
        out[self.config.gripper_index] = action[self.config.gripper_index]
        return out

    def with_verifier_gripper(self, action: np.ndarray, ep: Episode) -> np.ndarray:
        """`action` with the gripper command the verifier gives for step t."""
        g = self.config.gripper_index
        out = np.array(action, np.float32)
        out[g] = self._checker_action(ep)[g]
        return out

    def to_action(self, reference: np.ndarray) -> np.ndarray:
        """A checker's normalised action in the environment's action units."""
        return unnormalize(reference, self._low, self._high)

    def count_plan(self, plan: ReceivedPlan, t: int, stats: EpisodeStats, used: bool = True) -> None:
        """A chunk that arrived at step t: its call and its time (and, `used`, that it starts there)."""
        stats.planner_calls += 1
        stats.planner_ms += plan.server_timing.inference_ms + plan.server_timing.queue_ms
        if plan.server_timing.target_passes is not None:  # a planner that decodes token by token says how
            stats.target_passes += plan.server_timing.target_passes
            stats.draft_passes += plan.server_timing.draft_passes or 0
            stats.decoded_tokens += plan.actions.size
        stats.transport_ms += plan.transport_ms
        if used:
            stats.chunk_steps.append(t)

    def hold_action(self, last_action: np.ndarray | None) -> np.ndarray:
        """Hold still: no motion, the gripper as it was (open before the first action)."""
        action = np.zeros(self.info.action_dim, np.float32)
        action[self.config.gripper_index] = -1.0 if last_action is None else last_action[self.config.gripper_index]
        return action

    def start_episode(self, seed: int) -> Episode:
        """Reset the environment and the event log; the episode's starting state."""
        self.events = []
        self._t0 = time.perf_counter()
        if self.checker is not None:
            self.checker.start_episode()
        obs, info = self.env.reset(seed=seed)
        stats = EpisodeStats(
            seed=seed,
            task=str(info.get("task", "")),
            instruction=str(obs.get("instruction", "")),
            suite=str(info.get("suite", "")),
            score_name=self._score_name(),
            score_threshold=self._score_threshold(),
        )
        if self.observer is not None:
            self.observer.begin(
                {
                    "suite": stats.suite,
                    "task": stats.task,
                    "seed": seed,
                    "instruction": stats.instruction,
                    "policy": self.config.policy,
                    "tau": self.config.tau,
                }
            )
        return Episode(obs=obs, stats=stats, credit=self.rule.budget_full)

    def finish_episode(self, stats: EpisodeStats, t: int, start: float) -> EpisodeStats:
        stats.steps = t
        stats.wall_s = time.perf_counter() - start
        if self.checker is not None:
            stats.verifier_calls, stats.verifier_ms = self.checker.calls, self.checker.ms
        self.emit("episode_end", t, success=stats.success, aborted=stats.aborted)
        if self.observer is not None:
            self.observer.end(stats.to_json())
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


def episode_means(episodes: list[EpisodeStats]) -> dict[str, Any]:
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
                "deferred",
                "fallbacks",
                "corrections",
                "hold_steps",
                "slow_steps",
                "faults",
                "planner_ms",
                "target_passes",
                "draft_passes",
                "transport_ms",
                "verifier_ms",
                "wall_s",
            )
        },
    }
