"""Typed protocol errors: every bad message maps to one `ErrorCode` that travels in an `ErrorReply`."""

from __future__ import annotations

from enum import Enum


class ErrorCode(str, Enum):
    """Why a request was refused; stable strings on the wire."""

    BAD_FRAME = "bad_frame"  # not an svvla frame: random bytes, truncated, corrupt msgpack
    UNSUPPORTED_VERSION = "unsupported_version"  # protocol_version the peer does not speak
    BAD_ARRAY = "bad_array"  # dtype outside the whitelist, too many dims, too large, out of bounds
    INVALID_MESSAGE = "invalid_message"  # schema violation: missing or mistyped field
    UNSUPPORTED_KIND = "unsupported_kind"  # a valid message of the wrong kind for this endpoint
    BAD_OBSERVATION = "bad_observation"  # observation does not match the planner's ServerInfo
    OVERLOADED = "overloaded"  # request queue full
    DEADLINE_EXCEEDED = "deadline_exceeded"  # the request's budget ran out before it was served
    CANCELLED = "cancelled"  # the client cancelled it
    SHUTTING_DOWN = "shutting_down"  # the server is stopping
    INTERNAL = "internal"  # the planner itself failed


class ProtocolError(Exception):
    """A message that cannot be accepted, with the code to answer it with."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(f"{code.value}: {message}")
        self.code = code
        self.message = message
