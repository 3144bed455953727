"""Codec: every message type round-trips, arrays decode as zero-copy read-only views, bad frames fail typed."""

from __future__ import annotations

import struct

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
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
)
from svvla.protocol.codec import ARRAY_EXT, MAX_ARRAY_BYTES, decode_payload

ids = st.from_regex(r"[A-Za-z0-9_.\-]{1,20}", fullmatch=True)
floats = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, width=32)
images = hnp.arrays(np.uint8, st.tuples(st.integers(1, 16), st.integers(1, 16), st.just(3)))
vectors = hnp.arrays(np.float32, st.integers(1, 16), elements=floats)


@st.composite
def observations(draw: st.DrawFn) -> Observation:
    keys = draw(st.lists(ids, min_size=1, max_size=3, unique=True))
    return Observation(
        images={k: draw(images) for k in keys}, proprio=draw(vectors), instruction=draw(st.text(max_size=50))
    )


timings = st.builds(
    ServerTiming, queue_ms=st.floats(0, 1e4), inference_ms=st.floats(0, 1e4), batch_size=st.integers(1, 64)
)
messages = st.one_of(
    st.builds(PlanRequest, request_id=ids, observation=observations(), timeout_ms=st.none() | st.floats(0.1, 1e5)),
    st.builds(
        Plan,
        request_id=ids,
        server_id=ids,
        model=ids,
        actions=hnp.arrays(np.float32, st.tuples(st.integers(1, 64), st.just(7)), elements=floats),
        context=vectors,
        server_timing=timings,
    ),
    st.builds(
        ServerInfo,
        model=ids,
        server_id=ids,
        chunk_size=st.integers(1, 128),
        action_dim=st.integers(1, 14),
        proprio_dim=st.integers(1, 16),
        action_low=st.lists(floats, max_size=7),
        action_high=st.lists(floats, max_size=7),
        image_shapes=st.dictionaries(ids, st.tuples(st.integers(1, 512), st.integers(1, 512), st.just(3)), max_size=3),
        context_dim=st.integers(1, 1024),
        trained=st.booleans(),
        checkpoint=st.none() | st.text(max_size=30),
    ),
    st.builds(Cancel, request_id=ids),
    st.builds(
        ErrorReply, code=st.sampled_from(list(ErrorCode)), message=st.text(max_size=100), request_id=st.none() | ids
    ),
)


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))  # type: ignore[arg-type]
    return a == b


@settings(max_examples=150, deadline=None)
@given(messages)
def test_every_message_round_trips(message) -> None:
    decoded = decode(encode(message))
    assert type(decoded) is type(message)
    assert _same(decoded.model_dump(), message.model_dump())


def _request() -> PlanRequest:
    obs = Observation(
        images={"agentview": np.arange(128 * 128 * 3, dtype=np.uint32).astype(np.uint8).reshape(128, 128, 3)},
        proprio=np.linspace(0, 1, 8, dtype=np.float32),
        instruction="pick",
    )
    return PlanRequest(request_id="r1", observation=obs)


def test_decode_is_zero_copy_and_read_only() -> None:
    frame = encode(_request())
    decoded = decode(frame)
    img = decoded.observation.images["agentview"]
    raw = np.frombuffer(frame, np.uint8)
    assert np.shares_memory(img, raw)
    assert np.shares_memory(decoded.observation.proprio, raw)
    assert not img.flags.writeable
    assert img.ctypes.data % 64 == raw.ctypes.data % 64  # blobs sit on 64-byte boundaries of the frame
    with pytest.raises(ValueError):
        img[0, 0, 0] = 1


def test_big_endian_and_non_contiguous_arrays_are_normalised() -> None:
    actions = np.arange(64 * 7, dtype=">f4").reshape(7, 64).T  # big-endian and transposed
    plan = Plan(
        request_id="p",
        server_id="s",
        model="m",
        actions=actions,
        context=np.ones(4, np.float32),
        server_timing=ServerTiming(queue_ms=0, inference_ms=1),
    )
    out = decode(encode(plan))
    assert out.actions.dtype == np.dtype("<f4")
    np.testing.assert_array_equal(out.actions, actions.astype(np.float32))


def _frame(header: dict | bytes, blob: bytes = b"") -> bytes:
    body = header if isinstance(header, bytes) else msgpack.packb(header, use_bin_type=True)
    head = struct.pack("<4sB3xI", b"SVLA", 1, len(body)) + body
    return head + b"\0" * ((-len(head)) % 64) + blob


def _array_ext(dtype: str, shape: list[int], offset: int = 0) -> msgpack.ExtType:
    return msgpack.ExtType(ARRAY_EXT, msgpack.packb([dtype, shape, offset]))


@pytest.mark.parametrize(
    ("frame", "code"),
    [
        (b"", ErrorCode.BAD_FRAME),
        (b"\x93\x01\x02\x03 not an svvla frame at all", ErrorCode.BAD_FRAME),
        (_frame({"kind": "cancel"})[:10], ErrorCode.BAD_FRAME),
        (_frame(msgpack.packb({"kind": "cancel", "request_id": "x"})[:-4]), ErrorCode.BAD_FRAME),
        (_frame({"protocol_version": 99, "kind": "cancel", "request_id": "x"}), ErrorCode.UNSUPPORTED_VERSION),
        (_frame({"protocol_version": 1, "kind": "cancel"}), ErrorCode.INVALID_MESSAGE),
        (_frame({"protocol_version": 1, "kind": "teleport", "request_id": "x"}), ErrorCode.INVALID_MESSAGE),
        (_frame(msgpack.packb({"a": _array_ext("|O", [1])})), ErrorCode.BAD_ARRAY),
        (_frame(msgpack.packb({"a": _array_ext("<c8", [1])})), ErrorCode.BAD_ARRAY),
        (_frame(msgpack.packb({"a": _array_ext("<f4", [1, 1, 1, 1, 1])})), ErrorCode.BAD_ARRAY),
        (_frame(msgpack.packb({"a": _array_ext("<f4", [MAX_ARRAY_BYTES, 2])})), ErrorCode.BAD_ARRAY),
        (_frame(msgpack.packb({"a": _array_ext("<f4", [16])}), b"\0" * 32), ErrorCode.BAD_ARRAY),  # truncated blob
        (_frame(msgpack.packb({"a": _array_ext("<f4", [-4])})), ErrorCode.BAD_ARRAY),
        (_frame(msgpack.packb({"a": msgpack.ExtType(7, b"zz")})), ErrorCode.BAD_FRAME),
        (_frame(msgpack.packb([1, 2, 3])), ErrorCode.BAD_FRAME),
    ],
)
def test_bad_frames_raise_typed_errors(frame: bytes, code: ErrorCode) -> None:
    with pytest.raises(ProtocolError) as info:
        decode(frame)
    assert info.value.code == code


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2048))
def test_random_bytes_never_escape_as_untyped_errors(data: bytes) -> None:
    try:
        decode(data)
    except ProtocolError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_mutated_frames_fail_typed_or_decode(data: st.DataObject) -> None:
    frame = bytearray(encode(_request()))
    for _ in range(data.draw(st.integers(1, 8))):
        frame[data.draw(st.integers(0, 200))] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(frame)))
    try:
        decode(bytes(frame[:cut]))
    except ProtocolError:
        pass


def test_encode_refuses_object_arrays() -> None:
    with pytest.raises(ProtocolError) as info:
        encode(
            Plan(
                request_id="p",
                server_id="s",
                model="m",
                actions=np.array([object()]),
                context=np.ones(1, np.float32),
                server_timing=ServerTiming(queue_ms=0, inference_ms=0),
            )
        )
    assert info.value.code == ErrorCode.BAD_ARRAY


def test_header_is_plain_msgpack() -> None:
    """Any msgpack library can read the header; arrays are the only extension."""
    header = decode_payload(encode(Cancel(request_id="abc")))
    assert header == {"protocol_version": 1, "kind": "cancel", "request_id": "abc"}


def test_the_protocol_doc_names_every_message_kind() -> None:
    """An independent client must not have to guess the `kind` tags."""
    from pathlib import Path

    from svvla.protocol import messages

    kinds = {
        cls.__name__: cls.model_fields["kind"].default
        for cls in vars(messages).values()
        if isinstance(cls, type) and issubclass(cls, messages.BaseModel) and "kind" in getattr(cls, "model_fields", {})
    }
    assert len(kinds) >= 5
    doc = (Path(__file__).resolve().parent.parent / "docs" / "protocol.md").read_text()
    for name, kind in kinds.items():
        assert f"| `{name}` | `{kind}` |" in doc, name


def test_action_normalisation_round_trips_and_clips() -> None:
    from svvla.protocol.actions import normalize, unnormalize

    low, high = np.array([-0.5, 0.0, 1.0]), np.array([0.5, 2.0, 1.0])  # the last dimension never moves
    a = np.array([[0.25, 1.5, 1.0], [-0.5, 0.0, 1.0]])
    x = normalize(a, low, high)
    np.testing.assert_allclose(x[:, :2], [[0.5, 0.5], [-1.0, -1.0]])
    assert np.all(np.isfinite(x)) and np.all(np.abs(x) <= 1.0)
    np.testing.assert_allclose(unnormalize(x, low, high)[:, :2], a[:, :2], atol=1e-6)
    assert unnormalize(np.array([[3.0, -3.0, 0.0]]), low, high).tolist() == [[0.5, 0.0, 1.0]]  # clipped first
    assert unnormalize(x.astype(np.float32), low.astype(np.float32), high.astype(np.float32)).dtype == np.float32
