"""Planner faults in the middle of a real episode: real MuJoCo, real server processes, real Zenoh.

Whatever happens to the planner (SIGKILL, SIGSTOP, a restart, one of a pool lost), the edge never
executes an action it was not given, nor one past the end of the part of the chunk it may use; it
holds still while it has none, logs the fault, and resumes without being restarted. Every test
prints the measured time from the fault to the next chunk received.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from svvla.client import PlannerClient
from svvla.client.plan_source import ReceivedPlan
from svvla.client.runtime import EdgeConfig, EdgeRuntime
from svvla.sim.env import TabletopEnv

from .conftest import start_server

pytestmark = pytest.mark.process  # server processes killed and restarted

HORIZON = 8
CONTROL_HZ = 20.0
LEASE_CONFIG = Path(__file__).resolve().parents[1] / "deploy" / "zenoh-peer.json5"


class RecordingClient(PlannerClient):
    """The real client, keeping every chunk it hands to the runtime."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.chunks: list[np.ndarray] = []

    def plan(self, obs: Any, **kwargs: Any) -> ReceivedPlan:
        plan = super().plan(obs, **kwargs)
        self.chunks.append(plan.actions.copy())
        return plan


class FaultEnv(gym.Wrapper):
    """The real tabletop at a real control rate; records executed actions and runs `hooks[step]`."""

    def __init__(self, env: gym.Env, hooks: dict[int, Callable[[], None]]) -> None:
        super().__init__(env)
        self.hooks = hooks
        self.executed: list[np.ndarray] = []
        self.fault_s: dict[int, float] = {}
        self._next = 0.0
        self._t0 = 0.0

    def reset(self, **kwargs: Any):
        self.executed = []
        self._t0 = self._next = time.perf_counter()
        return self.env.reset(**kwargs)

    def step(self, action: np.ndarray):
        self.executed.append(np.array(action, np.float32))
        hook = self.hooks.get(len(self.executed))
        if hook is not None:
            self.fault_s[len(self.executed)] = time.perf_counter() - self._t0
            hook()
        self._next = max(self._next + 1.0 / CONTROL_HZ, time.perf_counter())  # late steps are not caught up
        time.sleep(max(0.0, self._next - time.perf_counter()))
        return self.env.step(action)


def check_safety(env: FaultEnv, client: RecordingClient, events: list[dict[str, Any]]) -> None:
    """Each executed action is the next unused one of the newest chunk, within the horizon, or a hold."""
    received = {e["step"]: i for i, e in enumerate(e for e in events if e["kind"] == "chunk_received")}
    holds = {e["step"] for e in events if e["kind"] == "hold"}
    assert len(received) == len(client.chunks)
    chunk: np.ndarray | None = None
    used = 0
    order = iter(client.chunks)
    for step, action in enumerate(env.executed):
        if step in received:
            chunk, used = next(order), 0
        if step in holds:
            assert np.all(action[:6] == 0.0), f"step {step}: a hold moved the arm"
            chunk = None  # the runtime dropped its chunk when the call failed
            continue
        assert chunk is not None, f"step {step}: an action was executed with no chunk held"
        assert used < HORIZON, f"step {step}: action {used} of a chunk executed with horizon {HORIZON}"
        np.testing.assert_array_equal(action, chunk[used], err_msg=f"step {step}")
        used += 1


def recovery_after(env: FaultEnv, events: list[dict[str, Any]], step: int) -> float:
    """Seconds from the fault injected at `step` to the first chunk received after it."""
    after = [e for e in events if e["kind"] == "chunk_received" and e["step"] >= step]
    assert after, "the edge never received a chunk after the fault"
    return after[0]["t_s"] - env.fault_s[step]


@pytest.fixture
def processes() -> Iterator[list[subprocess.Popen[bytes]]]:
    procs: list[subprocess.Popen[bytes]] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGCONT)
            p.kill()
            p.wait()


def run_episode(
    client: RecordingClient, hooks: dict[int, Callable[[], None]], steps: int, plan_timeout: float = 0.5
) -> tuple:
    env = FaultEnv(TabletopEnv(max_steps=steps), hooks)
    runtime = EdgeRuntime(
        env,
        client,
        None,
        EdgeConfig(
            policy="open-loop", execute_horizon=HORIZON, plan_timeout=plan_timeout, max_consecutive_faults=10_000
        ),
    )
    client.chunks.clear()
    stats = runtime.run_episode(seed=3)
    check_safety(env, client, runtime.events)
    assert stats.steps == steps, "the episode ran to its end without an edge restart"
    return env, runtime.events, stats


def test_server_killed_then_restarted_mid_episode(endpoint: str, processes) -> None:
    processes.append(start_server(endpoint, "srv-a"))
    client = RecordingClient(connect=[endpoint], timeout=5.0)
    try:
        client.wait_for_server(timeout=90.0)

        def kill_and_restart() -> None:
            processes[0].kill()
            processes[0].wait()
            processes.append(start_server(endpoint, "srv-a2"))

        env, events, stats = run_episode(client, {20: kill_and_restart}, steps=220)
    finally:
        client.close()
    faults = [e for e in events if e["kind"] == "planner_fault"]
    assert faults and stats.hold_steps > 0
    assert {e["server_id"] for e in events if e["kind"] == "chunk_received" and e["step"] > 20} == {"srv-a2"}
    print(f"\nrecovery after SIGKILL + restart: {recovery_after(env, events, 20):.2f} s, {stats.hold_steps} hold steps")


def test_server_stopped_then_continued_mid_episode(endpoint: str, processes) -> None:
    processes.append(start_server(endpoint, "srv-s"))
    client = RecordingClient(connect=[endpoint], timeout=5.0)
    try:
        client.wait_for_server(timeout=90.0)
        hooks = {
            20: lambda: os.kill(processes[0].pid, signal.SIGSTOP),
            30: lambda: os.kill(processes[0].pid, signal.SIGCONT),
        }
        env, events, _ = run_episode(client, hooks, steps=120)
    finally:
        client.close()
    faults = [e for e in events if e["kind"] == "planner_fault"]
    assert faults and all(f["error"] == "PlannerTimeout" for f in faults)
    assert all(20 <= f["step"] <= 30 for f in faults)
    assert any(e["kind"] == "chunk_received" and e["step"] > 30 for e in events)
    print(f"\nrecovery after SIGCONT: {recovery_after(env, events, 30):.2f} s; {len(faults)} timeouts while stopped")


def test_losing_one_server_of_a_pool_costs_at_most_one_step(endpoint: str, processes) -> None:
    from svvla.client.local_planner import free_tcp_port

    second = f"tcp/127.0.0.1:{free_tcp_port()}"
    processes.append(start_server(endpoint, "pool-a"))
    processes.append(start_server(second, "pool-b"))
    client = RecordingClient(connect=[endpoint, second], timeout=5.0)
    try:
        deadline = time.monotonic() + 90
        while client.servers() != ["pool-a", "pool-b"]:
            assert time.monotonic() < deadline, f"pool never came up: {client.servers()}"
            time.sleep(0.1)
        env, events, stats = run_episode(client, {20: processes[0].kill}, steps=60)
    finally:
        client.close()
    used = [e["server_id"] for e in events if e["kind"] == "chunk_received"]
    assert used[0] == "pool-a" and used[-1] == "pool-b"
    assert stats.hold_steps <= 1
    later = recovery_after(env, events, 20)
    print(f"\nlosing pool-a: next chunk {later:.3f} s later, on schedule; {stats.hold_steps} hold steps")
