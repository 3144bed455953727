"""`EdgeSession`'s checks, in process: a checker must fit its planner, one precedence rule, images that fit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces
from svvla.client.edge_session import EdgeRefused, check_fits, checker_defaults, edge_config, open_checker
from svvla.client.gate import GATE_BACKOFF, GATE_CORRECT_MIN, OperatingPoint
from svvla.protocol.identity import PlannerIdentity

from tests.fakes import ScriptedGate, ScriptedVerifier, info


def _trained_for(gate: ScriptedGate, folder: Path, planner: PlannerIdentity) -> Path:
    gate.save(folder, extra={"training": {"planner_identity": planner.to_json()}})
    return folder


def test_a_gate_trained_for_another_planner_is_refused_unless_asked(tmp_path: Path) -> None:
    served = info().model_copy(update={"trained": True, "checkpoint": "planner (weights sha256 aaaa0000bbbb1111)"})
    mine = _trained_for(ScriptedGate(set()), tmp_path / "mine", PlannerIdentity("oft", "aaaa0000bbbb1111"))
    other = _trained_for(ScriptedGate(set()), tmp_path / "other", PlannerIdentity("oft", "ffff0000bbbb1111"))
    model, what = open_checker(mine, served)
    assert what.startswith("replan gate") and model.trained_for == PlannerIdentity("oft", "aaaa0000bbbb1111")
    with pytest.raises(EdgeRefused, match=r"trained for planner .*ffff.*the server serves .*aaaa"):
        open_checker(other, served)
    assert open_checker(other, served, allow_any=True)[0] is not None  # warned, not refused
    with pytest.raises(EdgeRefused, match="F0 of size 3"):
        open_checker(mine, served.model_copy(update={"context_dim": 5}))


def test_the_checkers_defaults_come_before_the_users_settings() -> None:
    gate = ScriptedGate(set(), correct=True)
    gate.calibration = {"0.1": {"0.1": 0.4}, "0.2": {"0.1": 0.5}}
    gate.cfg = gate.cfg.model_copy(update={"taus": (0.1, 0.2)})
    gate.with_operating_point(OperatingPoint(tau=0.1, confirm_tau=0.2))
    assert checker_defaults(ScriptedVerifier(set()), "sv") == {}  # the paper's verifier brings nothing
    assert checker_defaults(ScriptedGate(set()), "sv") == {"replan_backoff": GATE_BACKOFF}  # no correction head
    cfg = edge_config(gate, {}, plan_timeout=2.0)
    assert (cfg.tau, cfg.confirm_tau, cfg.gate_correct, cfg.correct_min) == (0.1, 0.2, True, GATE_CORRECT_MIN)
    assert edge_config(gate, {"tau": 0.2}, 2.0).tau == 0.2  # the user's flag wins over the operating point
    assert not edge_config(gate, {}, 2.0, correct=False).gate_correct  # --no-correct: its replans only
    assert edge_config(gate, {"policy": "open-loop", "execute_horizon": 8}, 2.0).replan_backoff == GATE_BACKOFF
    with pytest.raises(EdgeRefused, match="confirm_tau"):
        edge_config(gate, {"replan_backoff": 0}, 2.0)


class _Rendered:
    def __init__(self, **shapes: tuple[int, int, int]) -> None:
        self.observation_space = spaces.Dict(
            {"images": spaces.Dict({k: spaces.Box(0, 255, v, np.uint8) for k, v in shapes.items()})}
        )


def test_images_the_planner_or_the_checker_cannot_read_are_refused_in_one_line() -> None:
    served = info()  # agentview (4, 4, 3)
    check_fits(_Rendered(agentview=(4, 4, 3)), served, ScriptedVerifier(set()))
    with pytest.raises(EdgeRefused, match=r"expects agentview images of \(4, 4, 3\), the environment renders"):
        check_fits(_Rendered(agentview=(8, 8, 3)), served, None)
    with pytest.raises(EdgeRefused, match="the replan gate reads agentview images reduced to 16 px"):
        check_fits(_Rendered(agentview=(4, 4, 3)), served, ScriptedGate(set()))


def test_an_operating_point_saved_with_a_gate_comes_back(tmp_path: Path) -> None:
    from svvla.client.gate import TorchGate

    gate = ScriptedGate(set(), correct=True)
    gate.calibration = {"0.2": {"0.1": 0.5, "0.3": 0.6}}
    gate.with_operating_point(OperatingPoint(tau=0.2, gate_miss=0.3, replan_budget=4)).save(tmp_path / "g")
    stored = json.loads((tmp_path / "g" / "gate.json").read_text())["operating_point"]
    assert stored["gate_miss"] == 0.3 and stored["replan_budget"] == 4
    assert TorchGate.load(tmp_path / "g").operating_point == OperatingPoint(tau=0.2, gate_miss=0.3, replan_budget=4)
