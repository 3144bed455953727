"""Privileged targets for the planner's auxiliary loss: where the instructed object and its target
are, relative to the gripper, at every recorded step.

Why: an action chunk says *that* the arm should move, a position offset says *where the named thing
is*. Regressing both from the same tokens teaches the encoder to localise the object the instruction
names (the hard part of all three suites) with a dense signal, instead of waiting for it to emerge
from hedged action regressions. The offsets are recovered from what collection already records:
the episode's seed (which places the fixed plate) and the MuJoCo state of every step.
"""

from __future__ import annotations

import mujoco
import numpy as np
from svvla.sim.env import TabletopEnv
from svvla.sim.tasks import Episode

OFFSET_SCALE = 0.1  # metres per unit of the auxiliary target (offsets on the table are within +-0.6 m)
OFFSET_DIM = 6  # object - gripper (xyz), target - gripper (xyz)


def replay_reset(env: TabletopEnv, task: str, seed: int, first_state: np.ndarray) -> Episode:
    """Reset `env` to the episode a recording started from: `seed` with its task drawn (a suite-wide
    collection) or with `task` fixed (`svvla data collect --task`; fixing the task changes what the
    seed's draws place where). The one whose initial MuJoCo positions equal the recording's first
    state is it; neither is an error, not a silently wrong replay."""
    nq = env.model.nq
    for options in (None, {"task": task}):
        env.reset(seed=seed, options=options)
        ep = env.episode
        assert ep is not None
        if ep.task == task and np.allclose(env.data.qpos, first_state[:nq], atol=1e-9):
            return ep
    raise ValueError(
        f"seed {seed} of suite {env.suite.name!r} replays neither with its task drawn nor with task {task!r} "
        "fixed to the recording's first state"
    )


def goal_offsets(
    suite: str,
    task: str,
    seed: int,
    states: np.ndarray,
    env: TabletopEnv | None = None,
    perturbation: dict | None = None,
) -> np.ndarray:
    """(N, 6) offsets of the instructed object and target from the gripper, in `OFFSET_SCALE` units,
    for one demonstration recorded with `env.reset(seed=seed)` and MuJoCo states `states`. A dynamic
    scene's `perturbation` (as recorded) that moved a fixed body (a plate) is replayed from its step on:
    the MuJoCo state holds only the bodies that move freely."""
    env = env or TabletopEnv(suite, render_images=False)
    ep = replay_reset(env, task, seed, states[0])
    moved = perturbation if perturbation is not None and "to" in perturbation else None
    nq = env.model.nq
    out = np.empty((len(states), OFFSET_DIM), np.float32)
    for t, state in enumerate(states):
        if moved is not None and t == moved["step"]:  # a free body's place is overwritten by the state next
            env.place(moved["object"], np.asarray(moved["to"], np.float64))
        env.data.qpos[:] = state[:nq]
        mujoco.mj_kinematics(env.model, env.data)
        eef = env.eef_pos
        out[t, :3] = env.body_pos(ep.object_name) - eef
        out[t, 3:] = env.body_pos(ep.target_name) - eef
    return out / OFFSET_SCALE
