"""Zenoh key expressions of the svvla protocol, in one place."""

from __future__ import annotations

import re

ROOT = "svvla"
_ID = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _check(name: str, value: str) -> str:
    if value != "*" and not _ID.match(value):
        raise ValueError(f"{name} {value!r} must match [A-Za-z0-9_.-]+")
    return value


def planner_prefix(model: str, server_id: str) -> str:
    return f"{ROOT}/planner/{_check('model', model)}/{_check('server_id', server_id)}"


def plan_key(model: str, server_id: str = "*") -> str:
    """Queryable answering `PlanRequest` with `Plan` or an error."""
    return f"{planner_prefix(model, server_id)}/plan"


def info_key(model: str, server_id: str = "*") -> str:
    """Queryable answering with `ServerInfo`."""
    return f"{planner_prefix(model, server_id)}/info"


def cancel_key(model: str, server_id: str = "*") -> str:
    """Subscriber taking `Cancel` messages."""
    return f"{planner_prefix(model, server_id)}/cancel"


def alive_key(model: str, server_id: str) -> str:
    """Liveliness token a running planner holds."""
    return f"{ROOT}/alive/planner/{_check('model', model)}/{_check('server_id', server_id)}"


def alive_pattern(model: str = "*") -> str:
    return f"{ROOT}/alive/planner/{_check('model', model)}/*"


def parse_alive_key(key: str) -> tuple[str, str]:
    """(model, server_id) from a liveliness key; ValueError if it is not one."""
    parts = key.split("/")
    if len(parts) != 5 or parts[:3] != [ROOT, "alive", "planner"]:
        raise ValueError(f"not a planner liveliness key: {key!r}")
    return parts[3], parts[4]


def edge_events_key(robot_id: str) -> str:
    """Edge telemetry: the runtime's structured event log."""
    return f"{ROOT}/edge/{_check('robot_id', robot_id)}/events"
