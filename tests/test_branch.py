"""Whole-chunk expert labels for policy-visited states: the branch is the expert's own future, the
scene is left untouched, and the planner's trainer supervises the chunk as far as the branch reaches; the
planner's own closed-loop episodes as whole-chunk targets."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from svvla.sim.branch import expert_continuation
from svvla.sim.env import TabletopEnv
from svvla.sim.expert import ExpertConfig, ScriptedExpert
from svvla.sim.record import CollectConfig, record_episode
from svvla.train.rollouts import planner_driver

from tests.fakes import ChunkFunction


@pytest.mark.parametrize("dynamic", [False, True])
def test_a_branch_is_what_the_expert_then_does_and_leaves_the_scene_as_it_was(dynamic: bool) -> None:
    env = TabletopEnv("spatial", render_images=False, dynamic=dynamic)
    env.reset(seed=3)
    expert = ScriptedExpert(env, ExpertConfig())
    labels, branch = [], None
    for t in range(40):
        label = expert.act()
        if t == 6:
            before = (env.data.qpos.copy(), env.data.qvel.copy(), env.data.mocap_pos.copy(), env.steps, expert.phase)
            branch = expert_continuation(env, expert, label, 24)
            after = (env.data.qpos, env.data.qvel, env.data.mocap_pos, env.steps, expert.phase)
            for a, b in zip(before, after, strict=True):
                np.testing.assert_array_equal(a, b)
        labels.append(label)
        env.step(label)
    env.close()
    assert branch is not None and branch.shape == (24, 7)
    # the expert driving on, clean, from the branched state does exactly what the branch says (without a
    # perturbation inside the window, which the branch leaves out)
    np.testing.assert_array_equal(branch, np.stack(labels[6:30]))
    assert np.abs(np.diff(branch[:, :3], axis=0)).max() > 0  # not one action repeated


def test_a_solved_branch_holds_its_last_action() -> None:
    env = TabletopEnv("goal", render_images=False)
    env.reset(seed=1)
    expert = ScriptedExpert(env, ExpertConfig())
    for _ in range(200):  # drive until a few steps before the task is solved
        label = expert.act()
        branch = expert_continuation(env, expert, label, 64)
        if np.all(branch[-20:] == branch[-1]):
            break
        env.step(label)
    else:
        pytest.fail("the expert never came within 44 steps of solving the task")
    env.close()


def test_policy_episodes_record_branches_and_the_trainer_supervises_them_whole(tmp_path: Path) -> None:
    def drift(obs: dict) -> np.ndarray:  # a poor policy: drift sideways and never grasp
        chunk = np.zeros((64, 7), np.float32)
        chunk[:, 1] = 0.3
        chunk[:, 6] = -1.0
        return chunk

    env = TabletopEnv("goal", image_size=32, max_steps=20)
    arrays, _ = record_episode(env, 3, 0.0, planner_driver(ChunkFunction(drift), 5), branch_length=12, branch_every=3)
    env.close()
    steps = arrays["branch_steps"]
    assert steps.tolist() == list(range(0, 20, 3))
    np.testing.assert_array_equal(arrays["branch_actions"][:, 0], arrays["actions"][steps])  # its first = the label
    # the policy drifted away, the branch goes where the expert would: not the labels the policy's states got
    assert np.abs(arrays["branch_actions"][1, 1:6] - arrays["actions"][4:9]).max() > 0.05

    with pytest.raises(ValueError, match="policy-driven"):
        CollectConfig(out=tmp_path, suite="goal", branch_length=8)

    from svvla.server.oft import OFTConfig, OFTPlanner
    from svvla.sim.record import _write_group
    from svvla.train.data import load_demos
    from svvla.train.planner import Batches

    attrs = {"seed": 3, "suite": "goal", "task": "t", "instruction": "x", "success": False, "num_samples": 20}
    with h5py.File(tmp_path / "demo.hdf5", "w") as f:
        _write_group(f.create_group("data").create_group("demo_0"), arrays, {**attrs, "driver": "policy"})
    (demo,) = load_demos([tmp_path / "demo.hdf5"])
    assert demo.branches is not None and sorted(demo.branches) == steps.tolist()
    tiny = OFTConfig(image_size=32, grid=2, stem_channels=(8,), width=32, depth=2, heads=2)
    norm = OFTPlanner.fresh(tiny).norm
    *_, targets, _, mask, _ = Batches([demo], tiny, norm, head_steps=4).make(np.array([[0, 3], [0, 4]]))
    assert mask[0].sum() == 12 and mask[0, :12].all()  # branched: the whole branch
    assert mask[1].sum() == 4  # not branched: only the chunk's head, as for any DAgger state
    np.testing.assert_allclose(targets[0, :12, 1].numpy(), np.clip(arrays["branch_actions"][1, :, 1], -1, 1), atol=1e-6)
    # --dagger-rows branched: a DAgger episode's unbranched states are left out, a demonstration's kept
    expert = load_demos([tmp_path / "demo.hdf5"])[0]
    expert.driver, expert.branches = "expert", None
    only = Batches([demo, expert], tiny, norm, head_steps=4, dagger_rows="branched")
    assert [tuple(r) for r in only.rows] == [(0, int(t)) for t in steps] + [(1, t) for t in range(20)]


def test_own_closed_loop_episodes_supervise_whole_chunks_with_what_ran_and_stop_at_a_perturbation(
    tmp_path: Path,
) -> None:
    from svvla.server.oft import OFTConfig, OFTPlanner
    from svvla.sim.record import COLLECTION_FILE, _write_group
    from svvla.train.data import load_demos
    from svvla.train.planner import OWN, Batches, own_demos

    rng = np.random.default_rng(0)

    def fresh_plan(obs: dict) -> np.ndarray:  # a new plan every step, each a little different
        chunk = np.zeros((64, 7), np.float32)
        chunk[:, :3] = rng.uniform(-0.5, 0.5, 3)
        chunk[:, 6] = -1.0
        return chunk

    env = TabletopEnv("goal", image_size=32, max_steps=20)
    arrays, _ = record_episode(env, 3, 0.0, planner_driver(ChunkFunction(fresh_plan), 1))
    env.close()
    attrs = {"seed": 3, "suite": "goal", "task": "t", "instruction": "x", "num_samples": 20, "driver": "policy"}
    with h5py.File(tmp_path / "demo.hdf5", "w") as f:
        data = f.create_group("data")
        _write_group(data.create_group("demo_0"), arrays, {**attrs, "success": True})
        _write_group(data.create_group("demo_1"), arrays, {**attrs, "success": False})
        moved = {**attrs, "success": True, "perturbation": json.dumps({"kind": "displace", "step": 10})}
        _write_group(data.create_group("demo_2"), arrays, moved)
    meta = {"policy": "p", "horizon": 8}
    (tmp_path / COLLECTION_FILE).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="closed-loop"):  # chunks executed 8 at a time are not its own next plans
        own_demos([tmp_path])
    (tmp_path / COLLECTION_FILE).write_text(json.dumps({**meta, "horizon": 1}))
    demos = own_demos([tmp_path])
    assert len(demos) == 2 and all(d.driver == OWN and d.success for d in demos)  # the failure is left out
    assert len(own_demos([tmp_path / "demo.hdf5"])) == 2  # the file itself names the same collection
    np.testing.assert_array_equal(demos[0].actions, arrays["executed"])  # what ran, not the expert's labels
    assert np.abs(load_demos([tmp_path])[0].actions - arrays["executed"]).max() > 0.05

    tiny = OFTConfig(image_size=32, grid=2, stem_channels=(8,), width=32, depth=2, heads=2)
    norm = OFTPlanner.fresh(tiny).norm
    *_, targets, _, mask, live = Batches(demos, tiny, norm, head_steps=4).make(np.array([[0, 2], [1, 2], [1, 12]]))
    assert mask[0].all()  # the whole chunk, not only its head as for a DAgger state
    np.testing.assert_allclose(targets[0, :5, :3].numpy(), np.clip(arrays["executed"][2:7, :3], -1, 1), atol=1e-6)
    assert mask[1, :8].all() and not mask[1, 8:].any()  # before the scene changed at step 10: up to it
    assert mask[2].all()  # after it: what it did in the changed scene
    assert live[0, :18].all() and not live[0, 18:].any()
