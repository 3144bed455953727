"""A planner from outside the package, served by the real `svvla-planner-server` (docs/design.md's example)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from svvla.client import PlannerClient
from svvla.client.local_planner import free_tcp_port
from svvla.server import plugins

pytestmark = pytest.mark.process  # a plugin served by its own server process

ROOT = Path(__file__).resolve().parent.parent


def _example(folder: Path) -> Path:
    """docs/design.md's example planner, written out as the module it says it is."""
    doc = (ROOT / "docs" / "design.md").read_text()
    code = re.search(r"```python\n(\"\"\"hold_planner\.py.*?)```", doc, re.S)
    assert code is not None, "docs/design.md lost its example planner"
    (folder / "hold_planner.py").write_text(code.group(1))
    return folder


def _with_entry_point(folder: Path) -> None:
    """An installed-looking distribution declaring the example under the svvla.planners group."""
    info = folder / "hold_planner-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: hold-planner\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[svvla.planners]\nhold = hold_planner:HoldPlanner\n")


@pytest.mark.parametrize("name", ["hold_planner:HoldPlanner", "hold"])
def test_a_planner_from_outside_the_package_is_served(tmp_path: Path, name: str) -> None:
    folder = _example(tmp_path)
    _with_entry_point(folder)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    env = {**os.environ, "PYTHONPATH": str(folder)}
    args = [sys.executable, "-m", "svvla.server.cli", "--model", name, "--listen", endpoint, "--server-id", "ext"]
    server = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with PlannerClient(model="hold", connect=[endpoint], server_id="ext") as client:
            client.wait_for_server(timeout=60)
            info = client.info()
            assert (info.model, info.chunk_size, info.context_dim) == ("hold", 16, 1)
            obs = {
                "images": {"agentview": np.full((128, 128, 3), 51, np.uint8)},
                "proprio": np.zeros(8, np.float32),
                "instruction": "stay",
            }
            plan = client.plan(obs)
            assert (
                plan.actions.shape == (16, 7) and np.all(plan.actions[:, :6] == 0) and np.all(plan.actions[:, 6] == -1)
            )
            assert plan.context[0] == pytest.approx(0.2)
    finally:
        server.terminate()
        out, _ = server.communicate(timeout=30)
    assert "svvla planner 'hold'" in out


def test_an_unknown_planner_name_says_what_is_known() -> None:
    with pytest.raises(ValueError, match="known: oft"):
        plugins.find("no-such-planner")
    with pytest.raises(ValueError, match="cannot import"):
        plugins.find("no_such_module:Planner")
