"""Task families: which objects a scene holds, how an episode is sampled, and when it succeeded."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from svvla.sim.scene import CUBE_HALF, PLATE_HALF_HEIGHT, PLATE_RADIUS, ObjectSpec

COLORS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.15, 0.12, 1.0),
    "green": (0.15, 0.7, 0.2, 1.0),
    "blue": (0.15, 0.3, 0.85, 1.0),
    "yellow": (0.95, 0.8, 0.1, 1.0),
    "white": (0.92, 0.92, 0.9, 1.0),
    "black": (0.12, 0.12, 0.13, 1.0),
}


@dataclass(frozen=True)
class Placement:
    """Initial pose of one object: position on the table and yaw."""

    name: str
    xy: tuple[float, float]
    yaw: float


@dataclass(frozen=True)
class Episode:
    """One sampled episode: the instruction, the privileged goal, and where everything starts."""

    task: str
    instruction: str
    object_name: str
    target_name: str
    placements: tuple[Placement, ...]
    gripper_xy: tuple[float, float]


class PickPlace:
    """Put one of four coloured cubes on one of two plates; the instruction names both."""

    name = "pick_place"
    cubes = ("red", "green", "blue", "yellow")
    plates = ("white", "black")
    max_steps = 300
    area = ((-0.2, 0.2), (-0.28, 0.28))  # x range, y range on the table
    finger_reach = 0.065  # open fingers reach this far from the grasp centre

    def clearance(self, a_is_plate: bool, b_is_plate: bool) -> float:
        """Minimum centre distance: plates apart, and room for open fingers around every cube."""
        if a_is_plate and b_is_plate:
            return 2 * PLATE_RADIUS + 0.02
        if a_is_plate or b_is_plate:
            return PLATE_RADIUS + self.finger_reach
        return self.finger_reach + CUBE_HALF * 1.5

    def objects(self) -> list[ObjectSpec]:
        specs = [ObjectSpec(f"{c}_cube", "cube", COLORS[c]) for c in self.cubes]
        specs += [ObjectSpec(f"{p}_plate", "plate", COLORS[p], movable=False) for p in self.plates]
        return specs

    def sample(self, rng: np.random.Generator) -> Episode:
        cube = self.cubes[int(rng.integers(len(self.cubes)))]
        plate = self.plates[int(rng.integers(len(self.plates)))]
        placements: list[Placement] = []
        taken: list[tuple[np.ndarray, bool]] = []
        names = [f"{p}_plate" for p in self.plates] + [f"{c}_cube" for c in self.cubes]
        for name in names:
            is_plate = name.endswith("plate")
            for _ in range(1000):
                xy = np.array([rng.uniform(*self.area[0]), rng.uniform(*self.area[1])])
                if all(np.linalg.norm(xy - p) > self.clearance(is_plate, other) for p, other in taken):
                    break
            else:  # pragma: no cover - the area is sized so this cannot happen
                raise RuntimeError("could not place objects without overlap")
            taken.append((xy, is_plate))
            yaw = 0.0 if is_plate else float(rng.uniform(-np.pi / 4, np.pi / 4))
            placements.append(Placement(name, (float(xy[0]), float(xy[1])), yaw))
        gripper = (float(rng.uniform(-0.05, 0.05)), float(rng.uniform(-0.05, 0.05)))
        return Episode(
            task=self.name,
            instruction=f"put the {cube} cube on the {plate} plate",
            object_name=f"{cube}_cube",
            target_name=f"{plate}_plate",
            placements=tuple(placements),
            gripper_xy=gripper,
        )

    @staticmethod
    def success(obj_pos: np.ndarray, target_pos: np.ndarray, grasped: bool) -> bool:
        """Object resting on the plate (inside its rim, not lifted) and let go."""
        inside = float(np.linalg.norm(obj_pos[:2] - target_pos[:2])) < PLATE_RADIUS - CUBE_HALF * 0.5
        resting = obj_pos[2] < target_pos[2] + PLATE_HALF_HEIGHT + CUBE_HALF + 0.01
        return inside and resting and not grasped


TASKS = {PickPlace.name: PickPlace}


def make_task(name: str) -> PickPlace:
    try:
        return TASKS[name]()
    except KeyError:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(sorted(TASKS))}") from None
