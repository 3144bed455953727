"""MuJoCo tabletop: action convention, cameras, proprio, seeded determinism, the expert."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from svvla.sim.env import POS_SCALE, ROT_SCALE, TabletopEnv
from svvla.sim.expert import ExpertConfig, ScriptedExpert, run_expert
from svvla.sim.rotations import quat_error


@pytest.fixture(scope="module")
def env() -> Iterator[TabletopEnv]:
    e = TabletopEnv()
    yield e
    e.close()


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_position_delta_moves_the_end_effector_by_its_scale(env: TabletopEnv, axis: int, sign: float) -> None:
    env.reset(seed=3)
    env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))  # settle
    before = env.eef_pos
    action = np.zeros(7)
    action[axis], action[6] = 0.6 * sign, -1.0
    env.step(action)
    hold = np.array([0, 0, 0, 0, 0, 0, -1.0])
    env.step(hold)
    moved = env.eef_pos - before
    expected = np.zeros(3)
    expected[axis] = 0.6 * sign * POS_SCALE
    np.testing.assert_allclose(moved, expected, atol=0.003)


def test_rotation_delta_turns_the_gripper_by_its_scale(env: TabletopEnv) -> None:
    env.reset(seed=4)
    q0 = env.eef_quat
    env.step(np.array([0, 0, 0, 0, 0, 0.8, -1.0]))
    env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    turned = quat_error(env.eef_quat, q0)
    np.testing.assert_allclose(turned, [0, 0, 0.8 * ROT_SCALE], atol=0.02)


def test_gripper_closes_on_plus_one_and_opens_on_minus_one(env: TabletopEnv) -> None:
    env.reset(seed=5)
    open_width = env.finger_opening()
    for _ in range(5):
        env.step(np.array([0, 0, 0, 0, 0, 0, 1.0]))
    closed = env.finger_opening()
    for _ in range(5):
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert closed < 0.01 < open_width - 0.05
    assert env.finger_opening() > open_width - 0.005


def test_observation_matches_its_space(env: TabletopEnv) -> None:
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for cam in ("agentview", "wrist"):
        img = obs["images"][cam]
        assert img.shape == (128, 128, 3) and img.dtype == np.uint8
        assert img.std() > 5  # a rendered scene, not a blank frame
    assert not np.array_equal(obs["images"]["agentview"], obs["images"]["wrist"])
    p = obs["proprio"]
    assert p.shape == (8,) and p.dtype == np.float32
    np.testing.assert_allclose(p[:3], env.eef_pos, atol=1e-6)
    assert p[6] == pytest.approx(-p[7], abs=1e-3) and p[6] > 0.04  # fingers open, LIBERO sign convention
    assert obs["instruction"] == info["instruction"] and obs["instruction"].startswith("put the ")


def test_wrist_camera_sees_the_gripper_move_but_agentview_keeps_the_table(env: TabletopEnv) -> None:
    obs0, _ = env.reset(seed=1)
    for _ in range(4):
        obs, *_ = env.step(np.array([0.0, 0.8, 0, 0, 0, 0, -1]))
    wrist_change = np.abs(obs["images"]["wrist"].astype(int) - obs0["images"]["wrist"]).mean()
    agent_change = np.abs(obs["images"]["agentview"].astype(int) - obs0["images"]["agentview"]).mean()
    assert wrist_change > 3 * agent_change > 0


def test_reset_is_deterministic_per_seed(env: TabletopEnv) -> None:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (15, 7))

    def roll(seed: int) -> tuple[str, np.ndarray, np.ndarray]:
        obs, info = env.reset(seed=seed)
        for a in actions:
            obs, *_ = env.step(a)
        return info["instruction"], obs["images"]["agentview"], obs["proprio"]

    a, b, c = roll(11), roll(11), roll(12)
    assert a[0] == b[0]
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    assert not np.array_equal(a[1], c[1])


def test_instructions_cover_every_object_and_target() -> None:
    env = TabletopEnv(render_images=False)
    seen = {env.reset(seed=s)[1]["instruction"] for s in range(60)}
    env.close()
    assert len(seen) == 8  # 4 cubes x 2 plates


def test_bad_actions_are_refused(env: TabletopEnv) -> None:
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(np.array([np.nan] * 7))
    with pytest.raises(ValueError):
        env.step(np.zeros(6))


def test_success_needs_the_named_object_on_the_named_target() -> None:
    env = TabletopEnv(render_images=False)
    env.reset(seed=2)
    assert not env.success()
    ep = env.episode
    other = next(p.name for p in ep.placements if p.name.endswith("cube") and p.name != ep.object_name)
    for name, expect in ((other, False), (ep.object_name, True)):
        env.reset(seed=2)
        adr = env.model.joint(f"{name}_joint").qposadr[0]
        env.data.qpos[adr : adr + 3] = env.body_pos(ep.target_name) + np.array([0, 0, 0.03])
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        assert env.success() is expect, name
    env.close()


def test_expert_solves_at_least_95_percent_of_seeds() -> None:
    env = TabletopEnv(render_images=False)
    results = [run_expert(env, seed) for seed in range(100, 130)]
    noisy = [run_expert(env, seed, ExpertConfig(noise=0.05)) for seed in range(200, 220)]
    env.close()
    assert sum(ok for ok, _ in results) / len(results) >= 0.95
    assert sum(ok for ok, _ in noisy) / len(noisy) >= 0.9


@pytest.mark.parametrize(
    ("phase", "off", "backs_up"), [("descend", 0.03, False), ("approach", 0.03, False), ("descend", 0.08, True)]
)
def test_a_slight_miss_low_down_recentres_and_a_wide_miss_backs_up(phase: str, off: float, backs_up: bool) -> None:
    """The expert's labels for a learner's own drifted states: 3 cm off, low down, it moves over the
    object at about that height (towards the grasp, not away from it); 8 cm off it backs up to the
    approach height and starts over."""
    env = TabletopEnv("goal", render_images=False)
    env.reset(seed=5)
    ep = env.episode
    assert ep is not None
    obj = env.body_pos(ep.object_name)
    away = obj[:2] - env.body_pos(ep.target_name)[:2]  # off on the side away from the other bodies
    away /= np.linalg.norm(away)
    goal = np.array([*(obj[:2] + off * away), 0.06])
    for _ in range(40):  # drive the open gripper there
        env.step(np.array([*np.clip((goal - env.eef_pos) / POS_SCALE, -1, 1), 0, 0, 0, -1.0]))
    assert abs(env.eef_pos[2] - 0.06) < 0.01 and np.linalg.norm(env.eef_pos[:2] - obj[:2]) > off - 0.01
    expert = ScriptedExpert(env, ExpertConfig(), np.random.default_rng(0))
    expert.phase = phase
    action = expert.act()
    toward = -away @ action[:2]
    assert toward > 0.3, action  # moving over the object either way
    if backs_up:
        assert expert.phase == "approach" and action[2] >= 0.49
    else:
        assert expert.phase == phase and abs(action[2]) <= 0.15
    env.close()


def _low_open_offsets(env: TabletopEnv, seed: int, config: ExpertConfig) -> tuple[bool, float, float]:
    """One expert episode: (success, the largest horizontal offset of the open gripper from the object
    while below 6 cm, that offset at the step the gripper closes)."""
    env.reset(seed=seed)
    ep = env.episode
    assert ep is not None
    expert = ScriptedExpert(env, config, np.random.default_rng(seed))
    widest, at_close = 0.0, float("nan")
    while True:
        label = expert.act()
        off = float(np.linalg.norm(env.eef_pos[:2] - env.body_pos(ep.object_name)[:2]))
        if label[6] < 0 and env.eef_pos[2] < 0.06 and not env.grasped(ep.object_name):
            widest = max(widest, off)
        if label[6] > 0 and np.isnan(at_close):
            at_close = off
        _, _, terminated, truncated, info = env.step(expert.perturb(label))
        if terminated or truncated:
            return bool(info["success"]), widest, at_close


def test_off_centre_descents_reach_low_off_centre_states_and_the_expert_recentres_before_closing() -> None:
    """`grasp_offset` shows learners what their own failed grasps start from (a low, open gripper a
    centimetre or more off the object) together with the expert's way out: it re-centres and closes
    over the middle, and still succeeds."""
    env = TabletopEnv("object", render_images=False)
    plain = [_low_open_offsets(env, seed, ExpertConfig(noise=0.05)) for seed in range(300, 310)]
    pushed = [_low_open_offsets(env, seed, ExpertConfig(noise=0.05, grasp_offset=0.018)) for seed in range(300, 310)]
    env.close()
    assert all(ok for ok, _, _ in pushed)
    assert np.median([w for _, w, _ in pushed]) > 0.01 > np.median([w for _, w, _ in plain])
    assert np.median([c for _, _, c in pushed]) < 0.006  # closes over the middle all the same


def test_a_labelling_expert_that_finds_the_object_already_grasped_keeps_it_and_carries_on() -> None:
    """A learner grasps and lifts the object while the expert, labelling only, has followed none of
    it (still in "approach"): its label must keep the gripper closed and head for the target, not open
    it to reach for the object again."""
    env = TabletopEnv("goal", render_images=False)
    env.reset(seed=5)
    ep = env.episode
    assert ep is not None
    driver = ScriptedExpert(env, ExpertConfig(), np.random.default_rng(0))
    for _ in range(200):  # the "learner": drive until the object is held above the table
        env.step(driver.act())
        if driver.phase == "carry":
            break
    assert env.grasped(ep.object_name) and env.body_pos(ep.object_name)[2] > 0.06
    labeller = ScriptedExpert(env, ExpertConfig(), np.random.default_rng(1))  # starts in "approach"
    labels = []
    for _ in range(5):
        labels.append(labeller.act())
        env.step(labels[-1])
    assert all(a[6] == 1.0 for a in labels), [a[6] for a in labels]
    assert labeller.phase in ("lift", "carry")
    target = env.body_pos(ep.target_name)[:2] - env.eef_pos[:2]
    assert target @ labels[-1][:2] > 0  # towards the target
    env.close()


@pytest.mark.parametrize("suite", ["spatial", "object", "goal"])
def test_every_task_of_every_suite_is_solved_by_the_expert(suite: str) -> None:
    env = TabletopEnv(suite, render_images=False)
    for task in env.suite.tasks:
        env.task = task
        results = [run_expert(env, seed) for seed in range(200, 205)]
        assert all(ok for ok, _ in results), f"{suite}/{task}: {results}"
        assert env.episode is not None and env.episode.task == task and env.episode.suite == suite
    env.close()


def test_spatial_instructions_name_the_cube_where_it_is() -> None:
    env = TabletopEnv("spatial", render_images=False)
    for task, axis, pick_larger in (("left", 1, False), ("right", 1, True), ("near", 0, True), ("far", 0, False)):
        for seed in range(10):
            env.reset(seed=seed, options={"task": task})
            ep = env.episode
            assert ep is not None
            other = "cube_b" if ep.object_name == "cube_a" else "cube_a"
            mine, theirs = env.body_pos(ep.object_name)[axis], env.body_pos(other)[axis]
            assert (mine > theirs) == pick_larger and abs(mine - theirs) >= 0.09, (task, seed)
    env.close()


def test_suite_success_needs_the_named_object_on_the_named_target() -> None:
    env = TabletopEnv("goal", "red_on_blue", render_images=False)
    env.reset(seed=1)
    ep = env.episode
    assert ep is not None and ep.object_name == "red_cube" and ep.target_name == "blue_cube"
    blue = env.body_pos("blue_cube")
    on_top = np.array([blue[0], blue[1], blue[2] + 0.04])
    beside = np.array([blue[0] + 0.05, blue[1], 0.02])
    assert env.suite.success(ep, on_top, blue, grasped=False)
    assert not env.suite.success(ep, on_top, blue, grasped=True)
    assert not env.suite.success(ep, beside, blue, grasped=False)
    with pytest.raises(ValueError, match="no task"):
        TabletopEnv("goal", "juggle")
    env.close()


def test_closing_one_environment_does_not_spoil_another_ones_images() -> None:
    first = TabletopEnv("goal")
    second = TabletopEnv("object")
    before, _ = second.reset(seed=2)
    first.close()
    del first
    after, _ = second.reset(seed=2)
    np.testing.assert_array_equal(after["images"]["agentview"], before["images"]["agentview"])
    np.testing.assert_array_equal(after["images"]["wrist"], before["images"]["wrist"])
    second.close()


def _perturbed_episode(seed: int, suite: str = "goal") -> tuple[dict, np.ndarray, np.ndarray, TabletopEnv, bool]:
    """Run the expert on a dynamic episode; return the event and the moved body's position around it."""
    from svvla.sim.expert import ScriptedExpert

    env = TabletopEnv(suite, render_images=False, dynamic=True)
    env.reset(seed=seed)
    expert = ScriptedExpert(env)
    assert env.perturber is not None and env.episode is not None
    names = {"displace": env.episode.object_name, "slip": env.episode.object_name, "target": env.episode.target_name}
    name = names[env.perturber.p.kind]
    event, before, after, success = None, None, None, False
    for _ in range(env.max_steps):
        pos = env.body_pos(name)
        _, _, terminated, truncated, info = env.step(expert.act())
        if "perturbation" in info:
            event, before, after = info["perturbation"], pos, env.body_pos(name)
        if terminated or truncated:
            success = bool(info["success"])
            break
    assert event is not None, "the perturbation never happened"
    return event, before, after, env, success


@pytest.mark.parametrize("seed", range(6))
def test_dynamic_scenes_move_the_named_body_and_the_expert_still_succeeds(seed: int) -> None:
    event, before, after, env, success = _perturbed_episode(seed)
    p = env.perturber.p
    assert event["kind"] == p.kind and event["step"] >= p.step and "skipped" not in event
    if p.kind == "slip":  # dropped from the carry height to the table, beside where it was
        assert before[2] > 0.05 and after[2] < 0.03
    shift = np.linalg.norm(after[:2] - before[:2])
    assert abs(shift - p.distance) < 0.01
    assert success  # the expert closes the loop on the new state
    env.close()


def test_dynamic_schedule_is_deterministic_per_seed_and_off_by_default() -> None:
    a, _, after_a, env_a, _ = _perturbed_episode(11, "spatial")
    b, _, after_b, env_b, _ = _perturbed_episode(11, "spatial")
    assert a == b and env_a.perturber.p == env_b.perturber.p
    np.testing.assert_allclose(after_a, after_b)
    kinds = set()
    for seed in range(30):
        env_a.reset(seed=seed)
        kinds.add(env_a.perturber.p.kind)
    assert kinds == {"displace", "slip", "target"}
    static = TabletopEnv("spatial", render_images=False)
    static.reset(seed=11)
    assert static.perturber is None
    for env in (env_a, env_b, static):
        env.close()


class _Nudge:
    """A scene hook of a user's own: slides the object to pick 4 cm along x at step `at`."""

    def __init__(self, at: int) -> None:
        self.at, self.draws, self.calls = at, [], 0

    def start(self, rng: np.random.Generator) -> None:
        self.draws.append(float(rng.random()))  # the environment's seeded generator

    def after_step(self, env: TabletopEnv) -> dict | None:
        self.calls += 1
        if env.steps != self.at:
            return None
        assert env.episode is not None
        name = env.episode.object_name
        env.place(name, env.body_pos(name)[:2] + np.array([0.04, 0.0]))
        return {"kind": "nudge", "step": env.steps, "object": name}


def test_an_environment_runs_any_scene_hook_it_is_given() -> None:
    hooks = [_Nudge(at=3), _Nudge(at=3)]
    envs = [TabletopEnv("spatial", render_images=False, perturber=h) for h in hooks]
    for env in envs:
        env.reset(seed=5)
    assert envs[0].dynamic and hooks[0].draws == hooks[1].draws  # the same seed, the same draw
    env, hook = envs[0], hooks[0]
    assert env.episode is not None
    before = env.body_pos(env.episode.object_name)
    events = []
    for _ in range(6):
        *_, info = env.step(np.zeros(7))
        events.append(info.get("perturbation"))
    assert hook.calls == 6 and events[:2] == [None, None] and events[3:] == [None, None, None]
    assert events[2] == {"kind": "nudge", "step": 3, "object": env.episode.object_name}
    moved = env.body_pos(env.episode.object_name) - before
    assert abs(moved[0] - 0.04) < 0.005 and abs(moved[1]) < 0.005
    env.reset(seed=6)
    assert len(hook.draws) == 2 and hook.draws[1] != hook.draws[0]
    for e in envs:
        e.close()
