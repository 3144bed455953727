"""Shared test doubles: small subclasses of the real interfaces (environment, plan source, verifier)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from svvla.client.errors import PlannerTimeout
from svvla.client.gate import GateConfig, GateModel, TorchGate
from svvla.client.plan_source import PlanSource, ReceivedPlan
from svvla.client.verifier import Verifier
from svvla.protocol import ServerInfo, ServerTiming

K = 64


def info(chunk: int = K) -> ServerInfo:
    return ServerInfo(
        model="oft",
        server_id="fake",
        chunk_size=chunk,
        action_dim=7,
        proprio_dim=8,
        action_low=[-1.0] * 7,
        action_high=[1.0] * 7,
        image_shapes={"agentview": (4, 4, 3)},
        context_dim=3,
        trained=False,
    )


def code(call: int, index: int) -> float:
    """Tag carried in action[0]: which plan call and which index of its chunk."""
    return 0.001 * (call * 100 + index)


class StepEnv(gym.Env):
    """Writes the step number into the image and records every action it executes."""

    def __init__(self, length: int) -> None:
        self.length = length
        self.executed: list[np.ndarray] = []
        self.action_space = spaces.Box(-1, 1, (7,), np.float32)
        self.t = 0

    def _obs(self) -> dict[str, Any]:
        img = np.zeros((4, 4, 3), np.uint8)
        img[0, 0, 0] = self.t
        return {"images": {"agentview": img}, "proprio": np.zeros(8, np.float32), "instruction": "go"}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self.t = 0
        self.executed = []
        return self._obs(), {"task": "scripted"}

    def step(self, action):
        self.executed.append(np.array(action))
        self.t += 1
        done = self.t >= self.length
        return self._obs(), 0.0, False, done, {"success": False}


class ScriptedPlanner(PlanSource):
    """Chunks whose actions name their call and index; can fail on chosen calls."""

    def __init__(self, fail_calls: tuple[int, ...] = ()) -> None:
        self.calls = 0
        self.attempts = 0
        self.fail_calls = fail_calls
        self.seen_steps: list[int] = []

    def info(self) -> ServerInfo:
        return info()

    def plan(self, obs: Any, *, timeout: float | None = None) -> ReceivedPlan:
        self.attempts += 1
        if self.attempts in self.fail_calls:
            raise PlannerTimeout("scripted timeout")
        self.calls += 1
        self.seen_steps.append(int(obs["images"]["agentview"][0, 0, 0]))
        actions = np.zeros((K, 7), np.float32)
        actions[:, 0] = [code(self.calls, i) for i in range(K)]
        actions[:, 6] = 1.0 if self.calls % 2 else -1.0
        return ReceivedPlan(
            request_id=f"r{self.calls}",
            server_id="fake",
            actions=actions,
            context=np.full(3, self.calls, np.float32),
            server_timing=ServerTiming(queue_ms=0.5, inference_ms=2.0),
            rtt_ms=3.0,
        )


class ScriptedVerifier(Verifier):
    """Agrees with the plan except at chosen steps, where it disagrees by far more than tau."""

    def __init__(self, deviate_at: set[int]) -> None:
        self.deviate_at = deviate_at
        self.steps: list[int] = []
        self.contexts: list[float] = []

    def reference_action(self, image: np.ndarray, context: np.ndarray, planned: np.ndarray | None = None) -> np.ndarray:
        t = int(image[0, 0, 0])
        self.steps.append(t)
        self.contexts.append(float(context[0]))
        ref = np.zeros(7)
        if t in self.deviate_at:
            ref[:6] = 0.9  # E = (6 * 0.9 + |gripper diff|) / 14 > 0.38
        return ref


def tags(env: StepEnv) -> list[tuple[int, int]]:
    return [divmod(round(a[0] * 1000), 100) for a in env.executed]


TINY_GATE = GateConfig(
    image_size=16, patch=4, dim=16, depth=1, heads=2, context_dim=3, hidden=16, cameras=("agentview",)
)


class ScriptedGate(TorchGate):
    """A real TorchGate whose probability is scripted by step (read from the frame), recording its inputs.
    `correct`: it has a correction head, whose estimate is the planned action with dimension 1 set to 0.5."""

    def __init__(self, high_at: set[int], correct: bool = False, measure: str = "action") -> None:
        cfg = TINY_GATE.model_copy(update={"correct": correct, "measure": measure})
        super().__init__(GateModel(cfg), {"0.2": {"0.1": 0.5}})
        self.high_at = high_at
        self.seen: list[tuple[int, int, float]] = []  # (step, chunk index, a_idx's tag)

    def assess(
        self, obs: Any, context: np.ndarray, chunk_norm: np.ndarray, idx: int, tau: float
    ) -> tuple[float, np.ndarray | None]:
        t = int(obs["images"]["agentview"][0, 0, 0])
        self.seen.append((t, idx, float(chunk_norm[idx, 0])))
        fresh = None
        if self.corrects:
            fresh = np.array(chunk_norm[idx], np.float64)
            fresh[1] = 0.5
        return (0.9 if t in self.high_at else 0.1), fresh


class ChunkFunction(PlanSource):
    """A plan source whose chunks a function of the observation writes (`(obs) -> (K, 7)`), counting calls."""

    def __init__(self, write: Any) -> None:
        self.write = write
        self.calls = 0

    def info(self) -> ServerInfo:
        return info().model_copy(update={"image_shapes": {}})

    def plan(self, obs: Any, *, timeout: float | None = None) -> ReceivedPlan:
        self.calls += 1
        return ReceivedPlan(
            request_id=f"f{self.calls}",
            server_id="fake",
            actions=np.asarray(self.write(obs), np.float32),
            context=np.zeros(3, np.float32),
            server_timing=ServerTiming(queue_ms=0.0, inference_ms=0.0),
            rtt_ms=0.0,
        )
