"""`PlannerClient`: ask a planner service for action chunks over Zenoh.

Servers are found through their liveliness tokens; each request goes to the known server with the
fewest requests in flight, and a request whose server goes away before answering is retried once on
another live server within its timeout. Failures are typed: `PlannerUnavailable` (nobody answered),
`PlannerTimeout`, `PlannerError` (a typed error reply), `PlannerCancelled`, `InvalidPlan` (a
reply that must not reach the robot).
"""

from __future__ import annotations

import itertools
import logging
import os
import threading
import time
import warnings
import weakref
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from svvla.client.errors import (
    InvalidPlan,
    PlannerCancelled,
    PlannerError,
    PlannerTimeout,
    PlannerUnavailable,
)
from svvla.client.plan_source import PlanSource, ReceivedPlan
from svvla.protocol import (
    Cancel,
    ErrorCode,
    ErrorReply,
    Observation,
    Plan,
    PlanRequest,
    ProtocolError,
    ServerInfo,
    decode,
    encode,
    keys,
)
from svvla.protocol.session import Mode, SessionConfig

log = logging.getLogger(__name__)
_ids = itertools.count()


def as_observation(obs: Observation | Mapping[str, Any]) -> Observation:
    """Accept the protocol's Observation or a plain dict (proprio cast to float32)."""
    if isinstance(obs, Observation):
        return obs
    data = dict(obs)
    if "proprio" in data:
        data["proprio"] = np.asarray(data["proprio"], dtype=np.float32)
    return Observation.model_validate(data)


def validate_plan(plan: Plan, info: ServerInfo | None) -> None:
    """Everything that must hold before an action from `plan` may reach a robot."""
    a = plan.actions
    if a.dtype != np.float32 or a.ndim != 2:
        raise InvalidPlan(f"actions must be a float32 matrix, got {a.dtype} {a.shape}")
    if info is not None and a.shape != (info.chunk_size, info.action_dim):
        raise InvalidPlan(f"actions must be {(info.chunk_size, info.action_dim)}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidPlan("actions are not finite")
    c = plan.context
    if c.dtype != np.float32 or not np.all(np.isfinite(c)):
        raise InvalidPlan(f"context must be finite float32, got {c.dtype}")
    if info is not None and c.shape[-1] != info.context_dim:
        raise InvalidPlan(f"context must end in {info.context_dim}, got {c.shape}")


class _ServerGone(PlannerUnavailable):
    """The server asked went away before answering; another one may take the request."""


def _warn_unclosed(prefix: str) -> None:
    warnings.warn(f"PlannerClient {prefix} was never closed (use close() or a with block)", ResourceWarning, 2)


class PlannerClient(PlanSource):
    """Blocking and future-based access to one model's planner servers."""

    def __init__(
        self,
        connect: Sequence[str] = (),
        *,
        model: str = "oft",
        server_id: str | None = None,
        mode: Mode | None = None,
        listen: Sequence[str] = (),
        config: str | Path | None = None,
        timeout: float = 5.0,
        session: SessionConfig | None = None,
        max_async: int = 4,
    ) -> None:
        if timeout <= 0:
            raise ValueError("timeout must be positive")
        self.model = model
        self.server_id = server_id
        self.timeout = timeout
        cfg = session or SessionConfig(
            mode=mode, connect=tuple(connect), listen=tuple(listen), config_file=Path(config) if config else None
        )
        self._session = cfg.open()
        self._lock = threading.Condition()
        self._alive: set[str] = set()
        self._outstanding: dict[str, int] = {}
        self._info: dict[str, ServerInfo] = {}
        self._tokens: dict[str, tuple[zenoh.CancellationToken, str | None]] = {}
        self._cancelled: set[str] = set()
        self._lost: set[str] = set()
        self._prefix = f"{os.getpid()}-{id(self) & 0xFFFF:x}"
        # indirect=False: zenoh calls the (short, non-blocking) handler on its own thread instead of a
        # Python thread of its making, which is not a daemon and would keep an unclosed client's process alive
        self._liveliness = self._session.liveliness().declare_subscriber(
            keys.alive_pattern(model), zenoh.handlers.Callback(self._on_liveliness, indirect=False), history=True
        )
        self._finalizer = weakref.finalize(self, _warn_unclosed, self._prefix)
        self._executor = ThreadPoolExecutor(max_workers=max_async, thread_name_prefix="svvla-plan")
        self._closed = False

    @property
    def session(self) -> zenoh.Session:
        """The client's Zenoh session, for publishing telemetry beside the plans."""
        return self._session

    # ---- discovery -----------------------------------------------------------------------------

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            _, sid = keys.parse_alive_key(str(sample.key_expr))
        except ValueError:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(sid)
            else:
                self._alive.discard(sid)
                self._info.pop(sid, None)
                lost = [(rid, token) for rid, (token, target) in self._tokens.items() if target == sid]
                self._lost.update(rid for rid, _ in lost)
                if lost:  # a hung server's requests end now, not at their timeout (off Zenoh's thread)
                    threading.Thread(target=lambda: [t.cancel() for _, t in lost], daemon=True).start()
            self._lock.notify_all()

    def servers(self) -> list[str]:
        """Ids of the servers whose liveliness tokens are up now."""
        with self._lock:
            return sorted(self._alive)

    def wait_for_server(self, timeout: float = 10.0) -> str:
        """Block until a server (the configured one, if any) is alive; returns its id."""

        def ready() -> bool:
            return self.server_id in self._alive if self.server_id else bool(self._alive)

        with self._lock:
            if not self._lock.wait_for(ready, timeout=timeout):
                what = f"planner {self.server_id!r}" if self.server_id else f"any {self.model!r} planner"
                raise PlannerUnavailable(f"no liveliness from {what} within {timeout:.1f} s")
            return self.server_id or min(self._alive)

    def wait_for_loss(self, server_id: str, timeout: float = 10.0) -> bool:
        """Block until `server_id`'s liveliness token is gone; False on timeout."""
        with self._lock:
            return self._lock.wait_for(lambda: server_id not in self._alive, timeout=timeout)

    def _pick(self, exclude: str | None = None) -> str | None:
        """The server with the fewest requests in flight (ties by id); None when there is none."""
        with self._lock:
            if self.server_id:
                return self.server_id if exclude != self.server_id else None
            candidates = self._alive - {exclude}
            if not candidates:
                return None
            return min(candidates, key=lambda s: (self._outstanding.get(s, 0), s))

    # ---- info ----------------------------------------------------------------------------------

    def info(self, server_id: str | None = None, timeout: float | None = None) -> ServerInfo:
        """The ServerInfo of `server_id` (or of the server requests would go to now)."""
        sid = server_id or self._pick()
        if sid is not None and sid in self._info:
            return self._info[sid]
        key = keys.info_key(self.model, sid or "*")
        replies = list(self._session.get(key, timeout=timeout or self.timeout))
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                message = decode(reply.ok.payload.to_bytes())
            except ProtocolError as exc:
                raise InvalidPlan(f"bad info reply: {exc}") from exc
            if isinstance(message, ServerInfo):
                with self._lock:
                    self._info[message.server_id] = message
                return message
        if replies and replies[0].err is not None:
            raise PlannerTimeout(f"info on {key}: {replies[0].err.payload.to_string()}")
        raise PlannerUnavailable(f"no planner answered info on {key}")

    # ---- planning ------------------------------------------------------------------------------

    def new_request_id(self) -> str:
        return f"{self._prefix}-{next(_ids)}"

    def plan(
        self, obs: Observation | Mapping[str, Any], *, timeout: float | None = None, request_id: str | None = None
    ) -> ReceivedPlan:
        """One chunk for `obs`; raises a `PlannerException` subclass on any failure.

        When the server asked goes away mid-request (its session closes, its liveliness token is
        withdrawn, or it answers `shutting_down`) and another server of the model is alive, the
        request is sent once more to that one, within what is left of `timeout`.
        """
        if self._closed:
            raise RuntimeError("PlannerClient is closed")
        timeout = timeout or self.timeout
        rid = request_id or self.new_request_id()
        observation = as_observation(obs)
        end = time.perf_counter() + timeout
        sid = self._pick()
        try:
            return self._attempt(observation, rid, sid, timeout)
        except _ServerGone as gone:
            retry = self._pick(exclude=sid)
            left = end - time.perf_counter()
            if sid is None or retry is None or left <= 0.0:
                raise PlannerUnavailable(str(gone)) from None
            log.warning("planner %s went away during request %s (%s); retrying on %s", sid, rid, gone, retry)
            try:
                return self._attempt(observation, rid, retry, left)
            except _ServerGone as again:
                raise PlannerUnavailable(f"{gone}; the retry on {retry} failed too: {again}") from None

    def _cameras_for(self, observation: Observation, sid: str | None) -> Observation:
        """The observation with the cameras the planner declares (`ServerInfo.image_shapes`) and no others: an
        edge renders what it has, a planner reads what it asked for (and refuses the rest)."""
        info = self._info.get(sid) if sid else next(iter(self._info.values()), None)
        if info is None or set(observation.images) <= set(info.image_shapes):
            return observation
        images = {cam: img for cam, img in observation.images.items() if cam in info.image_shapes}
        return observation.model_copy(update={"images": images})

    def _attempt(self, observation: Observation, rid: str, sid: str | None, timeout: float) -> ReceivedPlan:
        observation = self._cameras_for(observation, sid)
        key = keys.plan_key(self.model, sid or "*")
        frame = encode(PlanRequest(request_id=rid, observation=observation, timeout_ms=timeout * 1000.0))
        token = zenoh.CancellationToken()
        with self._lock:
            self._tokens[rid] = (token, sid)
            if sid:
                self._outstanding[sid] = self._outstanding.get(sid, 0) + 1
        start = time.perf_counter()
        try:
            failure: zenoh.ZError | None = None
            try:
                replies = list(
                    self._session.get(
                        key,
                        payload=frame,
                        timeout=timeout,
                        cancellation_token=token,
                        target=zenoh.QueryTarget.BEST_MATCHING,
                    )
                )
            except zenoh.ZError as exc:  # e.g. cancelled before the query went out
                replies, failure = [], exc
            rtt_ms = (time.perf_counter() - start) * 1000.0
            with self._lock:
                cancelled = rid in self._cancelled
                lost = rid in self._lost
                self._cancelled.discard(rid)
                self._lost.discard(rid)
            if cancelled:
                raise PlannerCancelled(f"request {rid} was cancelled")
            if failure is not None and not lost:
                raise PlannerUnavailable(f"query on {key} failed: {failure}")
            if not replies:  # a reply that made it before a lost token is still used
                why = "lost its liveliness while answering" if lost else "did not answer"
                raise _ServerGone(f"planner {sid or '*'} {why} on {key}")
            plan = self._read_replies(replies, key, rtt_ms, timeout)
            if plan.request_id != rid:
                raise InvalidPlan(f"reply is for request {plan.request_id!r}, not {rid!r}")
        except PlannerError as exc:
            if exc.code == ErrorCode.SHUTTING_DOWN:
                raise _ServerGone(f"planner {sid} is shutting down") from None
            raise
        finally:
            with self._lock:
                self._tokens.pop(rid, None)
                if sid:
                    self._outstanding[sid] = max(0, self._outstanding.get(sid, 1) - 1)
        info = self._info.get(plan.server_id)
        if info is None:
            info = self.info(plan.server_id)
        validate_plan(plan, info)
        return ReceivedPlan(
            request_id=plan.request_id,
            server_id=plan.server_id,
            actions=plan.actions,
            context=plan.context,
            server_timing=plan.server_timing,
            rtt_ms=rtt_ms,
        )

    def _read_replies(self, replies: list[zenoh.Reply], key: str, rtt_ms: float, timeout: float) -> Plan:
        reply = replies[0]
        if reply.ok is not None:
            try:
                message = decode(reply.ok.payload.to_bytes())
            except ProtocolError as exc:
                raise InvalidPlan(f"undecodable reply: {exc}") from exc
            if not isinstance(message, Plan):
                raise InvalidPlan(f"expected a plan, got {message.kind}")
            return message
        raw = reply.err.payload.to_bytes()
        try:
            message = decode(raw)
        except ProtocolError:
            if raw == b"Timeout" or rtt_ms >= timeout * 1000.0 * 0.95:
                raise PlannerTimeout(f"no reply on {key} within {timeout:.3f} s") from None
            raise PlannerUnavailable(f"query on {key} failed: {raw[:200]!r}") from None
        if isinstance(message, ErrorReply):
            raise PlannerError(message.code, message.message)
        raise InvalidPlan(f"unexpected error payload of kind {message.kind}")

    def plan_async(self, obs: Observation | Mapping[str, Any], *, timeout: float | None = None) -> Future:
        """`plan` in the background; the future has a `request_id` attribute for `cancel`."""
        rid = self.new_request_id()
        observation = as_observation(obs)  # fail fast, in the caller, on a malformed observation
        future = self._executor.submit(self.plan, observation, timeout=timeout, request_id=rid)
        future.request_id = rid  # type: ignore[attr-defined]
        return future

    def cancel(self, request: str | Future) -> bool:
        """Cancel an in-flight request (by id or future): the local wait ends, the server drops it.

        Returns False when the request was no longer in flight.
        """
        rid = request if isinstance(request, str) else getattr(request, "request_id", None)
        if rid is None:
            raise ValueError("cancel() takes a request id or a future from plan_async()")
        with self._lock:
            entry = self._tokens.get(rid)
            if entry is None:
                return False
            self._cancelled.add(rid)
        token, sid = entry
        if sid:
            self._session.put(keys.cancel_key(self.model, sid), encode(Cancel(request_id=rid)))
        token.cancel()
        return True

    # ---- lifetime ------------------------------------------------------------------------------

    def close(self) -> None:
        """Cancel what is in flight and close the session. A peer that hangs can make Zenoh's close
        time out; that is logged, not raised, so it cannot mask the error that led here."""
        if self._closed:
            return
        self._closed = True
        self._finalizer.detach()
        with self._lock:
            pending = list(self._tokens)
        for rid in pending:
            self.cancel(rid)
        self._executor.shutdown(wait=True)
        try:
            self._liveliness.undeclare()
            self._session.close()
        except zenoh.ZError as exc:
            log.warning("closing the planner client's Zenoh session: %s", exc)

    def __enter__(self) -> PlannerClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
