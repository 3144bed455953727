"""The edge's checkers behind one interface: what checking the planned a_t gives the step's decision.

Two kinds of model check a chunk. The paper's verifier predicts a reference action a'_t from the image
and F0, and the check's score is the deviation E_t between a'_t and a_t, judged against tau. The replan
gate estimates P(a fresh plan now differs from a_t by more than tau), judged against its calibrated
threshold, and with a correction head also estimates that fresh plan's action. `checker_for` wraps
either in a `Checker`, which the runtime uses without knowing which it holds: an `Assessment` (score,
threshold, the checker's own action for this step) per check, and what that action may be used for
(`stands_in`: replace a rejected action of a young chunk; `corrects`: replace every action past a chunk's
first). Every model call is made once per step however many uses it has, and counted.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from svvla.client.config import EdgeConfig
from svvla.client.deviation import action_gap, deviation, normalize_action
from svvla.client.gate import TorchGate
from svvla.client.verifier import Verifier
from svvla.protocol import ServerInfo


@dataclass(frozen=True)
class Step:
    """What a checker sees of step t: the observation and the chunk held (env units), at index `idx`."""

    t: int
    obs: Mapping[str, Any]
    context: np.ndarray
    chunk: np.ndarray
    idx: int

    @property
    def planned(self) -> np.ndarray:
        return self.chunk[self.idx]


@dataclass(frozen=True)
class Assessment:
    """One check: its score against its threshold (a replan is asked when score > threshold), and the
    checker's own action for the step, normalised (a'_t, or a correcting gate's estimate of a fresh plan's)."""

    score: float
    threshold: float
    action: np.ndarray | None


@runtime_checkable
class Checker(Protocol):
    """What the runtime needs from a checker (`VerifierCheck`, `GateCheck`)."""

    score_name: str  # what a score is: "E_t", or "replan_probability"
    threshold: float  # what a score is compared with
    stands_in: bool  # its action may be executed for a rejected one of a chunk too young to replan
    corrects: bool  # its action is executed for every planned one past a chunk's first, checked or not
    replan_skip: int | None  # the action dimension a replan's own E*_t leaves out (None: none)
    calls: int  # model calls this episode
    ms: float  # their time

    def start_episode(self) -> None: ...

    def start_chunk(self, step: Step) -> None: ...

    def assess(self, step: Step) -> Assessment: ...

    def action(self, step: Step) -> np.ndarray | None: ...

    def shown(self, t: int) -> np.ndarray | None: ...


class _Counted:
    """Per-step memo and call accounting shared by the two checkers."""

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low, self.high = low, high
        self.calls, self.ms = 0, 0.0
        self._memo: tuple[int, int, int, Any] | None = None  # (t, id(context), idx, result)

    def start_episode(self) -> None:
        self.calls, self.ms = 0, 0.0
        self._memo = None

    def _once(self, step: Step, compute: Any) -> Any:
        key = (step.t, id(step.context), step.idx)
        if self._memo is not None and self._memo[:3] == key:
            return self._memo[3]
        t0 = time.perf_counter()
        out = compute()
        self.ms += (time.perf_counter() - t0) * 1000.0
        self.calls += 1
        self._memo = (*key, out)
        return out

    def _last(self, t: int) -> Any:
        return self._memo[3] if self._memo is not None and self._memo[0] == t else None


class VerifierCheck(_Counted):
    """The paper's check: E_t between the verifier's a'_t and the planned a_t, against tau. With
    `gripper_check` E_t compares the gripper alone, with `verifier_gripper` it leaves the gripper out, and
    with `relative_check` it subtracts the verifier's disagreement at the chunk's first action."""

    score_name = "E_t"
    stands_in = True
    corrects = False
    replan_skip = None

    def __init__(self, verifier: Verifier, config: EdgeConfig, low: np.ndarray, high: np.ndarray) -> None:
        super().__init__(low, high)
        self.verifier, self.config = verifier, config
        self.threshold = config.tau
        g = config.gripper_index
        self._skip = g if config.verifier_gripper else None
        self._only = g if config.gripper_check else None
        self._bias: np.ndarray | None = None

    def start_episode(self) -> None:
        super().start_episode()
        self._bias = None

    def action(self, step: Step) -> np.ndarray:
        """a'_t for this step (normalised)."""

        def call() -> np.ndarray:
            v = self.verifier
            plan = normalize_action(step.planned, self.low, self.high) if v.uses_plan else None
            return v.reference_action(step.obs["images"][v.camera], step.context, plan)

        return self._once(step, call)

    def start_chunk(self, step: Step) -> None:
        """With `relative_check`, how far the verifier is from the chunk's first action: nothing is stale yet,
        so that gap is its own disagreement with the planner in this state (one call per chunk)."""
        self._bias = None
        if self.config.relative_check:
            self._bias = action_gap(self.action(step), step.planned, self.low, self.high)

    def assess(self, step: Step) -> Assessment:
        ref = self.action(step)
        score = deviation(ref, step.planned, self.low, self.high, skip=self._skip, only=self._only, offset=self._bias)
        return Assessment(score, self.threshold, ref)

    def shown(self, t: int) -> np.ndarray | None:
        return self._last(t)


class GateCheck(_Counted):
    """The replan gate's check: P(E*_t > tau) against the threshold calibrated at `gate_miss`; with
    `gate_correct`, its correction head's estimate of a fresh plan's a_t is executed between replans."""

    score_name = "replan_probability"
    stands_in = False

    def __init__(self, gate: TorchGate, config: EdgeConfig, low: np.ndarray, high: np.ndarray) -> None:
        super().__init__(low, high)
        if config.policy != "sv" or config.verifier_gripper or config.gripper_check:
            raise ValueError("a replan gate decides replans only: policy 'sv' without -vgrip or -gripcheck")
        if config.relative_check:
            raise ValueError("a replan gate has no reference action for relative_check")
        if config.gate_correct and not gate.corrects:
            raise ValueError("gate_correct needs a replan gate with a correction head (svvla train gate --correct)")
        self.gate, self.tau = gate, config.tau
        self.threshold = gate.threshold(config.tau, config.gate_miss)  # (refused when the gate lacks it)
        self.corrects = config.gate_correct
        # a replan's own E*_t is measured as the gate's heads learned it: over the arm alone for an arm gate
        self.replan_skip = config.gripper_index if gate.cfg.measure == "arm" else None
        self._chunk_norm: tuple[np.ndarray, np.ndarray] | None = None  # (chunk, normalised)

    def start_episode(self) -> None:
        super().start_episode()
        self._chunk_norm = None

    def start_chunk(self, step: Step) -> None:
        return None

    def assess(self, step: Step) -> Assessment:
        def call() -> tuple[float, np.ndarray | None]:
            if self._chunk_norm is None or self._chunk_norm[0] is not step.chunk:
                self._chunk_norm = (step.chunk, normalize_action(step.chunk, self.low, self.high))
            return self.gate.assess(step.obs, step.context, self._chunk_norm[1], step.idx, self.tau)

        p, fresh = self._once(step, call)
        return Assessment(p, self.threshold, fresh)

    def action(self, step: Step) -> np.ndarray | None:
        """The correction head's estimate of a fresh plan's a_t (normalised; None without the head)."""
        return self.assess(step).action

    def shown(self, t: int) -> np.ndarray | None:
        last = self._last(t)
        return None if last is None else last[1]


def checker_for(model: Any, config: EdgeConfig, info: ServerInfo) -> Checker | None:
    """The checker `config` runs with `model` (a `Verifier`, a `TorchGate`, or a ready `Checker`), refused
    in one line where they do not go together; None for an open-loop policy without one."""
    if config.policy in ("sv", "verifier-action") and model is None:
        raise ValueError(f"policy {config.policy!r} needs a verifier")
    if config.verifier_gripper and model is None:
        raise ValueError("verifier_gripper needs a verifier")
    low, high = np.asarray(info.action_low, np.float64), np.asarray(info.action_high, np.float64)
    if isinstance(model, TorchGate):
        return GateCheck(model, config, low, high)
    if isinstance(model, Checker):  # a ready checker (it says itself whether it corrects)
        if config.gate_correct and not model.corrects:
            raise ValueError("gate_correct needs a checker that corrects (a replan gate with a correction head)")
        return model
    if config.gate_correct:
        raise ValueError("gate_correct needs a replan gate as the checker")
    if isinstance(model, Verifier):
        return VerifierCheck(model, config, low, high)
    if model is None:
        return None
    raise TypeError(f"not a checker: {type(model).__name__}")


def check_images(model: Verifier | TorchGate, rendered: Mapping[str, tuple[int, ...]]) -> None:
    """Refuse, in one line, a checker that cannot read the images the environment renders (camera -> shape)."""
    if isinstance(model, TorchGate):
        for cam in model.cfg.cameras:
            shape = rendered.get(cam)
            if shape is None or shape[0] % model.cfg.image_size:
                raise ValueError(
                    f"the replan gate reads {cam} images reduced to {model.cfg.image_size} px, "
                    f"the environment renders {shape}"
                )
        return
    size = getattr(getattr(model, "cfg", None), "image_size", None)
    shape = rendered.get(model.camera)
    if shape is None or (size is not None and shape[0] != size):
        raise ValueError(
            f"the verifier expects {model.camera} images of {size}x{size}, the environment renders {shape}"
        )
