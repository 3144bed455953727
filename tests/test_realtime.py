"""The real-time runtime: stalls while the planner computes, prefetch aligned to executed steps."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest
from svvla.client.config import EdgeConfig, RealtimeConfig
from svvla.client.plan_source import ReceivedPlan
from svvla.client.runtime import EdgeRuntime

from tests.fakes import ScriptedGate, ScriptedPlanner, ScriptedVerifier, StepEnv, tags

HZ = 50.0
DELAY = 0.2  # seconds per plan: 10 ticks at 50 Hz


class SlowPlanner(ScriptedPlanner):
    """Takes DELAY seconds per chunk, like a heavy model, and records which step each request saw."""

    def __init__(self, delay: float = DELAY) -> None:
        super().__init__()
        self.delay = delay
        self.lock = threading.Lock()

    def plan(self, obs: Any, *, timeout: float | None = None) -> ReceivedPlan:
        time.sleep(self.delay)
        with self.lock:
            return super().plan(obs, timeout=timeout)


def moves_between(env: StepEnv, a: int, b: int) -> int:
    """Non-hold actions executed in steps a .. b-1 (a hold carries no call tag)."""
    return sum(1 for call, _ in tags(env)[a:b] if call > 0)


def first_steps(env: StepEnv) -> dict[int, tuple[int, int]]:
    """call -> (step of its first executed action, the chunk index executed there)."""
    out: dict[int, tuple[int, int]] = {}
    for step, (call, index) in enumerate(tags(env)):
        if call > 0 and call not in out:
            out[call] = (step, index)
    return out


def test_without_prefetch_the_robot_stalls_while_the_planner_computes() -> None:
    env, planner = StepEnv(length=60), SlowPlanner()
    rt = EdgeRuntime(
        env, planner, None, EdgeConfig(policy="open-loop", execute_horizon=8), realtime=RealtimeConfig(hz=HZ)
    )
    stats = rt.run_episode(0)
    executed = tags(env)
    assert executed[0] == (0, 0)  # the first step already holds: the planner is computing
    # every chunk starts at its index 0 (the robot held still since it asked) and runs 8 actions
    for call, (_step, index) in first_steps(env).items():
        assert index == 0
        assert [i for c, i in executed if c == call] == list(range(8)) or call == max(first_steps(env))
    ticks_per_plan = DELAY * HZ
    assert stats.hold_steps >= 0.7 * ticks_per_plan * stats.planner_calls  # ~10 stalls per chunk of 8
    assert stats.wall_s >= 60 / HZ * 0.95  # it kept to the wall clock


def test_prefetch_hides_the_latency_and_aligns_chunks_to_executed_steps() -> None:
    env, planner = StepEnv(length=80), SlowPlanner()
    cfg = EdgeConfig(policy="open-loop", execute_horizon=32)
    stats = EdgeRuntime(env, planner, None, cfg, realtime=RealtimeConfig(hz=HZ, prefetch=True)).run_episode(0)
    executed = tags(env)
    firsts = first_steps(env)
    assert len(firsts) >= 3
    for call, (step, index) in firsts.items():
        asked = planner.seen_steps[call - 1]  # the step whose observation the request carried
        assert index == moves_between(env, asked, step)  # skips exactly the actions executed since then
        assert call == 1 or index > 0  # later chunks arrive while the robot is still moving
    assert all(index < 32 for _, index in executed)  # never past the execution horizon
    after_first = executed[firsts[1][0] :]
    assert sum(1 for c, _ in after_first if c == 0) <= 2  # (almost) no stalls once running
    assert stats.hold_steps <= firsts[1][0] + 2


def test_no_prefetch_when_the_latency_outlasts_the_horizon() -> None:
    # 10 ticks per plan against an 8-action horizon: a prefetch would arrive after all 8 ran, too late
    env, planner = StepEnv(length=70), SlowPlanner()
    cfg = EdgeConfig(policy="open-loop", execute_horizon=8)
    EdgeRuntime(env, planner, None, cfg, realtime=RealtimeConfig(hz=HZ, prefetch=True)).run_episode(0)
    executed = {call for call, _ in tags(env) if call > 0}
    asked = len(planner.seen_steps)
    assert asked >= 3
    assert len(executed) >= asked - 1  # every chunk asked for is used (the last may still be in flight)
    assert all(index == 0 for _step, index in first_steps(env).values())  # each asked while the robot held


def test_a_stretch_lets_a_prefetch_beat_a_latency_longer_than_the_horizon() -> None:
    # 10 ticks per plan against an 8-action horizon: at full speed the prefetch would come too late (above);
    # at four steps an action while it computes, the chunk lasts and the robot never stands still once running
    env, planner = StepEnv(length=80), SlowPlanner()
    cfg = EdgeConfig(policy="open-loop", execute_horizon=8)
    realtime = RealtimeConfig(hz=HZ, prefetch=True, stretch=4)
    rt = EdgeRuntime(env, planner, None, cfg, realtime=realtime)
    stats = rt.run_episode(0)
    firsts = first_steps(env)
    asks = [e["step"] for e in rt.events if e["kind"] == "plan_requested"]  # (a request may still be computing)
    assert len(firsts) >= 3 and stats.slow_steps > 0
    assert stats.hold_steps <= firsts[1][0] + 2  # (almost) no stalls after the first chunk
    slow_steps: set[int] = set()
    for call in sorted(firsts)[1:]:
        asked, (step, index) = planner.seen_steps[call - 1], firsts[call]
        slowed = [divmod(round(a[0] * 4000), 100) for a in env.executed[asked:step]]  # each a quarter action
        assert len(slowed) > 4 and all(c == call - 1 for c, _ in slowed)
        assert [i for _, i in slowed] == [slowed[0][1] + k // 4 for k in range(len(slowed))]  # four steps each
        assert index == len(slowed) // 4  # it starts after the actions completed since it was asked
        assert all(i < 8 for _, i in slowed)
        slow_steps.update(range(asked, step))
    if len(asks) > len(firsts):  # the last prefetch was still computing at the end
        tail = env.executed[asks[-1] :]
        assert all(divmod(round(a[0] * 4000), 100)[1] < 8 for a in tail)
        slow_steps.update(range(asks[-1], len(env.executed)))
    assert stats.slow_steps == len(slow_steps)
    full = [t for step, t in enumerate(tags(env)) if step not in slow_steps and t[0] > 0]
    assert all(i < 8 for _, i in full)  # never past the execution horizon


def test_deviation_cancels_the_chunk_and_the_prefetch_and_asks_from_the_current_step() -> None:
    env, planner = StepEnv(length=100), SlowPlanner()
    cfg = EdgeConfig(policy="sv", tau=0.3)
    rt = EdgeRuntime(env, planner, ScriptedVerifier(set()), cfg, realtime=RealtimeConfig(hz=HZ, prefetch=True))
    rt.run_episode(0)
    prefetch_step = planner.seen_steps[1]  # when the prefetch for the second chunk went out
    # same episode again, now with the verifier rejecting the plan 2 steps after that prefetch went out
    env, planner = StepEnv(length=100), SlowPlanner()
    verifier = ScriptedVerifier(deviate_at={prefetch_step + 2})
    rt = EdgeRuntime(env, planner, verifier, cfg, realtime=RealtimeConfig(hz=HZ, prefetch=True))
    stats = rt.run_episode(0)
    assert stats.replans >= 1
    deviated = prefetch_step + 2
    assert planner.seen_steps[1] <= deviated - 1 and deviated in planner.seen_steps
    stale_call = 2  # the prefetch asked before the deviation: its chunk must never be executed
    assert all(c != stale_call for c, _ in tags(env))
    fresh_call = planner.seen_steps.index(deviated) + 1
    step, index = first_steps(env)[fresh_call]
    assert index == 0 and all(c == 0 for c, _ in tags(env)[deviated:step])  # held until it came


def test_realtime_config_is_validated() -> None:
    with pytest.raises(ValueError):
        RealtimeConfig(hz=0)
    with pytest.raises(ValueError):
        RealtimeConfig(lead_steps=0)
    with pytest.raises(ValueError, match="real-time"):
        EdgeRuntime(
            StepEnv(5),
            SlowPlanner(),
            ScriptedVerifier(set()),
            EdgeConfig(policy="verifier-action"),
            realtime=RealtimeConfig(hz=HZ),
        )
    np.testing.assert_equal(RealtimeConfig().hz, 20.0)


def test_keep_moving_goes_on_with_the_chunk_after_a_deviation_and_aligns_the_new_one() -> None:
    env, planner = StepEnv(length=60), SlowPlanner()
    cfg = EdgeConfig(policy="sv", tau=0.3)
    probe = EdgeRuntime(env, planner, ScriptedVerifier(set()), cfg, realtime=RealtimeConfig(hz=HZ))
    probe.run_episode(0)
    start = first_steps(env)[1][0]  # where the first chunk begins to execute
    deviated = start + 5
    env, planner = StepEnv(length=60), SlowPlanner()
    verifier = ScriptedVerifier(deviate_at={deviated, deviated + 1, deviated + 2})
    rt = EdgeRuntime(env, planner, verifier, cfg, realtime=RealtimeConfig(hz=HZ, keep_moving=True))
    stats = rt.run_episode(0)
    executed = tags(env)
    assert planner.seen_steps[:2] == [0, deviated]  # the replan was asked at the deviation
    assert stats.replans == 1  # the steps after it are not checked while the new chunk is computed
    assert deviated + 1 not in verifier.steps and deviated + 2 not in verifier.steps
    step, index = first_steps(env)[2]
    # it went on with chunk 1 without a single still step, and chunk 2 starts where the robot is
    assert all(c == 1 for c, _ in executed[deviated:step]) and step > deviated + 3
    assert index == moves_between(env, deviated, step)
    start = first_steps(env)[1][0]  # this run's (a tick from the probe's, on a busy machine)
    assert [i for c, i in executed[start:step]] == list(range(step - start))  # chunk 1 in order, none skipped


def test_keep_moving_with_a_correcting_gate_executes_corrected_actions_while_the_replan_computes() -> None:
    env, planner = StepEnv(length=60), SlowPlanner()
    cfg = EdgeConfig(policy="sv", tau=0.2, gate_correct=True)
    EdgeRuntime(env, planner, ScriptedGate(set(), correct=True), cfg, realtime=RealtimeConfig(hz=HZ)).run_episode(0)
    start = first_steps(env)[1][0]
    deviated = start + 5
    env, planner = StepEnv(length=60), SlowPlanner()
    gate = ScriptedGate(high_at={deviated}, correct=True)
    rt = EdgeRuntime(env, planner, gate, cfg, realtime=RealtimeConfig(hz=HZ, keep_moving=True))
    stats = rt.run_episode(0)
    executed = tags(env)
    assert planner.seen_steps[:2] == [0, deviated] and stats.replans == 1
    step, index = first_steps(env)[2]
    assert step > deviated + 3 and index == moves_between(env, deviated, step)  # aligned to the moves made
    # while the replan computed: chunk 1, in order, every action corrected (dimension 1 = 0.5), no still step
    start = first_steps(env)[1][0]  # this run's (a tick from the probe's, on a busy machine)
    assert [i for c, i in executed[start:step]] == list(range(step - start))
    assert all(env.executed[t][1] == pytest.approx(0.5) for t in range(deviated, step))
    assert env.executed[start][1] == pytest.approx(0.0) and env.executed[step][1] == pytest.approx(
        0.0
    )  # firsts as planned
    assert all(i < 64 for c, i in executed if c > 0)


def test_a_stretch_creeps_along_the_chunk_while_the_replan_computes() -> None:
    env, planner = StepEnv(length=60), SlowPlanner()
    cfg = EdgeConfig(policy="sv", tau=0.3)
    EdgeRuntime(env, planner, ScriptedVerifier(set()), cfg, realtime=RealtimeConfig(hz=HZ)).run_episode(0)
    deviated = first_steps(env)[1][0] + 5
    env, planner = StepEnv(length=60), SlowPlanner()
    realtime = RealtimeConfig(hz=HZ, keep_moving=True, stretch=3)
    stats = EdgeRuntime(env, planner, ScriptedVerifier({deviated}), cfg, realtime=realtime).run_episode(0)
    step, index = first_steps(env)[2]
    slow = env.executed[deviated:step]
    assert len(slow) > 6 and stats.slow_steps == len(slow) and stats.hold_steps == first_steps(env)[1][0]
    # each part carries a third of chunk 1's motion and its gripper command in full
    parts = [divmod(round(a[0] * 3000), 100) for a in slow]
    assert all(c == 1 for c, _ in parts) and all(a[6] == pytest.approx(1.0) for a in slow)
    before = tags(env)[deviated - 1][1]  # chunk 1's index executed at full speed just before
    assert [i for _, i in parts] == [before + 1 + k // 3 for k in range(len(slow))]  # three steps an action
    assert index == len(slow) // 3  # chunk 2 starts after the actions completed since it was asked
    full = tags(env)[:deviated] + tags(env)[step:]
    assert all(i < 64 for c, i in full + parts if c > 0)  # never an index past the chunk's end


def test_a_stretch_needs_keep_moving() -> None:
    with pytest.raises(ValueError, match="keep_moving"):
        RealtimeConfig(stretch=2)
    with pytest.raises(ValueError):
        RealtimeConfig(keep_moving=True, stretch=0)


class PositionEnv(StepEnv):
    """StepEnv whose proprio starts with the end-effector position the executed actions moved it to."""

    def _obs(self) -> dict[str, Any]:
        obs = super()._obs()
        moved = sum((np.asarray(a[:3], np.float64) * 0.05 for a in self.executed), np.zeros(3))
        obs["proprio"] = np.concatenate([moved, np.zeros(5)]).astype(np.float32)
        return obs


def test_position_alignment_starts_a_late_chunk_where_its_planned_path_is_nearest_the_robot() -> None:
    env, planner = PositionEnv(length=60), SlowPlanner()
    cfg = EdgeConfig(policy="sv", tau=0.3)
    EdgeRuntime(env, planner, ScriptedVerifier(set()), cfg, realtime=RealtimeConfig(hz=HZ)).run_episode(0)
    deviated = first_steps(env)[1][0] + 5
    env, planner = PositionEnv(length=60), SlowPlanner()
    realtime = RealtimeConfig(hz=HZ, keep_moving=True, align="position")
    EdgeRuntime(env, planner, ScriptedVerifier({deviated}), cfg, realtime=realtime).run_episode(0)
    step, index = first_steps(env)[2]
    moves = moves_between(env, deviated, step)
    # recomputed here: the robot's x when asked and now, and chunk 2's planned x before each of its actions
    x_ask = sum(a[0] for a in env.executed[:deviated]) * 0.05
    x_now = sum(a[0] for a in env.executed[:step]) * 0.05
    path = [x_ask + 0.05 * sum(0.001 * (200 + i) for i in range(k)) for k in range(64)]
    want = int(np.argmin([abs(p - x_now) for p in path]))
    assert index == want and 0 < want < moves  # chunk 2 moves faster than chunk 1 did: not the time index
    assert all(i < 64 for c, i in tags(env) if c > 0)


def test_alignment_is_time_or_position() -> None:
    with pytest.raises(ValueError):
        RealtimeConfig(align="nearest")
