"""Shared fixtures: free loopback ports, a real planner server subprocess, offscreen MuJoCo."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from svvla.client.local_planner import free_tcp_port


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_tcp_port()}"


def start_server(endpoint: str | None, server_id: str, *extra: str) -> subprocess.Popen[bytes]:
    """The real `svvla-planner-server` entry point in its own process (listening on `endpoint`)."""
    listen = ["--listen", endpoint] if endpoint else []
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "svvla.server.cli",
            *listen,
            "--server-id",
            server_id,
            "--threads",
            "1",
            "--log-level",
            "WARNING",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )


@pytest.fixture
def server_process(endpoint: str) -> Iterator[tuple[subprocess.Popen[bytes], str, str]]:
    proc = start_server(endpoint, "srv-test")
    yield proc, endpoint, "srv-test"
    if proc.poll() is None:
        proc.kill()
        proc.wait()
