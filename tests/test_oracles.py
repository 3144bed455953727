"""`sv-self`: a fresh plan per check as the verifier's reference (the bound a learned verifier is judged by)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from svvla.client.plan_source import PlanSource, ReceivedPlan
from svvla.client.runtime import EdgeConfig, EdgeRuntime
from svvla.evaluation.methods import resolve
from svvla.evaluation.oracles import PlannerVerifier
from svvla.protocol import ServerInfo, ServerTiming

from tests.fakes import K, info

INFO = info()  # test_runtime's: bounds [-1, 1], so normalised and env units agree


class ClockEnv(gym.Env):
    """The step number rides in proprio[0]; `observation()` is the current one, as TabletopEnv's."""

    def __init__(self, length: int) -> None:
        self.length, self.t = length, 0
        self.executed: list[np.ndarray] = []
        self.action_space = spaces.Box(-1, 1, (7,), np.float32)

    def observation(self) -> dict[str, Any]:
        proprio = np.zeros(8, np.float32)
        proprio[0] = self.t
        return {"images": {"agentview": np.zeros((4, 4, 3), np.uint8)}, "proprio": proprio, "instruction": "go"}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.t, self.executed = 0, []
        return self.observation(), {"task": "clock"}

    def step(self, action):
        self.executed.append(np.array(action))
        self.t += 1
        return self.observation(), 0.0, False, self.t >= self.length, {"success": False}


class SwitchPlanner(PlanSource):
    """A plan made at step s holds, for every later step, the action right for step s: -0.9 on every
    dimension before `switch`, +0.9 from then on. A fresh plan disagrees with a chunk planned before
    the switch exactly from the switch on."""

    def __init__(self, switch: int) -> None:
        self.switch, self.calls = switch, 0

    def info(self) -> ServerInfo:
        return INFO

    def plan(self, obs: Any, *, timeout: float | None = None) -> ReceivedPlan:
        self.calls += 1
        value = 0.9 if obs["proprio"][0] >= self.switch else -0.9
        return ReceivedPlan(
            request_id=f"r{self.calls}",
            server_id="fake",
            actions=np.full((K, 7), value, np.float32),
            context=np.zeros(3, np.float32),
            server_timing=ServerTiming(queue_ms=0.0, inference_ms=1.0),
            rtt_ms=1.0,
        )


@pytest.mark.parametrize("switch", [10, 25])
def test_sv_self_replans_exactly_when_a_fresh_plan_would_change_the_action(switch: int) -> None:
    env, planner = ClockEnv(length=40), SwitchPlanner(switch)
    verifier = PlannerVerifier(env, planner, INFO.action_low, INFO.action_high)
    runtime = EdgeRuntime(env, planner, verifier, EdgeConfig(policy="sv", tau=0.2), INFO)
    stats = runtime.run_episode(seed=0)
    # one replan, at the switch; every step but the first is checked with one planner pass each
    assert (stats.planner_calls, stats.replans, stats.verifier_calls) == (2, 1, 39)
    assert planner.calls == 2 + 39
    executed = np.array([a[0] for a in env.executed])
    assert np.all(executed[:switch] == pytest.approx(-0.9)) and np.all(executed[switch:] == pytest.approx(0.9))


def test_sv_self_has_no_real_time_variant() -> None:
    assert resolve(["sv-self-tau0.1-every4"])[0].verifier == "self"
    with pytest.raises(ValueError, match="no real-time variant"):
        resolve(["sv-self"], realtime=True)


def test_sv_self_runs_through_the_real_server(tmp_path) -> None:
    from svvla.evaluation.runner import EvalConfig, run_eval
    from svvla.evaluation.tables import load_results

    cfg = EvalConfig(out=tmp_path, suites=["goal"], methods=["sv-self"], episodes=1, max_steps=8, video=False)
    run_eval(cfg, progress=lambda _: None)
    (row,) = load_results(tmp_path / "results.jsonl")
    assert row["method"] == "sv-self" and row["steps"] == 8
    assert row["verifier_calls"] + row["planner_calls"] - row["replans"] == 8  # sv's accounting
