"""A pool of planner servers behind a Zenoh router (all real processes): spread and retry."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from svvla.client import PlannerClient

from .conftest import start_server
from .test_two_process import observation

pytestmark = pytest.mark.process  # several server processes

PASS_MS = 600.0


@pytest.fixture
def pool(endpoint: str) -> Iterator[tuple[str, dict[str, subprocess.Popen[bytes]]]]:
    router = subprocess.Popen(
        [sys.executable, "-m", "svvla.cli", "router", "--listen", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    assert router.stdout is not None
    line = router.stdout.readline().decode()
    assert "router" in line and "ready" in line, line
    extra = ("--mode", "client", "--connect", endpoint, "--min-latency-ms", str(PASS_MS))
    servers = {sid: start_server(None, sid, *extra) for sid in ("pool-a", "pool-b")}
    yield endpoint, servers
    for p in (*servers.values(), router):
        if p.poll() is None:
            p.kill()
            p.wait()


def test_requests_spread_over_the_pool_and_survive_a_server_killed_mid_request(pool) -> None:
    endpoint, servers = pool
    with PlannerClient(connect=[endpoint], mode="client", timeout=10.0) as client:
        deadline = time.monotonic() + 90
        while client.servers() != ["pool-a", "pool-b"]:
            assert time.monotonic() < deadline, f"pool never came up through the router: {client.servers()}"
            time.sleep(0.1)
        client.plan(observation())  # both have warmed up; now concurrent requests go to both
        futures = [client.plan_async(observation(i)) for i in range(4)]
        used = sorted(f.result(timeout=30).server_id for f in futures)
        assert used == ["pool-a", "pool-a", "pool-b", "pool-b"]  # least outstanding: two each

        # the next request goes to pool-a (both idle, ties by id); kill pool-a while it computes
        killer = threading.Timer(PASS_MS / 3000.0, servers["pool-a"].kill)
        start = time.perf_counter()
        killer.start()
        plan = client.plan(observation(7))
        elapsed = time.perf_counter() - start
        assert plan.server_id == "pool-b"
        assert plan.actions.shape == (64, 7) and np.all(np.isfinite(plan.actions))
        assert elapsed < PASS_MS / 1000.0 * 3, f"retry took {elapsed:.2f} s"
        print(f"\nkilled mid-request, answered by the other server after {elapsed:.2f} s ({PASS_MS:.0f} ms per pass)")
        assert client.wait_for_loss("pool-a", timeout=5.0)
        assert client.servers() == ["pool-b"]
