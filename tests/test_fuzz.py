"""Fuzz the real `svvla-planner-server` process: thousands of random and mutated messages at its key
expressions. Each plan query gets exactly one reply, a typed error or (for a mutation that is still
valid) a plan; nothing crashes the server; its memory stays flat; good requests interleaved with the
garbage are all answered with the plan they get on a quiet server.
"""

from __future__ import annotations

import collections
import struct
import time

import msgpack
import numpy as np
import pytest
from svvla.protocol import (
    ErrorCode,
    ErrorReply,
    Observation,
    Plan,
    PlanRequest,
    decode,
    encode,
    keys,
)
from svvla.protocol.codec import ARRAY_EXT
from svvla.protocol.session import SessionConfig

from .test_two_process import observation

pytestmark = pytest.mark.process  # a planner server process under hostile frames

N_MESSAGES = 3000
GOOD_EVERY = 50


def rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def random_msgpack(rng: np.random.Generator, depth: int = 0) -> object:
    choice = int(rng.integers(0, 9 if depth < 3 else 6))
    if choice == 0:
        return int(rng.integers(-(2**40), 2**40))
    if choice == 1:
        return float(rng.standard_normal())
    if choice == 2:
        return rng.bytes(int(rng.integers(0, 64)))
    if choice == 3:
        return ["kind", "request_id", "observation", "images", "proprio", "plan_request"][int(rng.integers(0, 6))]
    if choice == 4:
        return None
    if choice == 5:
        return msgpack.ExtType(
            ARRAY_EXT,
            msgpack.packb(
                [
                    str(rng.choice(["<f4", "|u1", "<f8", "O", "<c8"])),
                    [int(rng.integers(-5, 1 << 20))],
                    int(rng.integers(-9, 99)),
                ]
            ),
        )
    if choice == 6:
        return [random_msgpack(rng, depth + 1) for _ in range(int(rng.integers(0, 5)))]
    keys_ = ["protocol_version", "kind", "request_id", "observation", "images", "proprio", "instruction", "timeout_ms"]
    return {str(rng.choice(keys_)): random_msgpack(rng, depth + 1) for _ in range(int(rng.integers(0, 6)))}


def mutate(rng: np.random.Generator, good: bytes) -> bytes:
    """A random or mutated frame (some mutations leave it valid: the server may then plan)."""
    kind = int(rng.integers(0, 6))
    (hlen,) = struct.unpack_from("<I", good, 8)
    if kind == 0:
        return rng.bytes(int(rng.integers(0, 2048)))
    if kind == 1:  # flip bytes in the preamble and header
        out = bytearray(good)
        for _ in range(int(rng.integers(1, 8))):
            out[int(rng.integers(0, 12 + hlen))] = int(rng.integers(0, 256))
        return bytes(out)
    if kind == 2:
        return good[: int(rng.integers(0, len(good)))]
    if kind == 3:  # a well-formed preamble around a random msgpack header
        body = msgpack.packb(random_msgpack(rng), use_bin_type=True)
        return struct.pack("<4sB3xI", b"SVLA", 1, len(body)) + body + rng.bytes(int(rng.integers(0, 256)))
    if kind == 4:  # a header length that lies
        return good[:8] + struct.pack("<I", int(rng.integers(0, 2**32))) + good[12:]
    out = bytearray(good)  # flip bytes anywhere (mostly array data: often still a valid request)
    for _ in range(int(rng.integers(1, 32))):
        out[int(rng.integers(0, len(out)))] = int(rng.integers(0, 256))
    return bytes(out)


def test_fuzzed_messages_get_typed_errors_and_good_requests_still_get_their_plans(server_process) -> None:
    proc, endpoint, sid = server_process
    session = SessionConfig(connect=(endpoint,)).open()
    rng = np.random.default_rng(0)
    plan_key = keys.plan_key("oft", sid)
    targets = [plan_key, keys.plan_key("oft", "*"), keys.info_key("oft", sid)]
    good_obs = Observation.model_validate(observation(1))
    good = encode(PlanRequest(request_id="good", observation=good_obs))
    try:
        reference = None
        deadline = time.monotonic() + 90
        while reference is None and time.monotonic() < deadline:  # the server is still starting up
            replies = list(session.get(plan_key, payload=good, timeout=1.0))
            if replies and replies[0].ok is not None:
                reference = decode(replies[0].ok.payload.to_bytes())
            time.sleep(0.1)
        assert isinstance(reference, Plan), "server never answered a good request"

        outcomes: collections.Counter[str] = collections.Counter()
        rss_start = None
        for i in range(N_MESSAGES):
            if i == N_MESSAGES // 5:
                rss_start = rss_kib(proc.pid)  # after the allocator has settled
            if i % GOOD_EVERY == 0:
                rid = f"good-{i}"
                frame = encode(PlanRequest(request_id=rid, observation=good_obs))
                (reply,) = list(session.get(plan_key, payload=frame, timeout=10.0))
                plan = decode(reply.ok.payload.to_bytes())
                assert isinstance(plan, Plan) and plan.request_id == rid
                np.testing.assert_array_equal(plan.actions, reference.actions)
                outcomes["good answered"] += 1
                continue
            payload = mutate(rng, good)
            if rng.random() < 0.1:  # cancels are fire-and-forget: the server must just survive them
                session.put(keys.cancel_key("oft", sid), payload)
                outcomes["cancel put"] += 1
                continue
            key = targets[int(rng.integers(0, len(targets)))]
            replies = list(session.get(key, payload=payload, timeout=10.0))
            assert len(replies) == 1, f"message {i} on {key}: {len(replies)} replies"
            reply = replies[0]
            if reply.ok is not None:
                message = decode(reply.ok.payload.to_bytes())
                assert message.kind in ("plan", "server_info")
                outcomes[f"ok {message.kind}"] += 1
            else:
                message = decode(reply.err.payload.to_bytes())
                assert isinstance(message, ErrorReply) and isinstance(message.code, ErrorCode)
                outcomes[f"error {message.code.value}"] += 1
        assert proc.poll() is None, "the server died"
        grown = rss_kib(proc.pid) - (rss_start or 0)
        print(f"\nfuzz outcomes: {dict(sorted(outcomes.items()))}; server RSS grew {grown} KiB over the last 80%")
        assert grown < 32 * 1024, f"server memory grew by {grown} KiB"
        assert outcomes["good answered"] == N_MESSAGES // GOOD_EVERY
        assert sum(v for k, v in outcomes.items() if k.startswith("error")) > N_MESSAGES // 3
    finally:
        session.close()
