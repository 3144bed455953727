"""Gymnasium environment for the MuJoCo tabletop, in LIBERO's OSC_POSE action convention.

Action (7,) in [-1, 1]: end-effector position delta x 0.05 m, axis-angle delta x 0.5 rad (world
frame), gripper -1 open / +1 close; 20 Hz control. Observation: agentview and wrist RGB (uint8),
8-D proprio (eef position, eef axis-angle, two finger joint positions), and the instruction.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Protocol

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from svvla.sim.renderers import keep
from svvla.sim.rotations import axis_angle_to_quat, quat_mul, quat_to_axis_angle, yaw_quat
from svvla.sim.scene import FINGER_TRAVEL, PLATE_HALF_HEIGHT, build_mjcf, half_height
from svvla.sim.tasks import Episode, make_suite

POS_SCALE = 0.05
ROT_SCALE = 0.5
CONTROL_HZ = 20
CAMERAS = ("agentview", "wrist")
WORKSPACE = np.array([[-0.32, 0.32], [-0.4, 0.4], [0.005, 0.45]])
MAX_LEAD = 0.08  # how far the pose target may run ahead of the real gripper (no wind-up against contacts)
START_Z = 0.25


class SceneHook(Protocol):
    """Changes the scene while an episode runs (dynamic scenes): told when an episode starts, with the
    environment's seeded generator, and called after every control step."""

    def start(self, rng: np.random.Generator) -> None: ...

    def after_step(self, env: TabletopEnv) -> dict[str, Any] | None:
        """The event to report in `info["perturbation"]` when the scene changed at this step, else None."""
        ...


def observation_space(image_size: int, cameras: tuple[str, ...] | list[str]) -> spaces.Dict:
    """What every environment here observes (the runtime's and the planner's contract): square RGB
    images per camera, an 8-D proprio, the instruction."""
    img = spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
    return spaces.Dict(
        {
            "images": spaces.Dict({name: img for name in cameras}),
            "proprio": spaces.Box(-np.inf, np.inf, (8,), np.float32),
            "instruction": spaces.Text(max_length=256, charset=" abcdefghijklmnopqrstuvwxyz0123456789,.'-"),
        }
    )


ACTION_SPACE = spaces.Box(-1.0, 1.0, (7,), np.float32)
"""End-effector position and axis-angle deltas, and the gripper (-1 open, +1 closed)."""


class TabletopEnv(gym.Env[dict[str, Any], np.ndarray]):
    """A seeded tabletop suite (`svvla.sim.tasks`) with a mocap-driven parallel gripper and two cameras.

    `task` fixes one task of the suite; otherwise each reset draws one (or `options={"task": ...}`)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}  # noqa: RUF012

    def __init__(
        self,
        suite: str = "pick_place",
        task: str | None = None,
        image_size: int = 128,
        render_images: bool = True,
        max_steps: int | None = None,
        dynamic: bool = False,
        perturber: SceneHook | None = None,
    ) -> None:
        """`dynamic`: one seeded perturbation per episode (`svvla.sim.dynamic.Perturber`); `perturber`:
        any other hook that changes the scene while an episode runs."""
        self.suite = make_suite(suite)
        if perturber is None and dynamic:
            from svvla.sim.dynamic import Perturber

            perturber = Perturber()
        self.perturber = perturber
        self.dynamic = perturber is not None
        if task is not None and task not in self.suite.tasks:
            raise ValueError(f"suite {suite!r} has no task {task!r}; tasks: {', '.join(self.suite.tasks)}")
        self.task = task  # None: each reset draws one of the suite's tasks
        self.image_size = image_size
        self.render_images = render_images
        self.max_steps = max_steps or self.suite.max_steps
        self._shapes = {o.name: o.shape for o in self.suite.objects()}
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.suite.objects(), image_size))
        self.data = mujoco.MjData(self.model)
        self.n_substeps = round(1.0 / (CONTROL_HZ * self.model.opt.timestep))
        self._renderer: mujoco.Renderer | None = None
        self._mocap = self.model.body("gripper_target").mocapid[0]
        self._tcp = self.model.site("tcp").id
        self._gripper_body = self.model.body("gripper").id
        self._fingers = (self.model.joint("finger_left").qposadr[0], self.model.joint("finger_right").qposadr[0])
        self._finger_geoms = (self.model.geom("finger_left").id, self.model.geom("finger_right").id)
        self.episode: Episode | None = None
        self.steps = 0
        self._gripper_cmd = -1.0
        self.observation_space = observation_space(image_size, CAMERAS)
        self.action_space = ACTION_SPACE

    # ---- gymnasium API -------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        task = (options or {}).get("task", self.task)
        self.episode = self.suite.sample(self.np_random, task)
        if self.perturber is not None:  # drawn after the task, from the same seeded generator
            self.perturber.start(self.np_random)
        mujoco.mj_resetData(self.model, self.data)
        for p in self.episode.placements:
            body = self.model.body(p.name)
            if body.jntnum[0] == 0:  # static fixture: move the body itself
                self.model.body_pos[body.id] = (p.xy[0], p.xy[1], PLATE_HALF_HEIGHT)
            else:
                adr = self.model.joint(f"{p.name}_joint").qposadr[0]
                self.data.qpos[adr : adr + 3] = (p.xy[0], p.xy[1], half_height(self._shapes[p.name]) + 0.001)
                self.data.qpos[adr + 3 : adr + 7] = yaw_quat(p.yaw)
        start = np.array([*self.episode.gripper_xy, START_Z])
        gadr = self.model.joint("gripper_joint").qposadr[0]
        self.data.qpos[gadr : gadr + 3] = start
        self.data.qpos[gadr + 3 : gadr + 7] = (1, 0, 0, 0)
        self.data.mocap_pos[self._mocap] = start
        self.data.mocap_quat[self._mocap] = (1, 0, 0, 0)
        self._gripper_cmd = -1.0
        self.data.ctrl[0] = FINGER_TRAVEL
        self.data.qpos[self._fingers[0]] = self.data.qpos[self._fingers[1]] = FINGER_TRAVEL
        mujoco.mj_forward(self.model, self.data)
        for _ in range(4 * self.n_substeps):  # let objects settle on the table
            mujoco.mj_step(self.model, self.data)
        self.steps = 0
        return self._observation(), self._info(False)

    def step(self, action: np.ndarray):
        if self.episode is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 7 finite numbers, got shape {a.shape}")
        a = np.clip(a, -1.0, 1.0)
        self._apply(a)
        for _ in range(self.n_substeps):
            mujoco.mj_step(self.model, self.data)
        self.steps += 1
        event = self.perturber.after_step(self) if self.perturber is not None else None
        success = self.success()
        truncated = not success and self.steps >= self.max_steps
        info = self._info(success)
        if event is not None:
            info["perturbation"] = event
        return self._observation(), float(success), success, truncated, info

    @contextmanager
    def branched(self) -> Iterator[None]:
        """Steps taken inside run on from the current state without rendering, perturbations or the step
        limit, and leave no trace: on exit the simulation, the moved fixtures (they live in the model), the
        step count and the gripper command are exactly what they were (`svvla.sim.branch`)."""
        saved = copy.copy(self.data)
        fixtures = self.model.body_pos.copy()
        kept = (self.steps, self._gripper_cmd, self.render_images, self.perturber, self.max_steps)
        self.render_images, self.perturber, self.max_steps = False, None, 1 << 30
        try:
            yield
        finally:
            mujoco.mj_copyData(self.data, self.model, saved)
            self.model.body_pos[:] = fixtures
            self.steps, self._gripper_cmd, self.render_images, self.perturber, self.max_steps = kept

    def close(self) -> None:
        """Let the renderer go; it is freed at exit, not now (`svvla.sim.renderers`)."""
        self._renderer = None

    def render(self) -> np.ndarray:
        return self._render("agentview")

    # ---- control -------------------------------------------------------------------------------

    def _apply(self, a: np.ndarray) -> None:
        eef = self.eef_pos
        target = self.data.mocap_pos[self._mocap] + a[:3] * POS_SCALE
        target = np.clip(target, eef - MAX_LEAD, eef + MAX_LEAD)
        self.data.mocap_pos[self._mocap] = np.clip(target, WORKSPACE[:, 0], WORKSPACE[:, 1])
        dq = axis_angle_to_quat(a[3:6] * ROT_SCALE)
        quat = quat_mul(dq, self.data.mocap_quat[self._mocap])
        self.data.mocap_quat[self._mocap] = quat / np.linalg.norm(quat)
        self._gripper_cmd = float(a[6])
        self.data.ctrl[0] = FINGER_TRAVEL * (1.0 - a[6]) / 2.0

    def place(self, name: str, xy: np.ndarray) -> None:
        """Put object `name` at rest on the table at `xy`, keeping its yaw (dynamic scenes)."""
        body = self.model.body(name)
        if body.jntnum[0] == 0:  # static fixture
            self.model.body_pos[body.id][:2] = xy
        else:
            joint = self.model.joint(f"{name}_joint")
            adr, vadr = joint.qposadr[0], joint.dofadr[0]
            self.data.qpos[adr : adr + 3] = (xy[0], xy[1], half_height(self._shapes[name]) + 0.001)
            self.data.qvel[vadr : vadr + 6] = 0.0
        mujoco.mj_forward(self.model, self.data)

    # ---- state (privileged, for the expert and success checks) ---------------------------------

    @property
    def eef_pos(self) -> np.ndarray:
        return self.data.site_xpos[self._tcp].copy()

    @property
    def eef_quat(self) -> np.ndarray:
        return self.data.xquat[self._gripper_body].copy()

    @property
    def gripper_command(self) -> float:
        """The last gripper action (-1 open, +1 close); what a hold keeps."""
        return self._gripper_cmd

    def body_pos(self, name: str) -> np.ndarray:
        return self.data.xpos[self.model.body(name).id].copy()

    def body_quat(self, name: str) -> np.ndarray:
        return self.data.xquat[self.model.body(name).id].copy()

    def finger_opening(self) -> float:
        return float(self.data.qpos[self._fingers[0]] + self.data.qpos[self._fingers[1]])

    def grasped(self, name: str) -> bool:
        """True when both fingers touch the object."""
        geom = self.model.body(name).geomadr[0]
        touching = set()
        for c in self.data.contact[: self.data.ncon]:
            pair = {c.geom1, c.geom2}
            if geom in pair:
                touching |= pair & set(self._finger_geoms)
        return len(touching) == 2

    def success(self) -> bool:
        ep = self.episode
        assert ep is not None
        return self.suite.success(
            ep, self.body_pos(ep.object_name), self.body_pos(ep.target_name), self.grasped(ep.object_name)
        )

    # ---- observation ---------------------------------------------------------------------------

    def proprio(self) -> np.ndarray:
        q0, q1 = self.data.qpos[self._fingers[0]], self.data.qpos[self._fingers[1]]
        return np.concatenate([self.eef_pos, quat_to_axis_angle(self.eef_quat), [q0, -q1]]).astype(np.float32)

    def _render(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            self._renderer = keep(mujoco.Renderer(self.model, self.image_size, self.image_size))
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def observation(self) -> dict[str, Any]:
        """The current observation (rendered again), as `reset` and `step` return it."""
        return self._observation()

    def _observation(self) -> dict[str, Any]:
        assert self.episode is not None
        if self.render_images:
            images = {name: self._render(name) for name in CAMERAS}
        else:
            blank = np.zeros((self.image_size, self.image_size, 3), np.uint8)
            images = {name: blank for name in CAMERAS}
        return {"images": images, "proprio": self.proprio(), "instruction": self.episode.instruction}

    def _info(self, success: bool) -> dict[str, Any]:
        assert self.episode is not None
        return {
            "success": success,
            "step": self.steps,
            "suite": self.episode.suite,
            "task": self.episode.task,
            "instruction": self.episode.instruction,
        }
