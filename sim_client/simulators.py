"""The simulators `--sim` names, their suites, and the environment for a suite: one place for
`svvla-edge`, `svvla eval` and the evaluation runner (the names import neither MuJoCo nor LIBERO)."""

from __future__ import annotations

from typing import Any

from svvla.sim.tasks import SUITES

SUITE_MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}
"""LIBERO's suites and OpenVLA-OFT's step limits for them (the longest demonstration of each, with a margin)."""
LIBERO_SUITES = tuple(SUITE_MAX_STEPS)

SIMULATORS: dict[str, tuple[str, ...]] = {"mujoco": tuple(sorted(SUITES)), "libero": LIBERO_SUITES}
"""Each simulator's suites: the tabletop's (MuJoCo) and LIBERO's (the `svvla[libero]` extra)."""

DEFAULT_SUITES: dict[str, tuple[str, ...]] = {
    "mujoco": ("spatial", "object", "goal"),
    "libero": ("libero_spatial", "libero_object", "libero_goal"),
}
"""What `svvla eval` runs by default; the first is `svvla-edge`'s default suite."""


def make_environment(
    suite: str,
    task: str | int | None = None,
    *,
    image_size: int = 128,
    max_steps: int | None = None,
    dynamic: bool = False,
) -> Any:
    """The environment of `suite` (LIBERO's when it is one of LIBERO's suites, whose `task` is an index)."""
    if suite in LIBERO_SUITES:
        from svvla.sim.libero import LiberoEnv

        index = None if task is None else int(task)
        return LiberoEnv(suite, index, image_size=image_size, max_steps=max_steps, dynamic=dynamic)
    from svvla.sim.env import TabletopEnv

    name = None if task is None else str(task)
    return TabletopEnv(suite, name, image_size=image_size, max_steps=max_steps, dynamic=dynamic)
