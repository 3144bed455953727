"""Pydantic v2 wire messages; each has `protocol_version` and a `kind` discriminator."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PlainSerializer, PlainValidator, TypeAdapter
from svvla.protocol.errors import ErrorCode

PROTOCOL_VERSION = 1
MAX_ID_LEN = 64
MAX_INSTRUCTION_LEN = 1024


def _as_ndarray(value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray):
        return value
    raise ValueError(f"expected a numpy array, got {type(value).__name__}")


NDArray = Annotated[np.ndarray, PlainValidator(_as_ndarray), PlainSerializer(lambda a: a, return_type=Any)]
"""A numpy array field; the codec carries it as dtype/shape/bytes, never pickled."""

Ident = Annotated[str, Field(min_length=1, max_length=MAX_ID_LEN, pattern=r"^[A-Za-z0-9_.\-]+$")]


class _Base(BaseModel):
    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True, extra="forbid")

    protocol_version: Literal[1] = PROTOCOL_VERSION


class Observation(BaseModel):
    """What the robot sees: camera images (HxWx3 uint8 by key), proprio, and the instruction."""

    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True, extra="forbid")

    images: dict[Ident, NDArray] = Field(max_length=8)
    proprio: NDArray
    instruction: str = Field(max_length=MAX_INSTRUCTION_LEN)


class PlanRequest(_Base):
    """Ask for one action chunk; `timeout_ms` is the client's remaining budget (clocks may differ)."""

    kind: Literal["plan_request"] = "plan_request"
    request_id: Ident
    observation: Observation
    timeout_ms: float | None = Field(default=None, gt=0)


class ServerTiming(BaseModel):
    """Server-side time of one reply, so the edge can separate transport from compute."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    queue_ms: float = Field(ge=0)
    inference_ms: float = Field(ge=0)
    batch_size: int = Field(default=1, ge=1)
    # a planner that decodes token by token (`ar`): its decoder passes for this chunk, the big model's
    # and a draft model's (speculative decoding); None for one that decodes a chunk in one pass (`oft`)
    target_passes: int | None = Field(default=None, ge=0)
    draft_passes: int | None = Field(default=None, ge=0)


class Plan(_Base):
    """An action chunk (K x action_dim, environment units) and the planning context feature F0."""

    kind: Literal["plan"] = "plan"
    request_id: Ident
    server_id: Ident
    model: Ident
    actions: NDArray
    context: NDArray
    server_timing: ServerTiming


class ServerInfo(_Base):
    """What a planner serves: model, chunk size, action bounds and the observation it expects."""

    kind: Literal["server_info"] = "server_info"
    model: Ident
    server_id: Ident
    chunk_size: int = Field(ge=1)
    action_dim: int = Field(ge=1)
    proprio_dim: int = Field(ge=1)
    action_low: list[float]
    action_high: list[float]
    image_shapes: dict[Ident, tuple[int, int, int]]
    context_dim: int = Field(ge=0)  # 0: a planner without a context feature F0 (its plans carry an empty one)
    trained: bool
    checkpoint: str | None = None
    device: str = "cpu"


class Cancel(_Base):
    """Withdraw a queued request (the edge replanned or the episode ended)."""

    kind: Literal["cancel"] = "cancel"
    request_id: Ident


class ErrorReply(_Base):
    """A typed refusal: what went wrong, and for which request when known."""

    kind: Literal["error"] = "error"
    code: ErrorCode
    message: str = Field(max_length=4096)
    request_id: str | None = None


Message = Annotated[
    PlanRequest | Plan | ServerInfo | Cancel | ErrorReply,
    Field(discriminator="kind"),
]
MESSAGE_ADAPTER: TypeAdapter[Message] = TypeAdapter(Message)
