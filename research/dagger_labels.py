"""What the expert's labels say where a learner's own rollouts go and its demonstrations do not: the
share of states with the open gripper low (below the approach height) and 2-5 cm off the object to
pick, and how many of their labels move up (back towards the approach height) or down; and of the
states with the object held between the fingers, how many are labelled "open the gripper" (in an
expert's own demonstrations only its release does that).

    python research/dagger_labels.py --data data/spatial data/object data/goal --data data/dagger1/spatial ...

Each `--data` group is one row (e.g. the demonstrations, then each DAgger round). Object positions
are replayed from the recorded MuJoCo states (`svvla.train.privileged`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def held_states(demo, envs: dict) -> np.ndarray:
    """Per recorded step: whether both fingers touch the instructed object (MuJoCo state replayed;
    `envs` keeps one environment per suite across calls)."""
    import mujoco
    from svvla.sim.env import TabletopEnv
    from svvla.train.privileged import replay_reset

    if demo.states is None:
        return np.zeros(len(demo.actions), bool)
    if demo.suite not in envs:
        envs[demo.suite] = TabletopEnv(demo.suite, render_images=False)
    env = envs[demo.suite]
    episode = replay_reset(env, demo.task, demo.seed, demo.states[0])
    out = np.zeros(len(demo.states), bool)
    for t, state in enumerate(demo.states):
        env.data.qpos[:] = state[: env.model.nq]
        mujoco.mj_forward(env.model, env.data)
        out[t] = env.grasped(episode.object_name)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, nargs="+", action="append", required=True, help="one group of datasets")
    parser.add_argument("--low", type=float, default=0.11, help="gripper height (m) counted as low")
    args = parser.parse_args()
    from svvla.train.data import load_demos
    from svvla.train.planner import replayed_offsets
    from svvla.train.privileged import OFFSET_SCALE

    envs: dict = {}
    for group in args.data:
        demos = load_demos(group)
        near = up = down = total = far = held = held_open = 0
        for demo, offsets in zip(demos, replayed_offsets(demos), strict=True):
            xy = np.linalg.norm(offsets[:, :2], axis=1) * OFFSET_SCALE  # object - gripper, metres
            sel = (xy > 0.02) & (xy < 0.05) & (demo.proprio[:, 2] < args.low) & (demo.actions[:, 6] < 0)
            near += int(sel.sum())
            up += int((demo.actions[sel, 2] > 0.1).sum())
            down += int((demo.actions[sel, 2] < -0.1).sum())
            far += int((xy > 0.15).sum())
            total += len(xy)
            grasped = held_states(demo, envs)
            held += int(grasped.sum())
            held_open += int((grasped & (demo.actions[:, 6] < 0)).sum())
        name = " ".join(str(p) for p in group)
        share = f"labels up {up / near:.0%}, down {down / near:.0%}" if near else "no such states"
        print(
            f"{name}: {len(demos)} episodes, {total} states; low, open and 2-5 cm off the object: {near} "
            f"({near / total:.1%}; {share}); object over 15 cm away: {far / total:.0%}; object held: {held}, "
            f"labelled open: {held_open} ({held_open / max(held, 1):.1%})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
