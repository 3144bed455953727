"""The real `svvla-planner-server` in its own process and the real client in the test, on loopback."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from svvla.checkpoints import default_planner_checkpoint
from svvla.client import PlannerClient, PlannerTimeout, PlannerUnavailable
from svvla.client.errors import PlannerCancelled, PlannerError
from svvla.client.local_planner import free_tcp_port
from svvla.protocol import ErrorCode
from svvla.protocol.session import SessionConfig

from .conftest import start_server

pytestmark = pytest.mark.process  # a planner server per test, in its own process


def observation(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "images": {cam: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8) for cam in ("agentview", "wrist")},
        "proprio": rng.standard_normal(8).astype(np.float32),
        "instruction": "put the red cube on the white plate",
    }


def test_plan_timeout_unavailable_and_liveliness(server_process) -> None:
    proc, endpoint, sid = server_process
    with PlannerClient(connect=[endpoint], timeout=10.0) as client:
        assert client.wait_for_server(timeout=90.0) == sid
        info = client.info()
        assert info.server_id == sid and info.model == "oft"
        # with no --checkpoint the server loads the shipped planner where there is one
        assert info.chunk_size == 64 and info.action_dim == 7
        assert info.trained == (default_planner_checkpoint() is not None)

        plan = client.plan(observation())
        assert plan.actions.shape == (64, 7) and plan.actions.dtype == np.float32
        assert np.all(np.isfinite(plan.actions)) and np.all(np.isfinite(plan.context))
        assert plan.context.shape == (info.context_dim,)
        assert np.all(plan.actions >= np.array(info.action_low)) and np.all(plan.actions <= np.array(info.action_high))
        assert plan.server_timing.inference_ms > 0 and plan.rtt_ms > plan.server_timing.inference_ms

        # the same observation gives the same plan: the server really computed it from the input
        again = client.plan(observation())
        np.testing.assert_array_equal(again.actions, plan.actions)
        other = client.plan(observation(seed=5))
        assert not np.array_equal(other.actions, plan.actions)

        futures = [client.plan_async(observation(i)) for i in range(3)]
        results = [f.result(timeout=30) for f in futures]
        assert [r.request_id for r in results] == [f.request_id for f in futures]
        assert all(r.actions.shape == (64, 7) for r in results)

        bad = observation()
        bad["images"]["wrist"] = bad["images"]["wrist"][:64]
        with pytest.raises(PlannerError) as err:
            client.plan(bad)
        assert err.value.code == ErrorCode.BAD_OBSERVATION

        os.kill(proc.pid, signal.SIGSTOP)
        try:
            start = time.perf_counter()
            with pytest.raises(PlannerTimeout):
                client.plan(observation(), timeout=0.5)
            assert 0.45 < time.perf_counter() - start < 3.0
            assert sid in client.servers()  # a hung server keeps its token until the lease runs out
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            os.kill(proc.pid, signal.SIGCONT)
        proc.wait(timeout=10)
        assert client.wait_for_loss(sid, timeout=10.0), "liveliness token did not go away"
        assert client.servers() == []
        start = time.perf_counter()
        with pytest.raises(PlannerUnavailable):
            client.plan(observation(), timeout=2.0)
        assert time.perf_counter() - start < 1.5  # nobody there: fails at once, not at the timeout


def test_cancel_ends_the_wait(server_process) -> None:
    proc, endpoint, _sid = server_process
    with PlannerClient(connect=[endpoint], timeout=10.0) as client:
        client.wait_for_server(timeout=90.0)
        client.info()
        os.kill(proc.pid, signal.SIGSTOP)  # nothing will answer; only cancel can end the wait early
        try:
            for _ in range(10):  # cancel lands before, during or after the query goes out: always cancelled
                future = client.plan_async(observation(), timeout=8.0)
                deadline = time.monotonic() + 5
                while not client.cancel(future):
                    assert time.monotonic() < deadline
                    time.sleep(0.001)
                start = time.perf_counter()
                with pytest.raises(PlannerCancelled):
                    future.result(timeout=5)
                assert time.perf_counter() - start < 1.0
        finally:
            os.kill(proc.pid, signal.SIGCONT)


def test_sigterm_withdraws_the_token_and_exits_cleanly(endpoint: str) -> None:
    proc = start_server(endpoint, "srv-term")
    try:
        with PlannerClient(connect=[endpoint], timeout=10.0) as client:
            client.wait_for_server(timeout=90.0)
            client.plan(observation())
            proc.send_signal(signal.SIGTERM)
            assert client.wait_for_loss("srv-term", timeout=10.0)
            out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0
        text = out.decode()
        assert "ready, listening on " + endpoint in text
        shipped = default_planner_checkpoint()  # what a server given no --checkpoint says it serves
        assert (f"trained checkpoint {shipped}" in text) if shipped else ("UNTRAINED" in text)
        assert "stopped: served 1" in text
    finally:
        if proc.poll() is None:
            proc.kill()


def test_deploy_config_notices_a_hung_planner_within_its_lease(endpoint: str) -> None:
    config = Path(__file__).resolve().parent.parent / "deploy" / "zenoh-peer.json5"
    proc = start_server(endpoint, "srv-lease", "--config", str(config))
    try:
        with PlannerClient(session=SessionConfig(connect=(endpoint,), config_file=config), timeout=5.0) as client:
            client.wait_for_server(timeout=90.0)
            os.kill(proc.pid, signal.SIGSTOP)
            start = time.monotonic()
            assert client.wait_for_loss("srv-lease", timeout=8.0)
            assert 2.0 < time.monotonic() - start < 6.0  # the 3 s lease, not Zenoh's 10 s default
            proc.kill()  # before the client closes: closing towards a hung peer waits for it
    finally:
        proc.kill()
        proc.wait()


def test_model_config_sizes_a_fresh_planner_and_bad_configs_fail_clearly(endpoint: str, tmp_path: Path) -> None:
    cfg = tmp_path / "small.json"
    cfg.write_text(
        '{"image_size": 64, "grid": 2, "width": 32, "depth": 2, "heads": 2, "chunk_size": 32, "num_queries": 8}'
    )
    proc = start_server(endpoint, "srv-small", "--model-config", str(cfg))
    try:
        with PlannerClient(connect=[endpoint], timeout=10.0) as client:
            client.wait_for_server(timeout=90.0)
            info = client.info()
            assert info.chunk_size == 32 and info.context_dim == 32
            assert info.image_shapes == {"agentview": (64, 64, 3), "wrist": (64, 64, 3)}
            obs = observation()
            obs["images"] = {k: v[:64, :64] for k, v in obs["images"].items()}
            assert client.plan(obs).actions.shape == (32, 7)
    finally:
        proc.kill()
        proc.wait()
    cfg.write_text('{"chunk_size": 30, "num_queries": 8}')  # 30 is not a multiple of 8
    bad = start_server(f"tcp/127.0.0.1:{free_tcp_port()}", "srv-bad", "--model-config", str(cfg))
    out, _ = bad.communicate(timeout=60)
    assert bad.returncode == 2 and b"multiple of num_queries" in out


def test_a_local_planner_does_not_outlive_a_killed_parent(tmp_path: Path) -> None:
    """`svvla eval` or an edge SIGKILLed (no chance to stop its child): its planner server goes too."""
    pid_file = tmp_path / "server.pid"
    parent = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from svvla.client.local_planner import LocalPlanner; "
            "p = LocalPlanner().start(); open(sys.argv[1], 'w').write(str(p.process.pid)); time.sleep(120)",
            str(pid_file),
        ]
    )
    deadline = time.monotonic() + 30
    while not pid_file.exists() or not pid_file.read_text():
        assert time.monotonic() < deadline, "the parent never started its planner"
        time.sleep(0.1)
    server = int(pid_file.read_text())
    os.kill(server, 0)  # running
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(server, 0)
        except ProcessLookupError:
            return  # gone (reaped by init once it exited)
        if Path(f"/proc/{server}/stat").read_text().split()[2] == "Z":
            return  # exited; a zombie until init reaps it
        time.sleep(0.2)
    os.kill(server, signal.SIGKILL)
    pytest.fail("the planner server outlived its SIGKILLed parent")


def test_a_script_that_never_closes_its_client_still_exits(server_process) -> None:
    """A library must not hold a process open: the client's threads may not block interpreter exit."""
    _, endpoint, server_id = server_process
    script = (
        "import sys\n"
        "from svvla.client import PlannerClient\n"
        f"c = PlannerClient(connect=[{endpoint!r}], server_id={server_id!r})\n"
        "c.wait_for_server(timeout=60)\n"
        "print(c.info().model, flush=True)\n"
    )
    done = subprocess.run(
        [sys.executable, "-W", "always::ResourceWarning", "-c", script], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "oft"
    assert "was never closed" in done.stderr  # said, not hidden


def test_a_local_planner_whose_port_was_taken_meanwhile_starts_on_another() -> None:
    from svvla.client.local_planner import LocalPlanner

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with LocalPlanner(port=port, server_id="retry-test") as local:
            assert local.port != port and local.process is not None and local.process.poll() is None
            with PlannerClient(connect=[local.endpoint], server_id="retry-test") as client:
                client.wait_for_server(timeout=60)
                assert client.info().model == "oft"
