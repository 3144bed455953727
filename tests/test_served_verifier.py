"""A verifier for any served planner: trained against a planner service over the protocol, its
planner's identity recorded, and refused by an edge whose server serves another planner."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from svvla.client import PlannerClient
from svvla.client.verifier import TorchVerifier
from svvla.protocol import Observation
from svvla.protocol.identity import PlannerIdentity
from svvla.server.oft import OFTPlanner
from svvla.server.planner import PlanBatch
from svvla.sim.record import CollectConfig, collect
from svvla.train.data import load_demos, observation, split_by_demo
from svvla.train.verifier import Windows, train_verifier

from .conftest import start_server
from .test_train import TINY, TINY_VERIFIER, verifier_config

pytestmark = pytest.mark.process  # a planner server process


def test_identity_reads_the_weights_a_server_reports() -> None:
    a = PlannerIdentity.from_parts("oft", "planner (weights sha256 8dee89c5836aa45e)")
    assert a == PlannerIdentity("oft", "8dee89c5836aa45e")
    assert a.matches(PlannerIdentity("oft", "8dee89c5836aa45e" + "6e" * 24))  # a prefix of the full digest
    assert not a.matches(PlannerIdentity("oft", "8dee89c5836aa45f"))
    assert not a.matches(PlannerIdentity("mine", "8dee89c5836aa45e"))  # another model of the same bytes
    assert (
        not a.matches(PlannerIdentity("oft", None))
        and PlannerIdentity.from_parts("oft", "x", trained=False).weights is None
    )
    text = PlannerIdentity.from_parts("mine", "my-vla v3")  # a plugin that reports no digest: its text
    assert text.weights == "my-vla v3" and text.matches(PlannerIdentity("mine", "my-vla v3"))
    assert not text.matches(PlannerIdentity("mine", "my-vla v4"))
    assert PlannerIdentity.from_json(a.to_json()) == a


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("served")
    collect(CollectConfig(out=root / "demos", episodes=3, image_size=32), progress=lambda _: None)
    for name, seed in (("planner-a", 4), ("planner-b", 5)):
        OFTPlanner.fresh(TINY, seed=seed).save(root / name)
    return root / "demos", root / "planner-a", root / "planner-b"


class Refusing(OFTPlanner):
    """A planner that must not be asked: everything it would compute is in the cache."""

    def plan(self, observations: Sequence[Observation]) -> PlanBatch:
        raise AssertionError("asked the planner for outputs the cache holds")


def test_a_verifier_trained_against_a_served_planner_and_refused_by_another(
    setup: tuple[Path, Path, Path], endpoint: str, tmp_path: Path
) -> None:
    data, planner_a, planner_b = setup
    server = start_server(endpoint, "srv-a", "--checkpoint", str(planner_a))
    try:
        with PlannerClient([endpoint]) as client:
            client.wait_for_server(timeout=30)
            served = PlannerIdentity.of(client.info())
        cfg = verifier_config(data, None, tmp_path / "run", 6, verifier=TINY_VERIFIER)  # type: ignore[arg-type]
        cfg = cfg.model_copy(update={"planner_connect": [endpoint]})
        path = train_verifier(cfg, log=lambda _: None)
    finally:
        server.kill()
        server.wait()
    record = json.loads((path / "verifier.json").read_text())["training"]
    local = OFTPlanner.load(planner_a)
    assert record["planner_identity"] == served.to_json() and served.weights is not None
    assert PlannerIdentity.from_parts("oft", local.spec().checkpoint).matches(served)
    assert TorchVerifier.load(path).trained_for == served
    # F0 and chunks came over the protocol, equal to what the planner computes here, and were cached:
    # the same windows again are read from the cache without asking a planner
    train, _ = split_by_demo(load_demos([data]), cfg.val_fraction, cfg.seed)
    cache = tmp_path / "run" / "planner-outputs" / "train"
    assert sorted(p.name for p in cache.glob("shard-*.npz")) == ["shard-00000.npz"]
    again = Windows(train, Refusing(local.model, local.norm), "agentview", cfg.window_stride, cache=cache)
    for w in (0, len(again.starts) - 1):
        d, t0 = again.starts[w]
        want = local.plan([observation(train[d], t0)])
        np.testing.assert_allclose(again.contexts[w], want.contexts[0], rtol=1e-4, atol=1e-5)

    def edge(server_planner: Path) -> subprocess.CompletedProcess[str]:
        proc = start_server(endpoint, "srv-x", "--checkpoint", str(server_planner))
        try:
            return subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "svvla.client.cli",
                    "--sim",
                    "mujoco",
                    "--connect",
                    endpoint,
                    "--verifier",
                    str(path),
                    "--episodes",
                    "1",
                    "--max-steps",
                    "3",
                    "--wait-for-planner",
                    "30",
                ],
                capture_output=True,
                text=True,
                timeout=240,
            )
        finally:
            proc.kill()
            proc.wait()

    other = edge(planner_b)
    assert other.returncode == 2 and "was trained for planner oft (weights sha256" in other.stderr
    assert "--any-planner" in other.stderr and "Traceback" not in other.stderr
    same = edge(planner_a)  # its own planner: it runs, at the 32 px the planner asks for (no --image-size)
    assert same.returncode == 0, same.stderr
    assert "success :" in same.stdout
