"""Start a planner server on loopback in its own process: the edge's embedded default."""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence

log = logging.getLogger(__name__)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _relay(process: subprocess.Popen[str], ready: threading.Event) -> None:
    """Pass the server's output on to ours, and set `ready` at its ready line."""
    assert process.stdout is not None
    for line in process.stdout:
        sys.stdout.write(line)
        sys.stdout.flush()
        if " ready, " in line:
            ready.set()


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
        self.process: subprocess.Popen[str] | None = None

    def start(self, timeout: float = 120.0, attempts: int = 3) -> LocalPlanner:
        """Launch the server and return once it says it is ready. The free port was only free when it
        was picked: when another process took it meanwhile, the server exits at once; then a new port
        is picked and the server launched again (`attempts` times in all). Its output is passed on."""
        env = {**os.environ, "SVVLA_PARENT_PID": str(os.getpid())}  # it stops when this process dies
        for attempt in range(attempts):
            ready = threading.Event()
            self.process = subprocess.Popen(
                self.args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, env=env, text=True, bufsize=1
            )
            threading.Thread(target=_relay, args=(self.process, ready), daemon=True).start()
            deadline = time.monotonic() + timeout
            while not ready.wait(0.05) and self.process.poll() is None and time.monotonic() < deadline:
                pass
            if ready.is_set() or self.process.poll() is None:  # ready, or slow: the caller's wait decides
                return self
            if attempt + 1 < attempts:
                log.warning(
                    "local planner on port %d exited (code %s); trying another port", self.port, self.process.returncode
                )
                self._use_port(free_tcp_port())
        raise RuntimeError(f"the local planner server exited with code {self.process.returncode} ({attempts} tries)")

    def _use_port(self, port: int) -> None:
        old = self.endpoint
        self.port, self.endpoint = port, f"tcp/127.0.0.1:{port}"
        self.args = [self.endpoint if a == old else a for a in self.args]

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
