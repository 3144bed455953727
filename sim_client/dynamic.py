"""Dynamic scenes: one seeded perturbation per episode, applied while a chunk is being executed.

The paper's motivation is a scene that changes after the planner looked at it. Kinds:
- `displace`: the object to pick slides 3-5 cm, at a step in [2, 10), unless it is already held.
- `slip`: the grasp fails once: the first time the held object is above `SLIP_HEIGHT`, it drops to
  the table 2-4 cm aside, and the fingers close on nothing.
- `target`: the target (plate, or the cube to stack on) moves 3-5 cm the first time the object is
  lifted off the table.
A perturbation that finds no free spot (other objects, the table's edge) is skipped and says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from svvla.sim.tasks import AREA, clearance

if TYPE_CHECKING:
    from svvla.sim.env import TabletopEnv

KINDS = ("displace", "slip", "target")
SLIP_HEIGHT = 0.08
LIFTED = 0.05  # object centre above this: lifted off the table


@dataclass(frozen=True)
class Perturbation:
    """What happens to the scene, and when (`step`: for `displace` the step; else the earliest)."""

    kind: str
    step: int
    distance: float
    angle: float

    @classmethod
    def draw(cls, rng: np.random.Generator, kinds: tuple[str, ...] = KINDS) -> Perturbation:
        kind = str(kinds[int(rng.integers(len(kinds)))])
        step = int(rng.integers(2, 10))
        distance = float(rng.uniform(0.02, 0.04) if kind == "slip" else rng.uniform(0.03, 0.05))
        return cls(kind, step, distance, float(rng.uniform(-np.pi, np.pi)))


class Perturber:
    """The dynamic scenes' `SceneHook`: at each episode's start draws one `Perturbation` (of `kinds`)
    from the environment's seeded generator, and applies it at the first step its trigger holds."""

    def __init__(self, kinds: tuple[str, ...] = KINDS) -> None:
        unknown = set(kinds) - set(KINDS)
        if unknown or not kinds:
            raise ValueError(f"perturbation kinds must be some of {KINDS}, got {kinds}")
        self.kinds = kinds
        self.p: Perturbation | None = None  # this episode's
        self.event: dict[str, Any] | None = None  # what happened (or why it was skipped), once it has

    def start(self, rng: np.random.Generator) -> None:
        """A new episode: draw its perturbation."""
        self.p, self.event = Perturbation.draw(rng, self.kinds), None

    def after_step(self, env: TabletopEnv) -> dict[str, Any] | None:
        """Called after each physics step; returns the event when the perturbation happened now."""
        if self.p is None or self.event is not None or env.steps < self.p.step:
            return None
        ep = env.episode
        assert ep is not None
        obj = env.body_pos(ep.object_name)
        held = env.grasped(ep.object_name)
        if self.p.kind == "displace":
            if held:  # too late: the robot already has it
                self.event = {"kind": "displace", "step": env.steps, "skipped": "object already held"}
                return self.event
            name = ep.object_name
        elif self.p.kind == "slip":
            if not (held and obj[2] > SLIP_HEIGHT):
                return None
            name = ep.object_name
        else:
            if not obj[2] > LIFTED:
                return None
            name = ep.target_name
        moved = _move(env, name, self.p.distance, self.p.angle)
        event: dict[str, Any] = {"kind": self.p.kind, "step": env.steps, "object": name}
        if moved is None:
            event["skipped"] = "no free spot"
        else:
            event["to"] = [round(float(v), 4) for v in moved]
        self.event = event
        return event


def directions(angle: float) -> list[float]:
    """The 16 directions a moved object tries: `angle`, then alternately 22.5 degrees either side of it."""
    return [angle + ((k + 1) // 2) * (np.pi / 8) * (-1) ** k for k in range(16)]


def _move(env: TabletopEnv, name: str, distance: float, angle: float) -> np.ndarray | None:
    """Put `name` on the table `distance` away, first towards `angle`, else the nearest free direction."""
    start = env.body_pos(name)[:2]
    ep = env.episode
    assert ep is not None
    is_plate = env.suite.shape(name) == "plate"
    skip = {name, ep.object_name} if name == ep.target_name else {name}  # (the held object is in the air)
    others = [
        (env.body_pos(o.name)[:2], env.suite.shape(o.name) == "plate")
        for o in env.suite.objects()
        if o.name not in skip
    ]
    for a in directions(angle):
        xy = start + distance * np.array([np.cos(a), np.sin(a)])
        if not (AREA[0][0] <= xy[0] <= AREA[0][1] and AREA[1][0] <= xy[1] <= AREA[1][1]):
            continue
        if all(np.linalg.norm(xy - p) >= clearance(is_plate, other_plate) for p, other_plate in others):
            env.place(name, xy)
            return xy
    return None
