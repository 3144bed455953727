"""The planner service: `plan`/`info` queryables, a cancel subscriber, a liveliness token, one worker.

The `plan` callback only decodes and validates (bounded CPU work, no blocking, no Zenoh calls) and
puts the request in a bounded queue; refusals, info queries and cancels go to a receiver thread,
which answers bad requests at once with a typed `ErrorReply`, so garbage never waits behind the
model. A single worker thread gathers what is queued (up to `max_batch`, waiting at most
`max_wait_ms`) into one forward pass and replies. No Zenoh callback ever runs the model.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh
from svvla.protocol import (
    Cancel,
    ErrorCode,
    ErrorReply,
    Observation,
    Plan,
    PlanRequest,
    ProtocolError,
    ServerInfo,
    ServerTiming,
    decode,
    encode,
    keys,
)
from svvla.protocol.session import SessionConfig
from svvla.server.planner import Planner

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServiceConfig:
    """How one planner service is reachable and how it queues work."""

    server_id: str
    session: SessionConfig = field(default_factory=SessionConfig)
    max_queue: int = 64
    max_batch: int = 8
    max_wait_ms: float = 3.0

    def __post_init__(self) -> None:
        keys.alive_key("x", self.server_id)  # validates the id
        if self.max_queue < 1 or self.max_batch < 1 or self.max_wait_ms < 0:
            raise ValueError("max_queue and max_batch must be >= 1, max_wait_ms >= 0")


@dataclass
class _Pending:
    query: zenoh.Query
    request: PlanRequest
    received: float
    deadline: float | None


@dataclass
class _Refusal:
    query: zenoh.Query
    code: ErrorCode
    message: str
    request_id: str | None


@dataclass
class ServiceStats:
    """Counters a running service keeps (read by tests and logs)."""

    served: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    batches: int = 0

    def error(self, code: ErrorCode) -> None:
        self.errors[code.value] = self.errors.get(code.value, 0) + 1


def check_observation(obs: Observation, info: ServerInfo) -> None:
    """Reject an observation this planner cannot consume, with a message that says why."""
    for cam, shape in info.image_shapes.items():
        img = obs.images.get(cam)
        if img is None:
            raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"missing image {cam!r}")
        if img.dtype != np.uint8:
            raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"image {cam!r} must be uint8, got {img.dtype}")
        if img.shape != tuple(shape):
            raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"image {cam!r} must be {tuple(shape)}, got {img.shape}")
    extra = set(obs.images) - set(info.image_shapes)
    if extra:
        raise ProtocolError(ErrorCode.BAD_OBSERVATION, f"unexpected images {sorted(extra)}")
    p = obs.proprio
    if p.dtype not in (np.float32, np.float64) or p.shape != (info.proprio_dim,):
        raise ProtocolError(
            ErrorCode.BAD_OBSERVATION,
            f"proprio must be float32 of shape ({info.proprio_dim},), got {p.dtype} {p.shape}",
        )
    if not np.all(np.isfinite(p)):
        raise ProtocolError(ErrorCode.BAD_OBSERVATION, "proprio is not finite")


class PlannerService:
    """Serve one `Planner` on Zenoh until `stop()`."""

    def __init__(self, planner: Planner, config: ServiceConfig) -> None:
        self.planner = planner
        self.config = config
        spec = planner.spec()
        self.model = spec.model
        self.info = spec.server_info(config.server_id)
        self._info_frame = encode(self.info)
        self.stats = ServiceStats()
        self._queue: queue.Queue[_Pending] = queue.Queue(maxsize=config.max_queue)
        self._cancelled: set[str] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._session: zenoh.Session | None = None
        # Zenoh callbacks only append here (never block, never call Zenoh); `_receive` does the rest.
        self._inbox: queue.SimpleQueue[zenoh.Query | zenoh.Sample | _Refusal | None] = queue.SimpleQueue()
        self._entities: list = []
        self._last_batch = 0

    @property
    def plan_key(self) -> str:
        return keys.plan_key(self.model, self.config.server_id)

    def warmup(self) -> None:
        """One forward pass on a blank observation, so the first real request is not the slow one."""
        info = self.info
        blank = Observation(
            images={cam: np.zeros(shape, np.uint8) for cam, shape in info.image_shapes.items()},
            proprio=np.zeros(info.proprio_dim, np.float32),
            instruction="warm up",
        )
        self.planner.plan([blank])

    def start(self) -> None:
        """Warm up, open the session, declare everything, start the threads; the token goes up last."""
        self.warmup()
        session = self.config.session.open()
        self._session = session
        sid = self.config.server_id

        self._entities = [
            session.declare_queryable(self.plan_key, self._admit),
            session.declare_queryable(keys.info_key(self.model, sid), self._inbox.put_nowait),
            session.declare_subscriber(keys.cancel_key(self.model, sid), self._inbox.put_nowait),
        ]
        for target, name in ((self._receive, "rx"), (self._work, "worker")):
            t = threading.Thread(target=target, name=f"svvla-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        self._entities.append(session.liveliness().declare_token(keys.alive_key(self.model, sid)))
        log.info("planner %r server_id=%s serving %s", self.model, sid, self.plan_key)

    def stop(self) -> None:
        """Withdraw the liveliness token first, answer what is queued with SHUTTING_DOWN, close."""
        if self._stop.is_set():
            return
        self._stop.set()
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # already gone with the session
                log.debug("undeclare: %s", exc)
        self._inbox.put(None)
        for t in self._threads:
            t.join(timeout=5.0)
        while True:  # what arrived while stopping still hears why it will not be served
            try:
                pending = self._queue.get_nowait()
            except queue.Empty:
                break
            self._reply_error(pending.query, ErrorCode.SHUTTING_DOWN, "server is stopping", pending.request.request_id)
        while True:
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                break
            if isinstance(item, _Refusal):
                self._reply_error(item.query, item.code, item.message, item.request_id)
            elif isinstance(item, zenoh.Query):
                self._reply_error(item, ErrorCode.SHUTTING_DOWN, "server is stopping", None)
        if self._session is not None:
            self._session.close()
            self._session = None
        log.info("planner server_id=%s stopped", self.config.server_id)

    # ---- intake: the plan callback and the receiver thread ---------------------------------

    def _admit(self, query: zenoh.Query) -> None:
        """Zenoh callback for `plan`: decode, validate, enqueue. Bounded CPU work, never blocks, never
        calls Zenoh; refusals are handed to the receiver thread to answer."""
        received = time.perf_counter()
        request_id = None
        try:
            if self._stop.is_set():
                raise ProtocolError(ErrorCode.SHUTTING_DOWN, "server is stopping")
            payload = query.payload
            if payload is None:
                raise ProtocolError(ErrorCode.BAD_FRAME, "empty payload")
            message = decode(payload.to_bytes())
            if not isinstance(message, PlanRequest):
                raise ProtocolError(ErrorCode.UNSUPPORTED_KIND, f"plan takes plan_request, not {message.kind}")
            request_id = message.request_id
            check_observation(message.observation, self.info)
            deadline = received + message.timeout_ms / 1000.0 if message.timeout_ms else None
            try:
                self._queue.put_nowait(_Pending(query, message, received, deadline))
            except queue.Full:
                raise ProtocolError(ErrorCode.OVERLOADED, f"queue full ({self.config.max_queue} requests)") from None
        except ProtocolError as exc:
            self._inbox.put_nowait(_Refusal(query, exc.code, exc.message, request_id))
        except Exception as exc:  # never let a bug escape into Zenoh's thread unanswered
            log.exception("admitting a plan request failed")
            self._inbox.put_nowait(_Refusal(query, ErrorCode.INTERNAL, str(exc), request_id))

    def _receive(self) -> None:
        """Answer refusals, info queries and cancels handed over by the Zenoh callbacks."""
        while True:
            item = self._inbox.get()
            if item is None:
                return
            if isinstance(item, _Refusal):
                self._reply_error(item.query, item.code, item.message, item.request_id)
            elif isinstance(item, zenoh.Sample):
                self._on_cancel(item)
            else:  # the only queries handed over are `info` queries
                with item:
                    item.reply(keys.info_key(self.model, self.config.server_id), self._info_frame)

    def _on_cancel(self, sample: zenoh.Sample) -> None:
        try:
            message = decode(sample.payload.to_bytes())
        except ProtocolError as exc:
            log.warning("ignoring bad cancel: %s", exc)
            return
        if isinstance(message, Cancel):
            with self._lock:
                self._cancelled.add(message.request_id)
                if len(self._cancelled) > 4096:  # ids of requests already served: forget some
                    self._cancelled.pop()

    # ---- worker --------------------------------------------------------------------------------

    def _gather(self) -> list[_Pending]:
        """The next batch. Waits up to `max_wait_ms` for company only when other edges are active
        (work queued while the last pass ran, or the last pass was a batch): a lone edge never waits,
        and closed-loop edges do not fall into a convoy of alternating batches of one."""
        busy = not self._queue.empty() or self._last_batch > 1
        try:
            first = self._queue.get(timeout=0.1)
        except queue.Empty:
            self._last_batch = 0
            return []
        batch = [first]
        until = time.perf_counter() + (self.config.max_wait_ms / 1000.0 if busy else 0.0)
        while len(batch) < self.config.max_batch:
            remaining = until - time.perf_counter()
            try:
                batch.append(self._queue.get(timeout=remaining) if remaining > 0 else self._queue.get_nowait())
            except queue.Empty:
                break
        self._last_batch = len(batch)
        return batch

    def _live(self, batch: list[_Pending]) -> list[_Pending]:
        """Drop cancelled and expired requests before spending compute on them."""
        now = time.perf_counter()
        live = []
        for p in batch:
            rid = p.request.request_id
            with self._lock:
                cancelled = rid in self._cancelled
                self._cancelled.discard(rid)
            if cancelled:
                self._reply_error(p.query, ErrorCode.CANCELLED, "cancelled by the client", rid)
            elif p.deadline is not None and now > p.deadline:
                self._reply_error(p.query, ErrorCode.DEADLINE_EXCEEDED, "deadline passed while queued", rid)
            else:
                live.append(p)
        return live

    def _work(self) -> None:
        while not self._stop.is_set():
            batch = self._live(self._gather())
            if not batch:
                continue
            start = time.perf_counter()
            try:
                out = self.planner.plan([p.request.observation for p in batch])
            except Exception as exc:  # the model failed: every request in the batch hears why
                log.exception("planner failed on a batch of %d", len(batch))
                for p in batch:
                    self._reply_error(p.query, ErrorCode.INTERNAL, f"planner failed: {exc}", p.request.request_id)
                continue
            inference_ms = (time.perf_counter() - start) * 1000.0
            self.stats.batches += 1
            for i, p in enumerate(batch):
                plan = Plan(
                    request_id=p.request.request_id,
                    server_id=self.config.server_id,
                    model=self.model,
                    actions=out.actions[i],
                    context=out.contexts[i],
                    server_timing=ServerTiming(
                        queue_ms=(start - p.received) * 1000.0,
                        inference_ms=inference_ms if out.inference_ms is None else float(out.inference_ms[i]),
                        batch_size=len(batch),
                        target_passes=None if out.passes is None else int(out.passes[i, 0]),
                        draft_passes=None if out.passes is None else int(out.passes[i, 1]),
                    ),
                )
                with p.query as query:
                    query.reply(self.plan_key, encode(plan))
                self.stats.served += 1

    def _reply_error(self, query: zenoh.Query, code: ErrorCode, message: str, request_id: str | None) -> None:
        self.stats.error(code)
        log.debug("error reply %s: %s", code.value, message)
        with query:
            query.reply_err(encode(ErrorReply(code=code, message=message[:4000], request_id=request_id)))
