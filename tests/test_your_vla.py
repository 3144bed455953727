"""Your VLA, our edge, end to end: a plugin planner in its own server process, the gate's rollouts collected
through the service, a gate trained on them and bound to that planner, an evaluation against the served
planner, and the edge refusing that gate against another planner."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from svvla.client.local_planner import free_tcp_port

BLIND = '''"""blind_planner.py: a planner with no context feature F0, chunks of 16: it drifts back to x = 0."""

from collections.abc import Sequence

import numpy as np
from svvla.protocol import Observation
from svvla.server.planner import PlanBatch, Planner, PlannerSpec


class BlindPlanner(Planner):
    def __init__(self, checkpoint=None, device: str = "cpu", seed: int = 0) -> None:
        pass

    def spec(self) -> PlannerSpec:
        return PlannerSpec(
            model="blind",
            chunk_size=16,
            action_dim=7,
            proprio_dim=8,
            action_low=(-1.0,) * 7,
            action_high=(1.0,) * 7,
            image_shapes={"agentview": (128, 128, 3)},
            context_dim=0,
            trained=False,
        )

    def plan(self, observations: Sequence[Observation]) -> PlanBatch:
        n = len(observations)
        actions = np.zeros((n, 16, 7), np.float32)
        actions[:, :, 0] = [-np.clip(10 * o.proprio[0], -1, 1) for o in observations]  # each plan from where it is
        actions[:, :, 6] = -1.0
        return PlanBatch(actions=actions, contexts=np.zeros((n, 0), np.float32))
'''


def _blind(folder: Path) -> Path:
    (folder / "blind_planner.py").write_text(BLIND)
    return folder


pytestmark = pytest.mark.e2e  # a server process and the command-line tools, each in its own process


def _svvla(*args: str, env: dict[str, str] | None = None, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "svvla.cli", *args], capture_output=True, text=True, env=env, timeout=timeout
    )


def test_a_served_plugin_planner_gets_rollouts_a_bound_gate_and_a_table(tmp_path: Path) -> None:
    folder = _blind(tmp_path)  # chunks of 16, no F0
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    env = {**os.environ, "PYTHONPATH": str(folder), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    server = subprocess.Popen(
        [sys.executable, "-m", "svvla.server.cli", "--model", "blind_planner:BlindPlanner", "--listen", endpoint],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        served = ("--planner-connect", endpoint, "--planner-model", "blind")
        for name, seed in (("train", 50_000), ("cal", 60_000)):
            run = _svvla(
                "data", "rollouts", *served, "--suite", "goal", "--episodes", "2", "--first-seed", str(seed),
                "--max-steps", "12", "--expert-horizon", "0", "--out", str(tmp_path / name), env=env,
            )  # fmt: skip
            assert run.returncode == 0, run.stderr
            assert "planner passes an episode" in run.stdout
        meta = json.loads((tmp_path / "train" / "rollouts.json").read_text())
        assert meta["planner_identity"] == {"model": "blind", "weights": None}
        assert len(list((tmp_path / "train").glob("shard-*.npz"))) == 2  # a shard an episode: a kill loses one
        run = _svvla(
            "data", "rollouts", *served, "--suite", "goal", "--episodes", "2", "--first-seed", "50000",
            "--shard-episodes", "10", "--out", str(tmp_path / "train"), env=env,
        )  # fmt: skip
        assert run.returncode == 2 and "--shard-episodes 1" in run.stderr  # resumed as it was collected, or not
        # the same folder, another planner: refused, nothing mixed
        run = _svvla(
            "data", "rollouts", "--planner", "checkpoints/planner", "--suite", "goal", "--episodes", "2",
            "--first-seed", "50000", "--max-steps", "12", "--out", str(tmp_path / "train"), env=env,
        )  # fmt: skip
        assert run.returncode == 2 and "holds rollouts of planner" in run.stderr and "Traceback" not in run.stderr

        run = _svvla(
            "train", "gate", "--data", str(tmp_path / "train"), "--calibration", str(tmp_path / "cal"),
            "--correct", "--steps", "2", "--batch-size", "8", "--eval-every", "2", "--save-every", "2",
            "--fp32", "--out", str(tmp_path / "gate"), env=env,
        )  # fmt: skip
        assert run.returncode == 0, run.stderr
        gate = tmp_path / "gate" / "gate"
        assert json.loads((gate / "gate.json").read_text())["config"]["context_dim"] == 0  # a gate without F0

        run = _svvla(
            "eval", *served, "--methods", "sv-gate-correct,base-k8", "--gate", str(gate), "--suites", "goal",
            "--episodes", "1", "--first-seed", "20000", "--max-steps", "12", "--no-video",
            "--out", str(tmp_path / "eval"), env=env,
        )  # fmt: skip
        assert run.returncode == 0, run.stderr
        rows = [json.loads(line) for line in (tmp_path / "eval" / "results.jsonl").read_text().splitlines()]
        assert {r["method"] for r in rows} == {"sv-gate-correct", "base-k8"}
        assert all(r["planner"]["model"] == "blind" and r["config"]["chunk"] == 16 for r in rows)
        assert "started a local planner" not in run.stdout  # the served planner, no local server
        assert "| sv-gate-correct |" in (tmp_path / "eval" / "tables.md").read_text()
    finally:
        server.kill()
        server.wait()

    # the gate is bound to the blind planner: against the shipped planner the edge refuses it, in one line
    edge = subprocess.run(
        [sys.executable, "-m", "svvla.client.cli", "--verifier", str(gate), "--episodes", "1", "--max-steps", "5"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert edge.returncode == 2 and "trained for planner" in edge.stderr and "Traceback" not in edge.stderr


def test_an_endpoint_nobody_serves_is_one_line_and_exit_2(tmp_path: Path) -> None:
    nobody = f"tcp/127.0.0.1:{free_tcp_port()}"
    for args in (
        ("eval", "--planner-connect", nobody, "--methods", "base-k8", "--suites", "goal", "--episodes", "1"),
        ("data", "rollouts", "--planner-connect", nobody, "--suite", "goal", "--episodes", "1"),
    ):
        run = _svvla(*args, "--wait-for-planner", "2", "--out", str(tmp_path / args[0]), timeout=120)
        assert run.returncode == 2 and "no liveliness" in run.stderr and "Traceback" not in run.stderr
    run = _svvla("eval", "--planner-connect", nobody, "--planner", "checkpoints/planner", "--out", str(tmp_path / "x"))
    assert run.returncode == 2 and "no --planner" in run.stderr
