"""Frame codec: a msgpack header followed by aligned raw array buffers, decoded as zero-copy views.

Frame layout (little-endian)::

    b"SVLA" | u8 frame version | 3 reserved | u32 header length | msgpack header | pad | array bytes...

Arrays in the header are msgpack ext type 1 holding ``[dtype, shape, offset]``; ``offset``
counts from the first 64-byte-aligned position after the header, so decoding wraps the received
buffer with ``np.frombuffer`` instead of copying. Only whitelisted plain dtypes are accepted; sizes
are bounded before any allocation. No pickle.
"""

from __future__ import annotations

import struct
import threading
from typing import Any

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError
from svvla.protocol.errors import ErrorCode, ProtocolError
from svvla.protocol.messages import MESSAGE_ADAPTER, PROTOCOL_VERSION, Message

MAGIC = b"SVLA"
FRAME_VERSION = 1
_PREFIX = struct.Struct("<4sB3xI")
ALIGN = 64
ARRAY_EXT = 1

ALLOWED_DTYPES = frozenset({"|u1", "|b1", "<i4", "<i8", "<f2", "<f4", "<f8"})
MAX_FRAME_BYTES = 32 * 1024 * 1024
MAX_HEADER_BYTES = 256 * 1024
MAX_ARRAY_BYTES = 16 * 1024 * 1024
MAX_NDIM = 4
MAX_ARRAYS = 32


def _pad(n: int) -> int:
    return (-n) % ALIGN


_local = threading.local()


def _packer() -> msgpack.Packer:
    """One reusable Packer per thread (Packers are not thread-safe; building one per call is slow)."""
    packer = getattr(_local, "packer", None)
    if packer is None:
        packer = _local.packer = msgpack.Packer(use_bin_type=True, autoreset=True)
    return packer


def encode(message: BaseModel) -> bytes:
    """Serialise a protocol message to one frame."""
    pack = _packer().pack
    blobs: list[np.ndarray] = []
    offset = 0  # relative to the blob area, which starts at the first aligned byte after the header

    def default(obj: Any) -> Any:
        nonlocal offset
        if isinstance(obj, np.ndarray):
            arr = _wire_array(obj)
            blobs.append(arr)
            desc = pack([arr.dtype.str, list(arr.shape), offset])
            offset += arr.nbytes + _pad(arr.nbytes)
            return msgpack.ExtType(ARRAY_EXT, desc)
        if isinstance(obj, tuple):
            return list(obj)
        raise TypeError(f"cannot encode {type(obj).__name__}")

    header = msgpack.Packer(default=default, use_bin_type=True).pack(message.model_dump(mode="python"))
    head = _PREFIX.size + len(header)
    parts: list[bytes | memoryview] = [_PREFIX.pack(MAGIC, FRAME_VERSION, len(header)), header, b"\0" * _pad(head)]
    for arr in blobs:
        parts.append(memoryview(arr).cast("B"))
        parts.append(b"\0" * _pad(arr.nbytes))
    frame = b"".join(parts)
    if len(frame) > MAX_FRAME_BYTES:
        raise ProtocolError(ErrorCode.BAD_ARRAY, f"frame of {len(frame)} bytes exceeds {MAX_FRAME_BYTES}")
    return frame


def _wire_array(obj: np.ndarray) -> np.ndarray:
    arr = np.ascontiguousarray(obj)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    _check_array(arr.dtype.str, arr.shape)
    return arr


def _check_array(dtype: str, shape: tuple[int, ...] | list[int]) -> int:
    if dtype not in ALLOWED_DTYPES:
        raise ProtocolError(ErrorCode.BAD_ARRAY, f"dtype {dtype!r} is not allowed")
    if len(shape) > MAX_NDIM:
        raise ProtocolError(ErrorCode.BAD_ARRAY, f"{len(shape)} dimensions exceed {MAX_NDIM}")
    count = 1
    for dim in shape:
        if not isinstance(dim, int) or dim < 0:
            raise ProtocolError(ErrorCode.BAD_ARRAY, f"bad dimension {dim!r}")
        count *= dim
    nbytes = count * np.dtype(dtype).itemsize
    if nbytes > MAX_ARRAY_BYTES:
        raise ProtocolError(ErrorCode.BAD_ARRAY, f"array of {nbytes} bytes exceeds {MAX_ARRAY_BYTES}")
    return nbytes


def decode_payload(frame: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Parse a frame into its header dict with arrays as read-only views into `frame`."""
    buf = memoryview(frame)
    if buf.nbytes > MAX_FRAME_BYTES:
        raise ProtocolError(ErrorCode.BAD_FRAME, f"frame of {buf.nbytes} bytes exceeds {MAX_FRAME_BYTES}")
    if buf.nbytes < _PREFIX.size:
        raise ProtocolError(ErrorCode.BAD_FRAME, "frame shorter than its prefix")
    magic, version, header_len = _PREFIX.unpack_from(buf, 0)
    if magic != MAGIC:
        raise ProtocolError(ErrorCode.BAD_FRAME, "not an svvla frame (bad magic)")
    if version != FRAME_VERSION:
        raise ProtocolError(ErrorCode.UNSUPPORTED_VERSION, f"frame version {version} (expected {FRAME_VERSION})")
    if header_len > MAX_HEADER_BYTES or _PREFIX.size + header_len > buf.nbytes:
        raise ProtocolError(ErrorCode.BAD_FRAME, "header length out of bounds (truncated frame?)")
    readonly = buf.toreadonly()
    base = _PREFIX.size + header_len
    base += _pad(base)
    arrays = 0

    def ext_hook(code: int, data: bytes) -> Any:
        nonlocal arrays
        if code != ARRAY_EXT:
            raise ProtocolError(ErrorCode.BAD_FRAME, f"unknown msgpack ext type {code}")
        arrays += 1
        if arrays > MAX_ARRAYS:
            raise ProtocolError(ErrorCode.BAD_ARRAY, f"more than {MAX_ARRAYS} arrays")
        try:
            dtype, shape, offset = msgpack.unpackb(data, use_list=True, strict_map_key=True)
        except (ValueError, TypeError, msgpack.UnpackException) as exc:
            raise ProtocolError(ErrorCode.BAD_ARRAY, f"bad array descriptor: {exc}") from exc
        if not isinstance(dtype, str) or not isinstance(shape, list) or not isinstance(offset, int):
            raise ProtocolError(ErrorCode.BAD_ARRAY, "bad array descriptor")
        nbytes = _check_array(dtype, shape)
        if offset < 0 or base + offset + nbytes > buf.nbytes:
            raise ProtocolError(ErrorCode.BAD_ARRAY, "array bytes out of the frame (truncated frame?)")
        dt = np.dtype(dtype)
        count = nbytes // dt.itemsize
        return np.frombuffer(readonly, dtype=dt, count=count, offset=base + offset).reshape(shape)

    try:
        header = msgpack.unpackb(
            buf[_PREFIX.size : _PREFIX.size + header_len],
            ext_hook=ext_hook,
            raw=False,
            strict_map_key=True,
            max_str_len=MAX_HEADER_BYTES,
            max_bin_len=0,
            max_array_len=4096,
            max_map_len=256,
            max_ext_len=256,
        )
    except ProtocolError:
        raise
    except (ValueError, TypeError, RecursionError, msgpack.UnpackException) as exc:
        raise ProtocolError(ErrorCode.BAD_FRAME, f"corrupt msgpack header: {exc}") from exc
    if not isinstance(header, dict):
        raise ProtocolError(ErrorCode.BAD_FRAME, "header is not a map")
    return header


def decode(frame: bytes | bytearray | memoryview) -> Message:
    """Decode and validate a frame into one protocol message; raises `ProtocolError` with a code."""
    header = decode_payload(frame)
    version = header.get("protocol_version")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(
            ErrorCode.UNSUPPORTED_VERSION,
            f"protocol_version {version!r} not supported (this side speaks {PROTOCOL_VERSION})",
        )
    try:
        return MESSAGE_ADAPTER.validate_python(header)
    except ValidationError as exc:
        errors = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors(include_url=False)[:5]
        )
        raise ProtocolError(ErrorCode.INVALID_MESSAGE, errors) from exc
