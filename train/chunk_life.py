"""Chunk life: how many actions of a chunk stay what a fresh plan would do (a planner validation metric).

For every state t0 of every held-out demonstration the planner's chunk is compared, action by
action, with the first action of a fresh plan at the demonstration's state t0 + t; the chunk's life
is the first t >= 1 where they differ by more than tau (the deviation rule's E units, `sv-self`'s
criterion), or the actions left before the demonstration ends when they never do (censored: the life
is at least that); also the mean deviation at t = 1 (the planner's one-step jitter). Demonstration states
are the expert's, not the planner's own, so this ranks recipes rather than predicting an episode's
replans. One planner pass per state.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from svvla.protocol.actions import normalize

PlanChunks = Callable[[Sequence[Any]], np.ndarray]
"""Observations -> chunks (B, K, action_dim) in environment units."""

HORIZONS = (8, 16, 24)


def chunk_life(
    plan: PlanChunks,
    episodes: Sequence[Sequence[Any]],
    low: np.ndarray,
    high: np.ndarray,
    tau: float = 0.2,
    batch: int = 32,
) -> dict[str, float]:
    """Mean chunk life over every start state of `episodes` (lists of observations), and for each of
    `HORIZONS` the share of chunks still alive at that many actions among those with that many left."""
    return life_of_chunks(plan_states(plan, episodes, batch), [len(e) for e in episodes], low, high, tau)


def plan_states(plan: PlanChunks, episodes: Sequence[Sequence[Any]], batch: int = 32) -> np.ndarray:
    """The chunk planned at every state of `episodes`, in order: (S, K, action_dim), `batch` states a pass."""
    flat = [obs for episode in episodes for obs in episode]
    if not flat:
        raise ValueError("chunk life needs at least one state")
    return np.concatenate([plan(flat[i : i + batch]) for i in range(0, len(flat), batch)])


def life_of_chunks(
    chunks: np.ndarray, lengths: Sequence[int], low: np.ndarray, high: np.ndarray, tau: float = 0.2
) -> dict[str, float]:
    """`chunk_life` from chunks already planned (`plan_states`) for episodes of these lengths: one set of
    plans measured at several taus, or averaged over views or planners, costs no passes again."""
    if len(chunks) != sum(lengths) or not len(chunks):
        raise ValueError(f"{len(chunks)} chunks for episodes of {sum(lengths)} states in all")
    norm = normalize(chunks.astype(np.float64), low, high)  # (S, K, A)
    lives, censored, first = [], [], []
    start = 0
    for n in lengths:
        for t0 in range(n - 1):
            span = min(norm.shape[1], n - t0)  # chunk actions that still have a state to compare with
            stale = norm[start + t0, 1:span]  # actions t = 1 .. span-1 of the chunk planned at t0
            fresh = norm[start + t0 + 1 : start + t0 + span, 0]  # fresh first actions at t0 + t
            dev = np.abs(stale - fresh).sum(-1) / (2 * norm.shape[2])
            first.append(dev[0])
            over = np.flatnonzero(dev > tau)
            lives.append(int(over[0]) + 1 if len(over) else span)
            censored.append(len(over) == 0)
        start += n
    life, cens = np.asarray(lives), np.asarray(censored)
    out = {"chunk_life_mean": float(life.mean()), "chunk_life_censored": float(cens.mean()), "tau": tau}
    # how far the next state's fresh plan already is from a chunk's second action: the planner's one-step
    # jitter, which every later comparison carries too
    out["one_step_deviation"] = float(np.mean(first))
    for h in HORIZONS:
        eligible = ~cens | (life >= h)  # a censored window says nothing past its demonstration's end
        out[f"alive_at_{h}"] = float((life[eligible] >= h).mean()) if eligible.any() else float("nan")
    return out
