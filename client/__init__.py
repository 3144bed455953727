"""Edge side of svvla: the planner client, the verifier, the deviation rule, the edge runtime."""

from svvla.client.errors import (
    InvalidPlan,
    PlannerCancelled,
    PlannerError,
    PlannerException,
    PlannerTimeout,
    PlannerUnavailable,
)
from svvla.client.plan_source import PlanSource, ReceivedPlan
from svvla.client.planner_client import PlannerClient

__all__ = [
    "InvalidPlan",
    "PlanSource",
    "PlannerCancelled",
    "PlannerClient",
    "PlannerError",
    "PlannerException",
    "PlannerTimeout",
    "PlannerUnavailable",
    "ReceivedPlan",
]
