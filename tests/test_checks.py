"""The one checker interface: the verifier and the replan gate behind `Checker`, one model call a step."""

from __future__ import annotations

import numpy as np
import pytest
from svvla.client.checks import Checker, GateCheck, Step, VerifierCheck, checker_for
from svvla.client.config import EdgeConfig

from tests.fakes import ScriptedGate, ScriptedVerifier, info

CONTEXT = np.ones(3, np.float32)  # one chunk's F0 (the memo knows a chunk by its F0 object)


def _step(t: int, idx: int = 3) -> Step:
    img = np.zeros((4, 4, 3), np.uint8)
    img[0, 0, 0] = t
    obs = {"images": {"agentview": img}, "proprio": np.zeros(8, np.float32)}
    return Step(t=t, obs=obs, context=CONTEXT, chunk=np.zeros((64, 7), np.float32), idx=idx)


def test_each_model_gets_its_checker_and_what_does_not_fit_is_refused() -> None:
    v = checker_for(ScriptedVerifier(set()), EdgeConfig(policy="sv"), info())
    g = checker_for(ScriptedGate(set(), correct=True), EdgeConfig(policy="sv", gate_correct=True), info())
    assert isinstance(v, VerifierCheck) and isinstance(g, GateCheck)
    assert isinstance(v, Checker) and isinstance(g, Checker)
    assert (v.stands_in, v.corrects, v.score_name) == (True, False, "E_t")
    assert (g.stands_in, g.corrects, g.score_name) == (False, True, "replan_probability")
    assert checker_for(None, EdgeConfig(policy="open-loop"), info()) is None
    assert checker_for(v, EdgeConfig(policy="sv"), info()) is v  # a ready checker is taken as it is
    with pytest.raises(ValueError, match="needs a verifier"):
        checker_for(None, EdgeConfig(policy="sv"), info())
    with pytest.raises(ValueError, match="replan gate as the checker"):
        checker_for(ScriptedVerifier(set()), EdgeConfig(policy="sv", gate_correct=True), info())
    with pytest.raises(ValueError, match="correction head"):
        checker_for(ScriptedGate(set()), EdgeConfig(policy="sv", gate_correct=True), info())
    with pytest.raises(ValueError, match="no reference action"):
        checker_for(ScriptedGate(set()), EdgeConfig(policy="sv", relative_check=True), info())
    with pytest.raises(ValueError, match="no calibration"):
        checker_for(ScriptedGate(set()), EdgeConfig(policy="sv", gate_miss=0.3), info())


def test_a_step_costs_one_model_call_however_many_uses_it_has() -> None:
    verifier = ScriptedVerifier(deviate_at={5})
    check = checker_for(verifier, EdgeConfig(policy="sv", tau=0.2), info())
    assert check is not None
    found = check.assess(_step(5))
    assert found.score > found.threshold == 0.2 and found.action is not None
    assert check.action(_step(5)) is found.action and check.shown(5) is found.action
    assert check.calls == 1 and verifier.steps == [5]  # the assessment, the action and the display: one call
    assert check.assess(_step(6)).score == 0.0 and check.calls == 2 and check.shown(5) is None
    check.start_episode()
    assert (check.calls, check.ms) == (0, 0.0)


def test_the_gates_assessment_is_its_probability_against_its_calibrated_threshold() -> None:
    gate = ScriptedGate(high_at={7}, correct=True)
    check = checker_for(gate, EdgeConfig(policy="sv", tau=0.2, gate_correct=True), info())
    assert check is not None and check.threshold == gate.threshold(0.2, 0.1)
    high, low = check.assess(_step(7)), check.assess(_step(8))
    assert high.score > check.threshold > low.score
    assert high.action is not None and high.action[1] == 0.5  # the scripted correction head's estimate
    assert [s for s, _, _ in gate.seen] == [7, 8] and check.calls == 2
