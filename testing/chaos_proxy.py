"""A small toxiproxy-style TCP proxy: one-way delay with jitter, stalls and connection resets.

This kernel has no `netem`, so delay and jitter between an edge and a planner come from here: every
chunk read from one side is written to the other `delay_ms ± jitter_ms` later (never before the
chunk ahead of it, so the byte stream keeps its order, as TCP's would). `stall()` holds all traffic
until `resume()`; `reset()` aborts every open connection with a TCP RST.
"""

from __future__ import annotations

import logging
import random
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass

log = logging.getLogger(__name__)


@dataclass
class Toxics:
    """What the proxy does to traffic; change the fields while it runs."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0


class _Pipe:
    """One direction of one connection: a reader and a writer thread with a timed queue between."""

    def __init__(self, proxy: ChaosProxy, src: socket.socket, dst: socket.socket) -> None:
        self.proxy, self.src, self.dst = proxy, src, dst
        self.queue: deque[tuple[float, bytes]] = deque()
        self.cv = threading.Condition()
        self.closed = False
        self.last_due = 0.0
        for target in (self._read, self._write):
            threading.Thread(target=target, daemon=True).start()

    def _read(self) -> None:
        while True:
            try:
                data = self.src.recv(65536)
            except OSError:
                data = b""
            t = self.proxy.toxics
            due = time.monotonic() + max(0.0, t.delay_ms + self.proxy.rng.uniform(-t.jitter_ms, t.jitter_ms)) / 1e3
            with self.cv:
                self.last_due = max(self.last_due, due)
                self.queue.append((self.last_due, data))
                self.cv.notify()
            if not data:
                return

    def _write(self) -> None:
        while True:
            with self.cv:
                while not self.queue:
                    self.cv.wait()
                due, data = self.queue[0]
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            self.proxy.unstalled.wait()
            with self.cv:
                self.queue.popleft()
            try:
                if not data:
                    self.dst.shutdown(socket.SHUT_WR)
                    return
                self.dst.sendall(data)
            except OSError:
                return


class ChaosProxy:
    """Listen on `listen` (host, port) and forward every connection to `upstream` through the toxics."""

    def __init__(self, upstream: tuple[str, int], listen: tuple[str, int] = ("127.0.0.1", 0), seed: int = 0) -> None:
        self.upstream = upstream
        self.toxics = Toxics()
        self.rng = random.Random(seed)
        self.unstalled = threading.Event()
        self.unstalled.set()
        self._server = socket.create_server(listen)
        self.address: tuple[str, int] = self._server.getsockname()[:2]
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self.connections = 0
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def endpoint(self) -> str:
        """The Zenoh endpoint that reaches `upstream` through this proxy."""
        return f"tcp/{self.address[0]}:{self.address[1]}"

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._server.accept()
            except OSError:
                return
            try:
                server = socket.create_connection(self.upstream, timeout=5.0)
                server.settimeout(None)
            except OSError as exc:
                log.warning("chaos proxy: upstream %s: %s", self.upstream, exc)
                client.close()
                continue
            for s in (client, server):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._conns += [client, server]
                self.connections += 1
            _Pipe(self, client, server)
            _Pipe(self, server, client)

    def stall(self) -> None:
        """Hold all traffic (both directions, all connections) until `resume()`."""
        self.unstalled.clear()

    def resume(self) -> None:
        self.unstalled.set()

    def reset(self) -> None:
        """Abort every open connection with a RST; new connections are still accepted."""
        with self._lock:
            conns, self._conns = self._conns, []
        for s in conns:
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                s.close()
            except OSError:
                pass

    def close(self) -> None:
        self._server.close()
        self.resume()
        self.reset()

    def __enter__(self) -> ChaosProxy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
