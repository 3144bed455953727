"""Start a planner server on loopback in its own process: the edge's embedded default."""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Sequence

log = logging.getLogger(__name__)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LocalPlanner:
    """`svvla-planner-server` as a child process on a free loopback port; stopped on exit."""

    def __init__(self, extra_args: Sequence[str] = (), port: int | None = None, server_id: str | None = None) -> None:
        self.port = port or free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.server_id = server_id or f"local-{os.getpid()}"
        self.args = [
            sys.executable,
            "-m",
            "svvla.server.cli",
            "--listen",
            self.endpoint,
            "--server-id",
            self.server_id,
            "--threads",
            "1",
            "--log-level",
            "WARNING",
            *extra_args,
        ]
        self.process: subprocess.Popen[bytes] | None = None

    def start(self) -> LocalPlanner:
        env = {**os.environ, "SVVLA_PARENT_PID": str(os.getpid())}  # it stops when this process dies
        self.process = subprocess.Popen(self.args, stdin=subprocess.DEVNULL, env=env)
        return self

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM (the server withdraws its token and exits), SIGKILL if it will not."""
        proc = self.process
        if proc is None or proc.poll() is not None:
            return proc.returncode if proc else None
        proc.send_signal(signal.SIGTERM)
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            log.warning("local planner did not stop in %.0f s; killing it", timeout)
            proc.kill()
            return proc.wait()

    def __enter__(self) -> LocalPlanner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
