"""Chunk life: the first action of a chunk that a fresh plan would not take, censored at the episode's end."""

from __future__ import annotations

import numpy as np
import pytest
from svvla.train.chunk_life import chunk_life, life_of_chunks, plan_states

K, A = 8, 7
LOW, HIGH = -np.ones(A), np.ones(A)


def plan_from(state_chunks: dict[int, np.ndarray]):
    """A planner whose chunk at state s (the observation is s itself) is given."""

    def plan(observations):
        return np.stack([state_chunks[s] for s in observations])

    return plan


def test_life_is_the_first_disagreement_with_a_fresh_plan() -> None:
    # episode of 12 states; every plan keeps the gripper open (-1) except the chunk planned at state 0,
    # which closes it from index 5 (E = 2/14 > 0.1): the only disagreement with a fresh plan
    chunks = {s: np.zeros((K, A)) for s in range(12)}
    for c in chunks.values():
        c[:, 6] = -1.0
    chunks[0][5:, 6] = 1.0
    stats = chunk_life(plan_from(chunks), [list(range(12))], LOW, HIGH, tau=0.1)
    # windows t0 = 0..10: t0 = 0 lives 5 actions; t0 = 1..4 live a whole chunk (8); t0 = 5..10 are cut by
    # the episode's end at 12 - t0 actions, censored
    lives = [5] + [8] * 4 + [12 - t0 for t0 in range(5, 11)]
    assert stats["chunk_life_mean"] == pytest.approx(np.mean(lives))
    assert stats["chunk_life_censored"] == pytest.approx(10 / 11)  # only t0 = 0 disagreed
    # alive at 8: of the windows that could tell (t0 = 0..4: 0 died at 5, 1..4 reached 8), 4 of 5
    assert stats["alive_at_8"] == pytest.approx(4 / 5)


def test_a_small_difference_is_no_disagreement_and_states_are_required() -> None:
    chunks = {s: np.full((K, A), 0.01 * s) for s in range(10)}  # fresh plans drift 0.01 per state
    stats = chunk_life(plan_from(chunks), [list(range(10))], LOW, HIGH, tau=0.2)
    assert stats["chunk_life_censored"] == 1.0
    assert stats["one_step_deviation"] == pytest.approx(0.01 * A / (2 * A))  # 0.01 in every dimension, E's units
    with pytest.raises(ValueError):
        chunk_life(plan_from(chunks), [], LOW, HIGH)


def test_chunks_planned_once_are_measured_at_any_tau_and_must_match_the_episodes() -> None:
    # one episode of 12 states: the chunk at state 0 closes the gripper from index 5 (E = 2/14), the one at state
    # 6 moves x by 0.6 from index 2 (E = 0.6/14): tau 0.1 sees only the first, tau 0.03 both
    chunks = {s: np.zeros((K, A)) for s in range(12)}
    for c in chunks.values():
        c[:, 6] = -1.0
    chunks[0][5:, 6] = 1.0
    chunks[6][2:, 0] = 0.6
    planned = plan_states(plan_from(chunks), [list(range(12))], batch=5)  # in state order across batches
    assert np.array_equal(planned, np.stack([chunks[s] for s in range(12)]))
    assert life_of_chunks(planned, [12], LOW, HIGH, tau=0.1)["chunk_life_censored"] == pytest.approx(10 / 11)
    assert life_of_chunks(planned, [12], LOW, HIGH, tau=0.03)["chunk_life_censored"] == pytest.approx(9 / 11)
    with pytest.raises(ValueError, match="11 chunks for episodes of 12 states"):
        life_of_chunks(planned[:11], [12], LOW, HIGH)
