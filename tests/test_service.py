"""Planner service in-process on real Zenoh loopback: bad input gets typed errors, good input still works."""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Iterator

import msgpack
import numpy as np
import pytest
import torch
import zenoh
from svvla.client import InvalidPlan, PlannerClient
from svvla.protocol import (
    Cancel,
    ErrorCode,
    ErrorReply,
    Observation,
    Plan,
    PlanRequest,
    ServerInfo,
    ServerTiming,
    decode,
    encode,
    keys,
)
from svvla.protocol.codec import ARRAY_EXT
from svvla.protocol.session import SessionConfig
from svvla.server.oft import OFTConfig, OFTModel, OFTPlanner
from svvla.server.service import PlannerService, ServiceConfig

TINY = OFTConfig(image_size=32, grid=2, stem_channels=(8,), width=32, depth=2, heads=2, chunk_size=8, num_queries=4)


@pytest.fixture
def service(endpoint: str) -> Iterator[tuple[PlannerService, zenoh.Session]]:
    planner = OFTPlanner.fresh(TINY, seed=3)
    svc = PlannerService(planner, ServiceConfig(server_id="svc", session=SessionConfig(listen=(endpoint,))))
    svc.start()
    querier = SessionConfig(connect=(endpoint,)).open()
    yield svc, querier
    querier.close()
    svc.stop()


def good_observation(rng: np.random.Generator) -> Observation:
    return Observation(
        images={cam: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for cam in ("agentview", "wrist")},
        proprio=rng.standard_normal(8).astype(np.float32),
        instruction="put the red cube on the white plate",
    )


def ask(session: zenoh.Session, payload: bytes, key: str = keys.plan_key("oft", "svc")) -> object:
    replies = list(session.get(key, payload=payload, timeout=5.0))
    assert len(replies) == 1, "every request gets exactly one reply"
    reply = replies[0]
    return decode(reply.ok.payload.to_bytes() if reply.ok is not None else reply.err.payload.to_bytes())


def _frame_with_header(header_obj: dict) -> bytes:
    body = msgpack.packb(header_obj, use_bin_type=True)
    return struct.pack("<4sB3xI", b"SVLA", 1, len(body)) + body


def bad_requests(rng: np.random.Generator) -> list[tuple[str, bytes, ErrorCode]]:
    obs = good_observation(rng)
    float_images = obs.model_copy(update={"images": {k: v.astype(np.float32) for k, v in obs.images.items()}})
    small = obs.model_copy(update={"images": {k: v[:16] for k, v in obs.images.items()}})
    proprio64 = obs.model_copy(update={"proprio": np.zeros(9, np.float32)})
    nan_proprio = obs.model_copy(update={"proprio": np.full(8, np.nan, np.float32)})
    good = encode(PlanRequest(request_id="g", observation=obs))
    header = decode_header(good)
    oversized = dict(header)
    oversized["observation"] = dict(header["observation"])
    oversized["observation"]["proprio"] = msgpack.ExtType(ARRAY_EXT, msgpack.packb(["<f4", [1 << 24], 0]))
    missing = {k: v for k, v in header.items() if k != "observation"}
    return [
        ("wrong dtype", encode(PlanRequest(request_id="a", observation=float_images)), ErrorCode.BAD_OBSERVATION),
        ("wrong shape", encode(PlanRequest(request_id="b", observation=small)), ErrorCode.BAD_OBSERVATION),
        ("wrong proprio", encode(PlanRequest(request_id="c", observation=proprio64)), ErrorCode.BAD_OBSERVATION),
        ("nan proprio", encode(PlanRequest(request_id="d", observation=nan_proprio)), ErrorCode.BAD_OBSERVATION),
        ("oversized array", _frame_with_header(oversized), ErrorCode.BAD_ARRAY),
        ("missing field", _frame_with_header(missing), ErrorCode.INVALID_MESSAGE),
        ("wrong version", _frame_with_header({**missing, "protocol_version": 7}), ErrorCode.UNSUPPORTED_VERSION),
        ("random bytes", rng.bytes(300), ErrorCode.BAD_FRAME),
        ("truncated msgpack", good[:40], ErrorCode.BAD_FRAME),
        ("empty", b"", ErrorCode.BAD_FRAME),
        ("wrong kind", encode(Cancel(request_id="e")), ErrorCode.UNSUPPORTED_KIND),
    ]


def decode_header(frame: bytes) -> dict:
    """The header with array descriptors kept as ext objects (to rebuild frames by hand)."""
    (length,) = struct.unpack_from("<I", frame, 8)
    return msgpack.unpackb(frame[12 : 12 + length], raw=False)


def test_bad_input_gets_typed_errors_and_the_server_keeps_serving(service) -> None:
    svc, session = service
    rng = np.random.default_rng(0)
    for name, payload, code in bad_requests(rng):
        reply = ask(session, payload)
        assert isinstance(reply, ErrorReply), name
        assert reply.code == code, f"{name}: {reply.code} {reply.message}"
        assert reply.message
    obs = good_observation(rng)
    plan = ask(session, encode(PlanRequest(request_id="ok-1", observation=obs)))
    assert isinstance(plan, Plan)
    expected = svc.planner.plan([obs])
    np.testing.assert_allclose(plan.actions, expected.actions[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(plan.context, expected.contexts[0], rtol=1e-5, atol=1e-6)
    assert plan.request_id == "ok-1" and plan.server_id == "svc"
    assert plan.server_timing.inference_ms > 0
    assert sum(svc.stats.errors.values()) == len(bad_requests(rng))
    assert svc.stats.served == 1


def test_info_reports_model_shapes_and_bounds(service) -> None:
    _, session = service
    info = ask(session, b"", key=keys.info_key("oft", "svc"))
    assert isinstance(info, ServerInfo)
    assert (info.chunk_size, info.action_dim, info.context_dim) == (8, 7, 32)
    assert info.image_shapes == {"agentview": (32, 32, 3), "wrist": (32, 32, 3)}
    assert info.action_low == [-1.0] * 7 and info.action_high == [1.0] * 7
    assert info.trained is False


class GatedPlanner(OFTPlanner):
    """The real planner, but each batch waits for the test to open the gate."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.gate = threading.Event()
        self.entered = threading.Event()
        self.batches: list[list[str]] = []

    def plan(self, observations):
        self.entered.set()
        assert self.gate.wait(10), "test never opened the gate"
        self.batches.append([o.instruction for o in observations])
        return super().plan(observations)


def test_expired_and_cancelled_requests_are_not_computed(endpoint: str) -> None:
    torch.manual_seed(0)
    planner = GatedPlanner(OFTModel(TINY))
    planner.gate.set()  # let the warm-up pass
    svc = PlannerService(
        planner, ServiceConfig(server_id="svc", session=SessionConfig(listen=(endpoint,)), max_batch=1)
    )
    svc.start()
    planner.gate.clear()
    planner.entered.clear()
    planner.batches.clear()
    session = SessionConfig(connect=(endpoint,)).open()
    rng = np.random.default_rng(1)
    key = keys.plan_key("oft", "svc")

    def request(rid: str, instruction: str, timeout_ms: float | None = None):
        obs = good_observation(rng).model_copy(update={"instruction": instruction})
        return session.get(
            key, timeout=10.0, payload=encode(PlanRequest(request_id=rid, observation=obs, timeout_ms=timeout_ms))
        )

    try:
        busy = request("busy", "first")
        assert planner.entered.wait(5)  # the worker is inside plan(); what follows must queue
        late = request("late", "expired", timeout_ms=1.0)
        gone = request("gone", "cancelled")
        session.put(keys.cancel_key("oft", "svc"), encode(Cancel(request_id="gone")))
        kept = request("kept", "kept")
        deadline = time.monotonic() + 5
        while svc._queue.qsize() < 3 or "gone" not in svc._cancelled:
            assert time.monotonic() < deadline, "requests never reached the queue"
            time.sleep(0.005)
        planner.gate.set()
        results = {}
        for name, handler in (("busy", busy), ("late", late), ("gone", gone), ("kept", kept)):
            (reply,) = list(handler)
            results[name] = decode(reply.ok.payload.to_bytes() if reply.ok else reply.err.payload.to_bytes())
        assert isinstance(results["busy"], Plan) and isinstance(results["kept"], Plan)
        assert results["late"].code == ErrorCode.DEADLINE_EXCEEDED
        assert results["gone"].code == ErrorCode.CANCELLED
        assert planner.batches == [["first"], ["kept"]]  # the dropped ones never reached the model
    finally:
        planner.gate.set()
        session.close()
        svc.stop()


def test_full_queue_answers_overloaded(endpoint: str) -> None:
    torch.manual_seed(0)
    planner = GatedPlanner(OFTModel(TINY))
    planner.gate.set()
    svc = PlannerService(
        planner, ServiceConfig(server_id="svc", session=SessionConfig(listen=(endpoint,)), max_queue=2, max_batch=1)
    )
    svc.start()
    planner.gate.clear()
    planner.entered.clear()
    session = SessionConfig(connect=(endpoint,)).open()
    rng = np.random.default_rng(2)
    try:
        handlers = [
            session.get(
                keys.plan_key("oft", "svc"),
                timeout=10.0,
                payload=encode(PlanRequest(request_id=f"q{i}", observation=good_observation(rng))),
            )
            for i in range(1)
        ]
        assert planner.entered.wait(5)
        handlers += [
            session.get(
                keys.plan_key("oft", "svc"),
                timeout=10.0,
                payload=encode(PlanRequest(request_id=f"q{i}", observation=good_observation(rng))),
            )
            for i in range(1, 5)
        ]
        deadline = time.monotonic() + 5
        while svc.stats.errors.get("overloaded", 0) < 2:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        planner.gate.set()
        kinds = []
        for h in handlers:
            (reply,) = list(h)
            msg = decode(reply.ok.payload.to_bytes() if reply.ok else reply.err.payload.to_bytes())
            kinds.append(msg.kind if isinstance(msg, Plan) else msg.code.value)
        assert kinds.count("plan") == 3 and kinds.count("overloaded") == 2
    finally:
        planner.gate.set()
        session.close()
        svc.stop()


class BrokenPlanner(OFTPlanner):
    """Returns NaN actions: the kind of reply an edge must never execute."""

    def plan(self, observations):
        out = super().plan(observations)
        out.actions[:, 3, 2] = np.nan
        return out


def test_client_refuses_a_non_finite_plan(endpoint: str) -> None:
    torch.manual_seed(0)
    svc = PlannerService(
        BrokenPlanner(OFTModel(TINY)), ServiceConfig(server_id="nan", session=SessionConfig(listen=(endpoint,)))
    )
    svc.start()
    try:
        with PlannerClient(connect=[endpoint], timeout=5.0) as client:
            client.wait_for_server(10)
            with pytest.raises(InvalidPlan, match="not finite"):
                client.plan(good_observation(np.random.default_rng(0)))
    finally:
        svc.stop()


def test_concurrent_requests_share_one_forward_pass_and_keep_their_own_timing(endpoint: str) -> None:
    torch.manual_seed(0)
    planner = GatedPlanner(OFTModel(TINY))
    planner.gate.set()
    svc = PlannerService(
        planner, ServiceConfig(server_id="svc", session=SessionConfig(listen=(endpoint,)), max_batch=4)
    )
    svc.start()
    planner.gate.clear()
    planner.entered.clear()
    planner.batches.clear()
    session = SessionConfig(connect=(endpoint,)).open()
    rng = np.random.default_rng(2)
    key = keys.plan_key("oft", "svc")
    observations = {f"r{i}": good_observation(rng).model_copy(update={"instruction": f"task {i}"}) for i in range(6)}

    def request(rid: str):
        payload = encode(PlanRequest(request_id=rid, observation=observations[rid]))
        return session.get(key, timeout=10.0, payload=payload)

    try:
        first = request("r0")
        assert planner.entered.wait(5)
        rest = {rid: request(rid) for rid in ("r1", "r2", "r3", "r4", "r5")}
        deadline = time.monotonic() + 5
        while svc._queue.qsize() < 5:
            assert time.monotonic() < deadline, "requests never reached the queue"
            time.sleep(0.005)
        planner.gate.set()
        plans = {"r0": decode(next(iter(first)).ok.payload.to_bytes())}
        for rid, handler in rest.items():
            plans[rid] = decode(next(iter(handler)).ok.payload.to_bytes())
        # one pass alone, then the five queued ones in passes of at most max_batch, in arrival order
        assert planner.batches == [["task 0"], ["task 1", "task 2", "task 3", "task 4"], ["task 5"]]
        sizes = {rid: p.server_timing.batch_size for rid, p in plans.items()}
        assert sizes == {"r0": 1, "r1": 4, "r2": 4, "r3": 4, "r4": 4, "r5": 1}
        assert all(p.request_id == rid for rid, p in plans.items())
        # each reply says how long it itself waited: the queued ones waited for the gated pass
        assert plans["r0"].server_timing.queue_ms < plans["r1"].server_timing.queue_ms
        # batched results are the results each observation gets on its own
        alone = OFTPlanner.plan(planner, [observations["r3"]])
        np.testing.assert_allclose(plans["r3"].actions, alone.actions[0], atol=1e-4)
    finally:
        planner.gate.set()
        session.close()
        svc.stop()


def test_padded_planner_really_takes_its_latency_and_plans_the_same() -> None:
    from svvla.server.padded import PaddedPlanner

    inner = OFTPlanner.fresh(TINY, seed=4)
    padded = PaddedPlanner(inner, min_latency_ms=80.0)
    obs = [good_observation(np.random.default_rng(3))]
    start = time.perf_counter()
    out = padded.plan(obs)
    assert time.perf_counter() - start >= 0.08
    np.testing.assert_array_equal(out.actions, inner.plan(obs).actions)
    assert padded.spec() == inner.spec()
    with pytest.raises(ValueError):
        PaddedPlanner(inner, -1.0)


def test_client_refuses_replies_that_must_not_reach_the_robot(endpoint: str) -> None:
    """A server that answers wrong things: every reply is refused before an action leaves the client."""
    spec = OFTPlanner.fresh(TINY, seed=0)
    info = PlannerService(spec, ServiceConfig(server_id="odd")).info
    k, d = info.chunk_size, info.action_dim

    def plan(rid: str, actions: np.ndarray, context: np.ndarray | None = None) -> bytes:
        ctx = np.zeros(info.context_dim, np.float32) if context is None else context
        timing = ServerTiming(queue_ms=0.0, inference_ms=1.0)
        return encode(
            Plan(request_id=rid, server_id="odd", model="oft", actions=actions, context=ctx, server_timing=timing)
        )

    def other_version(frame: bytes) -> bytes:
        marker = msgpack.packb("protocol_version") + msgpack.packb(1)
        assert marker in frame
        return frame.replace(marker, msgpack.packb("protocol_version") + msgpack.packb(2), 1)

    good = np.zeros((k, d), np.float32)
    cases = {
        "wrong version": (lambda rid: other_version(plan(rid, good)), "undecodable"),
        "wrong shape": (lambda rid: plan(rid, np.zeros((k - 1, d), np.float32)), "must be"),
        "float64": (lambda rid: plan(rid, good.astype(np.float64)), "float32"),
        "inf": (lambda rid: plan(rid, np.full((k, d), np.inf, np.float32)), "not finite"),
        "bad context": (lambda rid: plan(rid, good, np.zeros(info.context_dim + 1, np.float32)), "context"),
        "other request": (lambda rid: plan("someone-else", good), "reply is for request"),
        "not a plan": (lambda rid: encode(info), "expected a plan"),
    }
    current: list[str] = []
    server = SessionConfig(listen=(endpoint,)).open()

    def answer_plan(query: zenoh.Query) -> None:
        rid = decode(query.payload.to_bytes()).request_id
        query.reply(query.key_expr, cases[current[0]][0](rid))

    entities = [
        server.declare_queryable(keys.plan_key("oft", "odd"), answer_plan),
        server.declare_queryable(keys.info_key("oft", "odd"), lambda q: q.reply(q.key_expr, encode(info))),
        server.liveliness().declare_token(keys.alive_key("oft", "odd")),
    ]
    try:
        with PlannerClient(connect=[endpoint], timeout=5.0) as client:
            client.wait_for_server(10)
            for name, (_, why) in cases.items():
                current[:] = [name]
                with pytest.raises(InvalidPlan, match=why):
                    client.plan(good_observation(np.random.default_rng(0)))
    finally:
        for e in entities:
            e.undeclare()
        server.close()
