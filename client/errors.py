"""Typed failures of a plan request, as the edge sees them."""

from __future__ import annotations

from svvla.protocol import ErrorCode


class PlannerException(Exception):
    """Base of every planner-call failure."""


class PlannerUnavailable(PlannerException):
    """No planner answered: none is reachable, or the one asked has gone."""


class PlannerTimeout(PlannerException):
    """A planner is there but did not answer within the timeout."""


class PlannerCancelled(PlannerException):
    """The request was cancelled before its reply arrived."""


class PlannerError(PlannerException):
    """The planner answered with a typed error reply."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(f"{code.value}: {message}")
        self.code = code
        self.message = message


class InvalidPlan(PlannerException):
    """A reply that must not reach the robot: wrong shape, dtype, non-finite, wrong version."""
