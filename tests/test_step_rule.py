"""The edge's per-step decision (`StepRule`): pure, so every branch is checked without a loop."""

from __future__ import annotations

import pytest
from svvla.client.config import EdgeConfig
from svvla.client.step_rule import ChunkState, StepRule


def test_nothing_to_do_without_a_chunk_or_past_the_horizon() -> None:
    rule = StepRule(EdgeConfig(policy="sv", execute_horizon=8))
    assert rule.use(ChunkState(held=False)) == "none" and not rule.exhausted(ChunkState(held=False))
    assert rule.use(ChunkState(held=True, idx=8)) == "none" and rule.exhausted(ChunkState(held=True, idx=8))
    assert rule.use(ChunkState(held=True, idx=7)) == "check" and not rule.exhausted(ChunkState(held=True, idx=7))
    # a late chunk (real time) is checked against the horizon by index, not by age
    assert rule.exhausted(ChunkState(held=True, idx=8, first=6))


@pytest.mark.parametrize(
    ("config", "state", "use"),
    [
        (EdgeConfig(policy="sv"), ChunkState(True, idx=0), "execute"),  # a chunk's first action: planned for now
        (EdgeConfig(policy="sv"), ChunkState(True, idx=5, first=5), "execute"),  # a late chunk's first
        (EdgeConfig(policy="sv"), ChunkState(True, idx=1), "check"),
        (EdgeConfig(policy="sv", verify_every=4), ChunkState(True, idx=3), "execute"),
        (EdgeConfig(policy="sv", verify_every=4), ChunkState(True, idx=4), "check"),
        (EdgeConfig(policy="open-loop"), ChunkState(True, idx=3), "execute"),
        (EdgeConfig(policy="verifier-action"), ChunkState(True, idx=3), "reference"),
        (EdgeConfig(policy="verifier-action"), ChunkState(True, idx=0), "execute"),
        (EdgeConfig(policy="sv", replan_backoff=8), ChunkState(True, idx=3, gap=4), "execute"),  # younger than gap
        (EdgeConfig(policy="sv", replan_backoff=8), ChunkState(True, idx=4, gap=4), "check"),
        (EdgeConfig(policy="sv", min_replan_gap=3), ChunkState(True, idx=2), "check"),  # checked: may correct
    ],
)
def test_what_a_step_does_with_its_chunk(config: EdgeConfig, state: ChunkState, use: str) -> None:
    assert StepRule(config).use(state) == use


def test_a_checker_without_reference_actions_leaves_young_chunks_unchecked() -> None:
    rule = StepRule(EdgeConfig(policy="sv", min_replan_gap=3), stands_in=False)
    assert rule.use(ChunkState(True, idx=2)) == "execute" and rule.use(ChunkState(True, idx=3)) == "check"


def test_verdicts() -> None:
    verifier = StepRule(EdgeConfig(policy="sv", min_replan_gap=3))
    gate = StepRule(EdgeConfig(policy="sv", min_replan_gap=3), stands_in=False)
    young, old = ChunkState(True, idx=2), ChunkState(True, idx=3)
    assert verifier.judge(0.2, 0.2, young) == "accept"  # at the threshold: accepted (E_t <= tau)
    assert verifier.judge(0.3, 0.2, young) == "correct" and verifier.judge(0.3, 0.2, old) == "replan"
    assert gate.judge(0.3, 0.2, young) == "replan"  # no a'_t to correct with


def test_the_backoff_doubles_after_quick_replans_and_resets_after_a_long_chunk() -> None:
    rule = StepRule(EdgeConfig(policy="sv", replan_backoff=8))
    assert rule.gap_after_replan(ChunkState(True, idx=1, gap=1)) == 2
    assert rule.gap_after_replan(ChunkState(True, idx=4, gap=4)) == 8
    assert rule.gap_after_replan(ChunkState(True, idx=8, gap=8)) == 8  # capped
    assert rule.gap_after_replan(ChunkState(True, idx=9, gap=8)) == 1  # it outlived the gap
    assert StepRule(EdgeConfig(policy="sv")).gap_after_replan(ChunkState(True, idx=1)) == 1  # off


def test_a_gates_min_replan_gap_is_where_the_backoff_starts_doubling() -> None:
    """A gate checks nothing younger than `min_replan_gap`: a replan at that age is as quick as checks
    allow, so the gap doubles from there (without it, a stuck gate replans every 4 actions for good)."""
    gate = StepRule(EdgeConfig(policy="sv", replan_backoff=16, min_replan_gap=4), stands_in=False)
    assert gate.use(ChunkState(True, idx=3, gap=1)) == "execute" and gate.use(ChunkState(True, idx=4, gap=1)) == "check"
    assert gate.gap_after_replan(ChunkState(True, idx=4, gap=1)) == 8
    assert gate.use(ChunkState(True, idx=7, gap=8)) == "execute" and gate.use(ChunkState(True, idx=8, gap=8)) == "check"
    assert gate.gap_after_replan(ChunkState(True, idx=8, gap=8)) == 16
    assert gate.gap_after_replan(ChunkState(True, idx=5, gap=1)) == 1  # it outlived the checks' start: reset
    # the paper's verifier checks young chunks (a rejected step executes a'_t), so its backoff is unchanged
    verifier = StepRule(EdgeConfig(policy="sv", replan_backoff=16, min_replan_gap=4))
    assert verifier.use(ChunkState(True, idx=2, gap=1)) == "check"
    assert verifier.gap_after_replan(ChunkState(True, idx=4, gap=1)) == 1


def test_the_replan_budget_earns_one_replan_per_refill_up_to_its_burst() -> None:
    rule = StepRule(EdgeConfig(policy="sv", replan_budget=2, budget_refill=10))
    assert rule.budget_credit(0, 5) == 5 and rule.budget_credit(15, 10) == 20  # capped at 2 replans' worth
    assert rule.budget_full == 20  # an episode starts with 2 replans' credit
    assert not rule.budget_allows(9) and rule.budget_allows(10)
    assert rule.budget_spend(5, 4) == (False, 9)  # earned 4, still short of a replan: deferred, nothing spent
    assert rule.budget_spend(5, 5) == (True, 0)  # enough: one replan's worth spent
    assert rule.budget_spend(20, 100) == (True, 10)  # the credit never grows past the burst
    assert StepRule(EdgeConfig(policy="sv")).budget_allows(0)  # no budget: always
    with pytest.raises(ValueError, match="budget_refill"):
        EdgeConfig(policy="sv", replan_budget=2, budget_refill=0)
    with pytest.raises(ValueError, match="needs policy 'sv'"):
        EdgeConfig(policy="open-loop", replan_budget=2)


def test_a_replans_verdict_moves_the_gap_only_where_it_is_asked_to() -> None:
    plain = StepRule(EdgeConfig(policy="sv", replan_backoff=8))
    confirm = StepRule(EdgeConfig(policy="sv", replan_backoff=8, confirm_tau=0.1))
    assert plain.gap_after_plan(1, 1, 0.0) == 1  # off: the age rule's gap stands
    assert confirm.gap_after_plan(1, 1, 0.1) == 2  # a false alarm (at the threshold) doubles from the youngest age
    assert confirm.gap_after_plan(4, 2, 0.05) == 4  # never below what the age rule already gave
    assert confirm.gap_after_plan(8, 8, 0.0) == 8  # capped at the backoff
    assert confirm.gap_after_plan(4, 2, 0.3) == 4  # a confirmed replan: the age rule's gap stands
