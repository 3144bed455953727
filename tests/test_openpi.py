"""The bridge to openpi's policy servers against openpi's own serving loop (`openpi_server.WebsocketPolicyServer`,
in its own environment: openpi-client pins numpy<2), wrapping a small policy written here."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from svvla.client import PlannerClient
from svvla.client.errors import PlannerError
from svvla.client.local_planner import free_tcp_port

from .conftest import start_server

pytestmark = pytest.mark.process  # an openpi server and an svvla server, each in its own process

ROOT = Path(__file__).resolve().parent.parent
OPENPI_PYTHON = ROOT / ".venv-openpi" / "bin" / "python"

POLICY = '''
import sys, time
import numpy as np
from openpi_client import base_policy
from openpi_server.websocket_policy_server import WebsocketPolicyServer

class Policy(base_policy.BasePolicy):
    """openpi's LIBERO keys in; 50 actions out, row i = state[:7] + i (so the caller can check both ends)."""

    def infer(self, obs):
        for key in ("observation/image", "observation/wrist_image", "observation/state", "prompt"):
            if key not in obs:
                raise KeyError(f"missing {key}")
        assert obs["observation/image"].shape == (224, 224, 3) and obs["observation/image"].dtype == np.uint8
        if obs["prompt"] == "slow":
            time.sleep(3.0)
        if obs["prompt"] == "think":
            time.sleep(0.3)
        if obs["prompt"] == "bad shape":
            return {"actions": np.zeros((3, 5))}
        state = np.asarray(obs["observation/state"], np.float64)
        return {"actions": state[:7][None, :] * 0.01 + np.arange(50)[:, None] * 0.001}

WebsocketPolicyServer(Policy(), host="127.0.0.1", port=int(sys.argv[1]), metadata={"policy": "test"}).serve_forever()
'''


def _openpi_server(port: int, folder: Path) -> subprocess.Popen[bytes]:
    script = folder / "policy_server.py"
    script.write_text(POLICY)
    proc = subprocess.Popen([str(OPENPI_PYTHON), str(script), str(port)], stderr=subprocess.PIPE)
    deadline = time.time() + 60
    import socket

    while time.time() < deadline:  # listening once /healthz can connect
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return proc
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the openpi server did not come up")


@pytest.fixture
def openpi(tmp_path: Path) -> Iterator[tuple[int, Path]]:
    if not OPENPI_PYTHON.is_file():
        pytest.skip("openpi's server is installed by scripts/setup-openpi.sh (scripts/test.sh runs it)")
    port = free_tcp_port()
    yield port, tmp_path


def _obs(prompt: str = "put the bowl on the plate") -> dict:
    rng = np.random.default_rng(0)
    return {
        "images": {
            "agentview": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
        },
        "proprio": np.arange(8, dtype=np.float32) * 0.1,
        "instruction": prompt,
    }


def test_the_bridge_plans_with_openpis_server_and_survives_it_failing(openpi: tuple[int, Path]) -> None:
    port, folder = openpi
    policy = _openpi_server(port, folder)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    options = ["--option", f"url=ws://127.0.0.1:{port}", "--option", "chunk=10", "--option", "timeout_s=1"]
    server = start_server(endpoint, "bridge", "--model", "openpi", *options)
    try:
        with PlannerClient(model="openpi", connect=[endpoint], timeout=10.0) as client:
            client.wait_for_server(timeout=90)
            info = client.info()
            assert (info.model, info.chunk_size, info.context_dim) == ("openpi", 10, 0)
            assert info.image_shapes == {"agentview": (224, 224, 3), "wrist": (224, 224, 3)}
            plan = client.plan(_obs())
            want = np.arange(7) * 0.1 * 0.01 + np.arange(10)[:, None] * 0.001  # the policy's first 10 rows
            np.testing.assert_allclose(plan.actions, want, atol=1e-6)
            assert plan.context.shape == (0,)
            thought = client.plan(_obs("think"))  # openpi's own infer_ms is the reply's inference time
            assert 300.0 <= thought.server_timing.inference_ms < 1000.0
            # the wrong shape, a slow policy: typed errors within the deadline, and the bridge goes on
            with pytest.raises(PlannerError, match="actions of shape"):
                client.plan(_obs("bad shape"))
            start = time.perf_counter()
            with pytest.raises(PlannerError, match="did not answer within 1 s"):
                client.plan(_obs("slow"))
            assert time.perf_counter() - start < 5.0  # never a hang
            np.testing.assert_allclose(client.plan(_obs()).actions, want, atol=1e-6)  # reconnected
            # the openpi server goes down: a typed error; back up on the same port: planning again
            policy.kill()
            policy.wait()
            with pytest.raises(PlannerError, match="unreachable"):
                client.plan(_obs())
            policy = _openpi_server(port, folder)
            np.testing.assert_allclose(client.plan(_obs()).actions, want, atol=1e-6)
    finally:
        for proc in (server, policy):
            proc.kill()
            proc.wait()


def test_bad_bridge_options_are_refused_in_one_line() -> None:
    for option, said in (("url=http://x", "ws://HOST:PORT"), ("layout=aloha", "known layouts")):
        run = subprocess.run(
            [sys.executable, "-m", "svvla.server.cli", "--model", "openpi", "--option", option],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert run.returncode == 2 and said in run.stderr and "Traceback" not in run.stderr
