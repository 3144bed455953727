"""Network faults between an edge and a planner: the planner runs in its own network namespace, joined
to the test's by a veth pair; one-way delay and jitter come from a userspace proxy, 5% random loss
(each way) from iptables inside the namespace, then a stall and a connection reset. The edge checks
every executed action against the chunks it was given (`check_safety`); the printed lines say what
each fault cost. Zenoh shared memory is off on both sides, so every byte crosses the link.
"""

from __future__ import annotations

import contextlib
import os
import random
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from svvla.client.errors import PlannerTimeout
from svvla.protocol.session import SessionConfig
from svvla.testing.chaos_proxy import ChaosProxy
from svvla.testing.netns import NetnsPair, netns_unavailable

from .test_faults import RecordingClient, recovery_after, run_episode
from .test_two_process import observation

ROOT = Path(__file__).resolve().parents[1]
why_not = netns_unavailable()
pytestmark = [
    pytest.mark.network,
    pytest.mark.skipif(why_not is not None, reason=f"no network namespaces here: {why_not}"),
]
STEPS = 80
MIN_PACKETS = 400


@pytest.fixture(scope="module")
def link() -> Iterator[tuple[NetnsPair, tuple[str, int]]]:
    pair = NetnsPair(f"svn{os.getpid() % 100000}", subnet=random.randint(100, 250)).up()
    cmd = [sys.executable, "-m", "svvla.server.cli", "--listen", f"tcp/{pair.ip_there}:7447", "--no-shm"]
    cmd += ["--threads", "1", "--server-id", "net", "--log-level", "WARNING"]
    server = subprocess.Popen(
        pair.exec_args(cmd),
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
    )
    try:
        yield pair, (pair.ip_there, 7447)
    finally:
        server.kill()
        server.wait()
        pair.down()


@pytest.mark.parametrize(
    ("delay_ms", "jitter_ms", "loss", "stall"),
    [(0, 0, 0.0, False), (50, 10, 0.05, False), (200, 40, 0.05, False), (50, 10, 0.0, True)],
    ids=["clean", "50ms-5%", "200ms-5%", "stall+reset"],
)
def test_episode_stays_safe_across_a_faulty_link(link, delay_ms: int, jitter_ms: int, loss: float, stall: bool) -> None:
    pair, upstream = link
    with ChaosProxy(upstream) as proxy:
        client = RecordingClient(session=SessionConfig(connect=(proxy.endpoint,), shared_memory=False), timeout=5.0)
        try:
            client.wait_for_server(timeout=90.0)
            client.plan(observation())  # warm: the link is up and the server has answered once
            pair.set_loss(loss)
            before = pair.dropped()
            proxy.toxics.delay_ms, proxy.toxics.jitter_ms = delay_ms, jitter_ms
            hooks = {20: proxy.stall, 26: proxy.resume, 40: proxy.reset} if stall else {}
            steps = STEPS * 2 if stall else STEPS  # room to reconnect after the reset
            env, events, stats = run_episode(client, hooks, steps=steps, plan_timeout=2.0)  # asserts safety
            proxy.toxics.delay_ms = proxy.toxics.jitter_ms = 0
            for _ in range(200 if loss > 0 else 0):  # enough traffic that a working 5% rule must have dropped some
                if pair.crossed() >= MIN_PACKETS:
                    break
                with contextlib.suppress(PlannerTimeout):
                    client.plan(observation())
            crossed, dropped = pair.crossed(), pair.dropped() - before
        finally:
            pair.set_loss(0.0)
            client.close()
    rtts = [e["rtt_ms"] for e in events if e["kind"] == "chunk_received"]
    p50 = float(np.percentile(rtts, 50))
    print(
        f"\n{delay_ms:3d}±{jitter_ms} ms one way, loss {loss:.0%}{', stall+reset' if stall else ''}: "
        f"plan rtt p50 {p50:.0f} ms, max {max(rtts):.0f} ms; {stats.planner_calls} calls, {stats.faults} faults, "
        f"{stats.hold_steps} hold steps, {stats.wall_s:.1f} s for {stats.steps} steps; "
        f"{dropped} of {crossed} packets dropped"
    )
    assert p50 >= 2 * (delay_ms - jitter_ms)  # the delay really was on the path
    if loss > 0:
        assert crossed >= MIN_PACKETS and dropped > 0  # P(no drop in 400 packets at 5%) = 1e-9
    if stall:
        assert stats.faults > 0 and stats.hold_steps > 0
        assert proxy.connections >= 2, "Zenoh did not reconnect after the reset"
        after_stall = recovery_after(env, [e for e in events if e["step"] < 40], 26)
        after_reset = recovery_after(env, events, 40)
        print(f"recovery: {after_stall:.2f} s after the stall ends, {after_reset:.2f} s after the reset")
