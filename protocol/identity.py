"""Which planner a checker was trained for (`PlannerIdentity`), and whether a server serves that one.

A verifier or replan gate learns from one planner's F0 and chunks; against another planner's its
decisions mean nothing. Trainers record the identity of the planner they learnt from (model name and
the weights' sha256 a server reports in `ServerInfo.checkpoint`), and the edge compares it with the
identity of the server it is connected to.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from typing import Any, Protocol

_WEIGHTS = re.compile(r"weights sha256 ([0-9a-f]{8,64})")
_HEX = re.compile(r"[0-9a-f]{8,64}")


class Describes(Protocol):
    """What names a planner: a server's `ServerInfo`, or a planner's own `PlannerSpec`."""

    model: str
    checkpoint: str | None
    trained: bool


@dataclass(frozen=True)
class PlannerIdentity:
    """A planner's model name and weights: the sha256 (or its prefix) of its weights where the server
    reports one, else its checkpoint text; None for an untrained (freshly initialised) planner."""

    model: str
    weights: str | None

    @classmethod
    def from_parts(cls, model: str, checkpoint: str | None, trained: bool = True) -> PlannerIdentity:
        if not trained or checkpoint is None:
            return cls(model, None)
        found = _WEIGHTS.search(checkpoint)
        return cls(model, found.group(1) if found else checkpoint)

    @classmethod
    def of(cls, info: Describes) -> PlannerIdentity:
        """The identity of what a server serves (its `ServerInfo`), or of a planner (its `PlannerSpec`)."""
        return cls.from_parts(info.model, info.checkpoint, info.trained)

    def matches(self, other: PlannerIdentity) -> bool:
        """Same model and weights (a sha256 prefix matches the full digest it begins)."""
        if self.model != other.model or (self.weights is None) != (other.weights is None):
            return False
        if self.weights is None or other.weights is None:
            return True
        if _HEX.fullmatch(self.weights) and _HEX.fullmatch(other.weights):
            n = min(len(self.weights), len(other.weights))
            return self.weights[:n] == other.weights[:n]
        return self.weights == other.weights

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> PlannerIdentity:
        return cls(model=str(data["model"]), weights=None if data.get("weights") is None else str(data["weights"]))

    def __str__(self) -> str:
        return f"{self.model} ({'untrained' if self.weights is None else f'weights sha256 {self.weights[:16]}'})"
