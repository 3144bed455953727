"""Task suites: which objects a scene holds, how an episode of each task is sampled, when it succeeded.

Three suites mirror LIBERO's, plus the original family:
- `spatial`: two identical red cubes and a plate; the instruction tells them apart by where they
  are (left/right as the front camera sees them, nearer/farther from it).
- `object`: four different objects (cube or cylinder, red or blue) and a plate; one is named.
- `goal`: one fixed scene (red and blue cube, a plate; positions jittered by 2 cm), four goals:
  either cube on the plate, or either cube stacked on the other.
- `pick_place`: four coloured cubes and two plates; the instruction names a cube and a plate.
Every task is "pick `object_name`, put it on `target_name`", which is what the scripted expert does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from svvla.sim.scene import CUBE_HALF, PLATE_RADIUS, ObjectSpec, half_height

COLORS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.15, 0.12, 1.0),
    "green": (0.15, 0.7, 0.2, 1.0),
    "blue": (0.15, 0.3, 0.85, 1.0),
    "yellow": (0.95, 0.8, 0.1, 1.0),
    "white": (0.92, 0.92, 0.9, 1.0),
    "black": (0.12, 0.12, 0.13, 1.0),
}
AREA = ((-0.2, 0.2), (-0.28, 0.28))  # x range, y range on the table
FINGER_REACH = 0.065  # open fingers reach this far from the grasp centre


@dataclass(frozen=True)
class Placement:
    """Initial pose of one object: position on the table and yaw."""

    name: str
    xy: tuple[float, float]
    yaw: float


@dataclass(frozen=True)
class Episode:
    """One sampled episode: the instruction, the privileged goal, and where everything starts."""

    suite: str
    task: str
    instruction: str
    object_name: str
    target_name: str
    placements: tuple[Placement, ...]
    gripper_xy: tuple[float, float]


def clearance(a_is_plate: bool, b_is_plate: bool) -> float:
    """Minimum centre distance: plates apart, and room for open fingers around every object."""
    if a_is_plate and b_is_plate:
        return 2 * PLATE_RADIUS + 0.02
    if a_is_plate or b_is_plate:
        return PLATE_RADIUS + FINGER_REACH
    return FINGER_REACH + CUBE_HALF * 1.5


def scatter(rng: np.random.Generator, names: Sequence[str], plates: set[str]) -> list[Placement]:
    """Random non-overlapping placements (plates first: they need the most room)."""
    placements: list[Placement] = []
    taken: list[tuple[np.ndarray, bool]] = []
    for name in sorted(names, key=lambda n: n not in plates):
        is_plate = name in plates
        for _ in range(1000):
            xy = np.array([rng.uniform(*AREA[0]), rng.uniform(*AREA[1])])
            if all(np.linalg.norm(xy - p) > clearance(is_plate, other) for p, other in taken):
                break
        else:  # pragma: no cover - the area is sized so this cannot happen
            raise RuntimeError("could not place objects without overlap")
        taken.append((xy, is_plate))
        yaw = 0.0 if is_plate else float(rng.uniform(-np.pi / 4, np.pi / 4))
        placements.append(Placement(name, (float(xy[0]), float(xy[1])), yaw))
    return placements


class Suite:
    """A scene and its tasks; subclasses define `objects()` and `_sample()`."""

    name = ""
    tasks: tuple[str, ...] = ()
    max_steps = 300

    def objects(self) -> list[ObjectSpec]:
        raise NotImplementedError

    def _sample(self, rng: np.random.Generator, task: str) -> Episode:
        raise NotImplementedError

    def sample(self, rng: np.random.Generator, task: str | None = None) -> Episode:
        """An episode of `task` (or of a task drawn uniformly)."""
        if task is None:
            task = self.tasks[int(rng.integers(len(self.tasks)))]
        elif task not in self.tasks:
            raise ValueError(f"suite {self.name!r} has no task {task!r}; tasks: {', '.join(self.tasks)}")
        return self._sample(rng, task)

    def shape(self, name: str) -> str:
        return next(o.shape for o in self.objects() if o.name == name)

    def support_height(self, target_name: str) -> float:
        """How far above the target body's centre an object placed on it rests its bottom."""
        return half_height(self.shape(target_name))

    def success(self, episode: Episode, obj_pos: np.ndarray, target_pos: np.ndarray, grasped: bool) -> bool:
        """The object resting on the target (inside a plate's rim, or centred on a cube) and let go."""
        shape = self.shape(target_name := episode.target_name)
        bottom = target_pos[2] + self.support_height(target_name)
        centre_z = bottom + half_height(self.shape(episode.object_name))
        offset = float(np.linalg.norm(obj_pos[:2] - target_pos[:2]))
        inside = offset < (PLATE_RADIUS - CUBE_HALF * 0.5 if shape == "plate" else CUBE_HALF)
        resting = abs(obj_pos[2] - centre_z) < 0.01
        return inside and resting and not grasped

    @staticmethod
    def _gripper(rng: np.random.Generator) -> tuple[float, float]:
        return float(rng.uniform(-0.05, 0.05)), float(rng.uniform(-0.05, 0.05))


class PickPlace(Suite):
    """Put one of four coloured cubes on one of two plates; the instruction names both."""

    name = "pick_place"
    cubes = ("red", "green", "blue", "yellow")
    plates = ("white", "black")
    tasks = tuple(f"{c}_cube_on_{p}_plate" for c in ("red", "green", "blue", "yellow") for p in ("white", "black"))

    def objects(self) -> list[ObjectSpec]:
        specs = [ObjectSpec(f"{c}_cube", "cube", COLORS[c]) for c in self.cubes]
        specs += [ObjectSpec(f"{p}_plate", "plate", COLORS[p], movable=False) for p in self.plates]
        return specs

    def sample(self, rng: np.random.Generator, task: str | None = None) -> Episode:
        if task is None:  # the draw recorded demonstrations were made with: cube, then plate
            cube = self.cubes[int(rng.integers(len(self.cubes)))]
            plate = self.plates[int(rng.integers(len(self.plates)))]
            task = f"{cube}_cube_on_{plate}_plate"
        return super().sample(rng, task)

    def _sample(self, rng: np.random.Generator, task: str) -> Episode:
        cube, plate = task.split("_cube_on_")[0], task.split("_cube_on_")[1].removesuffix("_plate")
        names = [f"{p}_plate" for p in self.plates] + [f"{c}_cube" for c in self.cubes]
        placements = scatter(rng, names, {f"{p}_plate" for p in self.plates})
        return Episode(
            suite=self.name,
            task=task,
            instruction=f"put the {cube} cube on the {plate} plate",
            object_name=f"{cube}_cube",
            target_name=f"{plate}_plate",
            placements=tuple(placements),
            gripper_xy=self._gripper(rng),
        )


class Spatial(Suite):
    """Two identical red cubes and a plate: which cube is meant depends on where it is."""

    name = "spatial"
    tasks = ("left", "right", "near", "far")
    INSTRUCTIONS = {  # noqa: RUF012
        "left": "put the cube on the left on the plate",
        "right": "put the cube on the right on the plate",
        "near": "put the cube nearer the camera on the plate",
        "far": "put the cube farther from the camera on the plate",
    }
    MIN_GAP = 0.1  # the two cubes differ by at least this along the axis the instruction uses

    def objects(self) -> list[ObjectSpec]:
        red = COLORS["red"]
        return [
            ObjectSpec("cube_a", "cube", red),
            ObjectSpec("cube_b", "cube", red),
            ObjectSpec("plate", "plate", COLORS["white"], movable=False),
        ]

    def _sample(self, rng: np.random.Generator, task: str) -> Episode:
        axis = 1 if task in ("left", "right") else 0  # image left/right is world y; nearer the camera is +x
        for _ in range(1000):
            placements = scatter(rng, ["plate", "cube_a", "cube_b"], {"plate"})
            pos = {p.name: np.array(p.xy) for p in placements}
            if abs(pos["cube_a"][axis] - pos["cube_b"][axis]) >= self.MIN_GAP:
                break
        low, high = sorted(("cube_a", "cube_b"), key=lambda n: pos[n][axis])
        chosen = {"left": low, "right": high, "far": low, "near": high}[task]
        return Episode(
            suite=self.name,
            task=task,
            instruction=self.INSTRUCTIONS[task],
            object_name=chosen,
            target_name="plate",
            placements=tuple(placements),
            gripper_xy=self._gripper(rng),
        )


class Objects(Suite):
    """Four different objects and a plate; the instruction names one by colour and shape."""

    name = "object"
    items = (("red", "cube"), ("blue", "cube"), ("red", "cylinder"), ("blue", "cylinder"))
    tasks = tuple(f"{c}_{s}" for c, s in items)

    def objects(self) -> list[ObjectSpec]:
        specs = [ObjectSpec(f"{c}_{s}", s, COLORS[c]) for c, s in self.items]  # type: ignore[arg-type]
        return [*specs, ObjectSpec("plate", "plate", COLORS["white"], movable=False)]

    def _sample(self, rng: np.random.Generator, task: str) -> Episode:
        placements = scatter(rng, [*self.tasks, "plate"], {"plate"})
        colour, shape = task.split("_")
        return Episode(
            suite=self.name,
            task=task,
            instruction=f"pick up the {colour} {shape} and place it on the plate",
            object_name=task,
            target_name="plate",
            placements=tuple(placements),
            gripper_xy=self._gripper(rng),
        )


class Goals(Suite):
    """One scene, four goals: a cube on the plate, or one cube stacked on the other."""

    name = "goal"
    tasks = ("red_on_plate", "blue_on_plate", "red_on_blue", "blue_on_red")
    INSTRUCTIONS = {  # noqa: RUF012
        "red_on_plate": "put the red cube on the plate",
        "blue_on_plate": "put the blue cube on the plate",
        "red_on_blue": "stack the red cube on the blue cube",
        "blue_on_red": "stack the blue cube on the red cube",
    }
    LAYOUT = {"red_cube": (-0.08, -0.14), "blue_cube": (-0.08, 0.14), "plate": (0.1, 0.0)}  # noqa: RUF012
    JITTER = 0.02

    def objects(self) -> list[ObjectSpec]:
        return [
            ObjectSpec("red_cube", "cube", COLORS["red"]),
            ObjectSpec("blue_cube", "cube", COLORS["blue"]),
            ObjectSpec("plate", "plate", COLORS["white"], movable=False),
        ]

    def _sample(self, rng: np.random.Generator, task: str) -> Episode:
        placements = []
        for name, (x, y) in self.LAYOUT.items():
            dx, dy = rng.uniform(-self.JITTER, self.JITTER, 2)
            yaw = 0.0 if name == "plate" else float(rng.uniform(-np.pi / 4, np.pi / 4))
            placements.append(Placement(name, (float(x + dx), float(y + dy)), yaw))
        obj, target = task.split("_on_")
        return Episode(
            suite=self.name,
            task=task,
            instruction=self.INSTRUCTIONS[task],
            object_name=f"{obj}_cube",
            target_name="plate" if target == "plate" else f"{target}_cube",
            placements=tuple(placements),
            gripper_xy=self._gripper(rng),
        )


SUITES: dict[str, type[Suite]] = {s.name: s for s in (Spatial, Objects, Goals, PickPlace)}


def make_suite(name: str) -> Suite:
    try:
        return SUITES[name]()
    except KeyError:
        raise ValueError(f"unknown suite {name!r}; known: {', '.join(sorted(SUITES))}") from None
