"""Wire protocol of svvla: messages, codec, key expressions and Zenoh session config (torch-free)."""

from svvla.protocol import keys
from svvla.protocol.codec import decode, encode
from svvla.protocol.errors import ErrorCode, ProtocolError
from svvla.protocol.messages import (
    PROTOCOL_VERSION,
    Cancel,
    ErrorReply,
    Message,
    Observation,
    Plan,
    PlanRequest,
    ServerInfo,
    ServerTiming,
)

__all__ = [
    "PROTOCOL_VERSION",
    "Cancel",
    "ErrorCode",
    "ErrorReply",
    "Message",
    "Observation",
    "Plan",
    "PlanRequest",
    "ProtocolError",
    "ServerInfo",
    "ServerTiming",
    "decode",
    "encode",
    "keys",
]
