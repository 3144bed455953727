"""Scripted expert with privileged state: a waypoint state machine emitting OSC_POSE delta actions.

Optional action noise (`perturb`) perturbs the executed action while the expert keeps closing the loop
on the real state, so recorded demonstrations include recoveries from states off the ideal path. An
optional off-centre descent (`grasp_offset`) is a steady push on the executed action while the
gripper goes down to the object, lifted for its last `OFFSET_FREE_Z` metres: the demonstrations then
hold low, open, off-centre grippers and the expert's re-centring from there, the states a learned
policy reaches before it closes on an object's edge and loses it (`research/rollout_outcomes.py`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from svvla.sim.env import POS_SCALE, ROT_SCALE, TabletopEnv
from svvla.sim.rotations import quat_error, quat_yaw, yaw_quat
from svvla.sim.scene import CUBE_HALF

APPROACH_Z = 0.12
CARRY_Z = 0.14
GRASP_Z = CUBE_HALF + 0.008  # finger tips clear the table: pressed on it, friction jams them open
MAX_SPEED = 0.5  # fraction of the full action per step
# how far off the object a gripper below the approach height may be and still re-centre at its
# height (then go on down); further, it backs up to the approach height. Labels for a learner's own
# drifted states (DAgger) follow the same rule: a correction towards the grasp, not away from it
RECENTER_XY = 0.05
OFFSET_FREE_Z = 0.03  # an off-centre descent's push stops this far above the grasp height
MAX_GRASP_OFFSET = 0.018  # below the 2 cm at which a descending expert stops to re-centre


@dataclass
class ExpertConfig:
    noise: float = 0.0  # std of Gaussian action noise added to position/rotation dims
    # off-centre descents: each episode draws a horizontal direction and a size up to this many
    # metres; while descending, the executed action is pushed so the gripper settles that far off
    grasp_offset: float = 0.0
    pos_tol: float = 0.008
    yaw_tol: float = 0.05
    close_steps: int = 6
    open_steps: int = 5


class ScriptedExpert:
    """Pick the instructed object and place it on the instructed target."""

    PHASES = ("approach", "descend", "close", "lift", "carry", "lower", "release", "retreat")

    def __init__(
        self, env: TabletopEnv, config: ExpertConfig | None = None, rng: np.random.Generator | None = None
    ) -> None:
        self.env = env
        self.config = config or ExpertConfig()
        self.rng = rng or np.random.default_rng(0)
        self.reset()

    def reset(self) -> None:
        self.phase = "approach"
        self._timer = 0
        self._yaw: float | None = None
        self._push = np.zeros(2)
        if self.config.grasp_offset > 0:
            angle = self.rng.uniform(0.0, 2 * np.pi)
            size = self.rng.uniform(0.3, 1.0) * self.config.grasp_offset
            # executed = label + push settles where the label (goal - eef) / POS_SCALE equals -push
            self._push = size / POS_SCALE * np.array([np.cos(angle), np.sin(angle)])

    def _goal_yaw(self) -> float:
        """Nearest gripper yaw aligned with a cube face (cubes are 90-degree symmetric)."""
        ep = self.env.episode
        assert ep is not None
        obj_yaw = quat_yaw(self.env.body_quat(ep.object_name))
        cur = quat_yaw(self.env.eef_quat)
        k = np.round((cur - obj_yaw) / (np.pi / 2))
        return float(obj_yaw + k * np.pi / 2)

    def act(self) -> np.ndarray:
        env, cfg = self.env, self.config
        ep = env.episode
        assert ep is not None
        obj = env.body_pos(ep.object_name)
        tgt = env.body_pos(ep.target_name)
        eef = env.eef_pos
        gripper = -1.0
        if self.phase in ("approach", "descend") and env.grasped(ep.object_name):
            # the object is already between the fingers (a learner grasped it while this expert, only
            # labelling, still meant to reach it): carry on from there, never "open and reach again"
            self.phase = "lift"
        if self.phase in ("approach", "descend"):
            self._yaw = self._goal_yaw()
        yaw = self._yaw if self._yaw is not None else quat_yaw(env.eef_quat)
        place_z = tgt[2] + env.suite.support_height(ep.target_name) + GRASP_Z + 0.01

        if self.phase == "approach":
            goal = np.array([obj[0], obj[1], obj[2] + APPROACH_Z])
            # already low and a little off: re-centre here, not up and down again (right over it, as
            # after a failed grasp, it still backs up: the fingers need those steps to open)
            if 0.02 < np.linalg.norm(eef[:2] - obj[:2]) <= RECENTER_XY and eef[2] < min(goal[2], APPROACH_Z):
                goal[2] = eef[2] + 0.005
            if self._reached(goal, eef, xy_only=True) and self._yaw_ok(yaw):
                self.phase = "descend"
        if self.phase == "descend":
            goal = np.array([obj[0], obj[1], GRASP_Z])
            off = np.linalg.norm(eef[:2] - obj[:2])
            if off > RECENTER_XY:  # far off (pushed object, a policy's drift): back up and start over
                self.phase = "approach"
                goal = np.array([obj[0], obj[1], obj[2] + APPROACH_Z])
            elif off > 0.02:  # a little off: re-centre at about this height, then go on down
                goal = np.array([obj[0], obj[1], min(eef[2] + 0.005, obj[2] + APPROACH_Z)])
            elif self._reached(goal, eef):
                self.phase, self._timer = "close", 0
        if self.phase == "close":
            goal, gripper = np.array([obj[0], obj[1], GRASP_Z]), 1.0
            self._timer += 1
            if self._timer >= cfg.close_steps:
                self.phase = "lift"
        if self.phase == "lift":
            goal, gripper = np.array([eef[0], eef[1], CARRY_Z]), 1.0
            if not env.grasped(ep.object_name):
                self.phase = "approach"  # missed or dropped: try again
                gripper = -1.0
            elif eef[2] > CARRY_Z - 0.02:
                self.phase = "carry"
        if self.phase == "carry":
            goal, gripper = np.array([tgt[0], tgt[1], CARRY_Z]), 1.0
            if not env.grasped(ep.object_name):
                self.phase, gripper = "approach", -1.0
            elif self._reached(goal, eef, xy_only=True, tol=0.01):
                self.phase = "lower"
        if self.phase == "lower":
            goal, gripper = np.array([tgt[0], tgt[1], place_z]), 1.0
            if not env.grasped(ep.object_name):
                self.phase, gripper = "approach", -1.0
            elif self._reached(goal, eef, tol=0.012):
                self.phase, self._timer = "release", 0
        if self.phase == "release":
            goal, gripper = np.array([tgt[0], tgt[1], place_z]), -1.0
            self._timer += 1
            if self._timer >= cfg.open_steps:
                self.phase = "retreat"
        if self.phase == "retreat":
            goal, gripper = np.array([eef[0], eef[1], CARRY_Z]), -1.0
            if eef[2] > APPROACH_Z and not env.success():
                self.phase = "approach"  # it fell off or missed the target: start over

        action = np.zeros(7)
        action[:3] = np.clip((goal - eef) / POS_SCALE, -MAX_SPEED, MAX_SPEED)
        action[3:6] = np.clip(quat_error(yaw_quat(yaw), env.eef_quat) / ROT_SCALE, -MAX_SPEED, MAX_SPEED)
        action[6] = gripper
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def perturb(self, action: np.ndarray) -> np.ndarray:
        """The action to execute: the expert's own plus Gaussian noise (none when `noise` is 0) and,
        while descending above `OFFSET_FREE_Z` over the grasp height, the episode's off-centre push.

        Demonstrations label each state with the clean action while executing the perturbed one, so
        learners see states off the ideal path together with the expert's correction from there.
        """
        noise = self.config.noise
        pushing = self.phase == "descend" and self.env.eef_pos[2] > GRASP_Z + OFFSET_FREE_Z and self._push.any()
        if noise <= 0 and not pushing:
            return action
        out = action.astype(np.float64)
        if noise > 0:
            out[:3] += self.rng.normal(0.0, noise, 3)
            out[3:6] += self.rng.normal(0.0, noise * 0.25, 3)  # yaw must still converge
        if pushing:
            out[:2] += self._push
        return np.clip(out, -1.0, 1.0).astype(np.float32)

    def _reached(self, goal: np.ndarray, eef: np.ndarray, xy_only: bool = False, tol: float | None = None) -> bool:
        tol = tol if tol is not None else self.config.pos_tol
        err = (goal - eef)[:2] if xy_only else goal - eef
        return bool(np.linalg.norm(err) < tol)

    def _yaw_ok(self, yaw: float) -> bool:
        return abs(quat_yaw(yaw_quat(yaw - quat_yaw(self.env.eef_quat)))) < self.config.yaw_tol


def run_expert(env: TabletopEnv, seed: int, config: ExpertConfig | None = None) -> tuple[bool, int]:
    """One expert episode; returns (success, steps)."""
    env.reset(seed=seed)
    expert = ScriptedExpert(env, config, np.random.default_rng(seed))
    while True:
        _, _, terminated, truncated, info = env.step(expert.perturb(expert.act()))
        if terminated or truncated:
            return bool(info["success"]), env.steps
