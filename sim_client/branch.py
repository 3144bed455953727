"""Whole-chunk expert labels for states a policy visits: what the expert would do from here on.

A DAgger episode's per-step labels say what the expert would do *now* in each state the policy
reached; further along a chunk they belong to the states the policy went on to visit, so they do not
form a chunk the expert would execute. A branch does: the scene is copied, the expert runs on from the
state for `length` actions with nothing perturbing it, and the scene is put back exactly as it was.
Those actions label the whole chunk a planner should have planned in that state.
"""

from __future__ import annotations

import copy

import numpy as np
from svvla.sim.env import TabletopEnv
from svvla.sim.expert import ScriptedExpert


def expert_continuation(env: TabletopEnv, expert: ScriptedExpert, first: np.ndarray, length: int) -> np.ndarray:
    """(length, 7): `first` (the expert's label in the current state) and the clean actions it would
    take next, simulated without rendering or perturbations; once the task is solved the last action
    repeats (as a demonstration's chunk targets do past its end). The environment and `expert` are left
    exactly as they were."""
    if length < 1:
        raise ValueError("a branch needs at least one action")
    clone = copy.copy(expert)
    actions = [np.asarray(first, np.float32)]
    with env.branched():
        while len(actions) < length:
            _, _, solved, _, _ = env.step(actions[-1])
            if solved:
                break
            actions.append(clone.act())
    out = np.stack(actions)
    if len(out) < length:
        out = np.concatenate([out, np.repeat(out[-1:], length - len(out), 0)])
    return out.astype(np.float32)
