"""Demonstration recording: layout, labels vs executed actions, determinism, resume, crash safety."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from svvla.sim.record import OBS_KEYS, CollectConfig, collect, episode_path

pytestmark = pytest.mark.process  # dataset collection as subprocesses


def quiet(_: str) -> None:
    pass


def test_layout_labels_and_replayable_states(tmp_path: Path) -> None:
    path = collect(CollectConfig(out=tmp_path, episodes=2, noise=0.1), progress=quiet)
    with h5py.File(path, "r") as f:
        data = f["data"]
        assert sorted(data) == ["demo_0", "demo_1"]
        assert json.loads(data.attrs["env_args"])["suite"] == "pick_place"
        total = 0
        for name in data:
            demo = data[name]
            n = int(demo.attrs["num_samples"])
            total += n
            assert demo.attrs["success"] and demo.attrs["instruction"].startswith("put the ")
            assert demo["actions"].shape == (n, 7) and demo["executed"].shape == (n, 7)
            assert demo["obs/agentview_rgb"].shape == (n, 128, 128, 3) and demo["obs/agentview_rgb"].dtype == np.uint8
            assert sorted(demo["obs"]) == sorted(OBS_KEYS)
            assert demo["dones"][-1] == 1 and demo["dones"][:-1].sum() == 0
            # noise was executed, labels are the expert's clean actions: they differ in motion, not in gripper
            diff = np.abs(demo["actions"][:] - demo["executed"][:])
            assert diff[:, :3].mean() > 0.02 and np.all(diff[:, 6] == 0)
        assert data.attrs["total"] == total


def test_dynamic_collection_records_each_episode_perturbation(tmp_path: Path) -> None:
    path = collect(CollectConfig(out=tmp_path, suite="goal", episodes=4, dynamic=True), progress=quiet)
    with h5py.File(path, "r") as f:
        assert json.loads(f["data"].attrs["env_args"])["dynamic"] is True
        events = [json.loads(f[f"data/demo_{i}"].attrs["perturbation"]) for i in range(4)]
        successes = [bool(f[f"data/demo_{i}"].attrs["success"]) for i in range(4)]
    assert all(e["kind"] in ("displace", "slip", "target") and e["step"] >= 2 for e in events)
    assert sum(successes) >= 3  # the expert recovers from what happened to the scene
    with pytest.raises(ValueError, match="dynamic"):
        collect(CollectConfig(out=tmp_path, suite="goal", episodes=5), progress=quiet)


def test_noise_free_labels_equal_what_was_executed(tmp_path: Path) -> None:
    path = collect(CollectConfig(out=tmp_path, episodes=1, noise=0.0), progress=quiet)
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["data/demo_0/actions"][:], f["data/demo_0/executed"][:])


def test_collection_is_deterministic_per_seed(tmp_path: Path) -> None:
    a = collect(CollectConfig(out=tmp_path / "a", episodes=2, first_seed=5), progress=quiet)
    b = collect(CollectConfig(out=tmp_path / "b", episodes=2, first_seed=5), progress=quiet)
    c = collect(CollectConfig(out=tmp_path / "c", episodes=1, first_seed=6), progress=quiet)
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb, h5py.File(c, "r") as fc:
        for key in ("actions", "executed", "states", "obs/agentview_rgb", "obs/eye_in_hand_rgb", "obs/ee_pos"):
            np.testing.assert_array_equal(fa[f"data/demo_1/{key}"][:], fb[f"data/demo_1/{key}"][:])
        np.testing.assert_array_equal(fa["data/demo_1/actions"][:], fc["data/demo_0/actions"][:])  # seed 6 both
        assert fa["data/demo_0"].attrs["seed"] == 5


def test_resume_records_only_missing_seeds_and_refuses_other_settings(tmp_path: Path) -> None:
    collect(CollectConfig(out=tmp_path, episodes=2), progress=quiet)
    before = {s: episode_path(tmp_path, s).stat().st_mtime_ns for s in (0, 1)}
    lines: list[str] = []
    path = collect(CollectConfig(out=tmp_path, episodes=3), progress=lines.append)
    assert lines[0] == "resuming: 2 of 3 episodes already recorded"
    assert sum("seed" in line for line in lines) == 1  # only seed 2 was recorded
    assert {s: episode_path(tmp_path, s).stat().st_mtime_ns for s in (0, 1)} == before
    with h5py.File(path, "r") as f:
        assert [int(f[f"data/demo_{i}"].attrs["seed"]) for i in range(3)] == [0, 1, 2]
    with pytest.raises(ValueError, match="noise"):
        collect(CollectConfig(out=tmp_path, episodes=3, noise=0.3), progress=quiet)
    with pytest.raises(ValueError, match="grasp_offset"):  # resuming with other off-centre descents
        collect(CollectConfig(out=tmp_path, episodes=3, grasp_offset=0.01), progress=quiet)
    with pytest.raises(ValueError, match="grasp_offset must lie"):  # so far off the expert would back up
        CollectConfig(out=tmp_path, grasp_offset=0.03)


def test_a_collection_recorded_before_a_setting_existed_resumes_with_its_default(tmp_path: Path) -> None:
    collect(CollectConfig(out=tmp_path, episodes=1), progress=quiet)
    meta_path = tmp_path / "collection.json"
    meta = json.loads(meta_path.read_text())
    for key in ("grasp_offset", "policy", "horizon", "max_steps"):  # settings older files do not name
        del meta[key]
    meta_path.write_text(json.dumps(meta))
    lines: list[str] = []
    collect(CollectConfig(out=tmp_path, episodes=2), progress=lines.append)
    assert lines[0] == "resuming: 1 of 2 episodes already recorded"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="horizon"):  # a setting that differs from that default still refuses
        collect(CollectConfig(out=tmp_path, episodes=2, horizon=4), progress=quiet)


def test_a_killed_collector_leaves_only_whole_episodes_and_resumes(tmp_path: Path) -> None:
    args = [sys.executable, "-m", "svvla.cli", "data", "collect", "--episodes", "40", "--out", str(tmp_path)]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while len(list((tmp_path / "episodes").glob("*.hdf5"))) < 2:
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)  # mid-episode, no chance to clean up
    proc.wait()
    finished = sorted((tmp_path / "episodes").glob("*.hdf5"))
    assert 2 <= len(finished) < 40 and not (tmp_path / "demo.hdf5").exists()
    for path in finished:  # every visible episode file is complete
        with h5py.File(path, "r") as f:
            assert f["actions"].shape[0] == f.attrs["num_samples"] == f["obs/agentview_rgb"].shape[0]
    run = subprocess.run(
        [*args[:-4], "--episodes", str(len(finished) + 1), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert f"resuming: {len(finished)} of {len(finished) + 1}" in run.stdout
    with h5py.File(tmp_path / "demo.hdf5", "r") as f:
        assert len(f["data"]) == len(finished) + 1
    assert not list((tmp_path / "episodes").glob(".*.tmp"))  # the killed run's partial file is gone


def test_policy_driven_episodes_execute_the_policy_and_keep_expert_labels(tmp_path: Path) -> None:
    """DAgger collection: the policy's chunk is what runs (replanned every `horizon` actions), the
    expert labels every visited state, and failed episodes are kept (their states are the point)."""
    from svvla.sim.env import TabletopEnv
    from svvla.sim.record import record_episode
    from svvla.train.rollouts import planner_driver

    from tests.fakes import ChunkFunction

    def drift(obs: dict) -> np.ndarray:  # a poor policy: drift sideways and never grasp
        chunk = np.zeros((64, 7), np.float32)
        chunk[:, 1] = 0.3
        chunk[:, 6] = -1.0
        return chunk

    env = TabletopEnv("goal", image_size=32, max_steps=20)
    planner = ChunkFunction(drift)
    arrays, attrs = record_episode(env, seed=3, noise=0.0, driver=planner_driver(planner, 5))
    env.close()
    assert attrs["driver"] == "policy" and not attrs["success"] and attrs["num_samples"] == 20
    assert planner.calls == 4  # 20 steps, a new chunk every 5
    np.testing.assert_allclose(arrays["executed"][:, 1], 0.3)
    assert np.abs(arrays["actions"] - arrays["executed"]).max() > 0.1  # the labels are the expert's own
    expert_only, _ = record_episode(TabletopEnv("goal", image_size=32, max_steps=20), seed=3, noise=0.0)
    np.testing.assert_allclose(arrays["actions"][0], expert_only["actions"][0])  # same first state, same label

    from svvla.server.oft import OFTConfig, OFTPlanner

    checkpoint = tmp_path / "planner"
    OFTPlanner.fresh(OFTConfig(image_size=32, grid=2, stem_channels=(8,), width=32, depth=2, heads=2)).save(checkpoint)
    for policy, kept in ((None, 0), (checkpoint, 2)):  # nobody finishes in 10 steps
        out = collect(
            CollectConfig(
                out=tmp_path / str(kept), suite="goal", episodes=2, image_size=32, max_steps=10, policy=policy
            ),
            progress=lambda _: None,
            driver=None if policy is None else planner_driver(policy, 8),
        )
        with h5py.File(out) as f:
            assert len(f["data"]) == kept  # failed expert episodes are left out, policy-driven ones kept
    from svvla.train.data import load_demos

    assert [d.success for d in load_demos([tmp_path / "2"])] == [False, False]  # the failures stay failures


def test_a_missing_policy_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    argv = ["data", "collect", "--suite", "goal", "--episodes", "1", "--policy", str(tmp_path / "nothing")]
    run = subprocess.run(
        [sys.executable, "-m", "svvla.cli", *argv, "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 2 and "nothing" in run.stderr and "Traceback" not in run.stderr
