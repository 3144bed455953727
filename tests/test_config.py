"""One method schema: EdgeConfig fields set by name (`--set key=value`) from both CLIs and in method names."""

from __future__ import annotations

from dataclasses import fields

import pytest
from svvla.client.config import SETTABLE, EdgeConfig, parse_settings
from svvla.evaluation.methods import method_named, with_settings


def test_every_edge_config_field_but_the_timeout_is_settable() -> None:
    assert set(SETTABLE) == {f.name for f in fields(EdgeConfig)} - {"plan_timeout"}


def test_values_are_typed_by_the_field() -> None:
    got = parse_settings(["gate_miss=0.2", "replan-backoff=8", "relative_check=true", "execute_horizon=none"])
    assert got == {"gate_miss": 0.2, "replan_backoff": 8, "relative_check": True, "execute_horizon": None}
    assert parse_settings(["execute_horizon=16", "policy=open-loop"]) == {"execute_horizon": 16, "policy": "open-loop"}
    for bad in (["nope=1"], ["tau"], ["verify_every=often"], ["relative_check=maybe"]):
        with pytest.raises(ValueError, match="--set"):
            parse_settings(bad)


def test_a_method_with_settings_is_named_for_them_and_validated() -> None:
    m = with_settings(method_named("sv-gate"), {"gate_miss": 0.2, "replan_backoff": 8})
    assert m.name == "sv-gate[gate_miss=0.2,replan_backoff=8]"
    cfg = m.edge_config(5.0)
    assert (cfg.gate_miss, cfg.replan_backoff, cfg.tau) == (0.2, 8, 0.2)
    assert method_named(m.name).edge_config(5.0) == cfg  # result rows name it; the name gives it back
    assert with_settings(method_named("base-k8"), {}) is method_named("base-k8")
    with pytest.raises(ValueError):
        with_settings(method_named("sv"), {"replan_backoff": 100})  # past the chunk: EdgeConfig refuses


def test_tables_read_the_config_rows_ran_with_not_the_name() -> None:
    from dataclasses import asdict

    from svvla.evaluation.tables import markdown

    ran = asdict(with_settings(method_named("sv-gate"), {"tau": 0.3, "verify_every": 2}).edge_config(5.0))
    rows = [
        {
            "scene": "static",
            "suite": "goal",
            "method": "sv-gate",
            "seed": s,
            "success": True,
            "steps": 40,
            "planner_calls": 3,
            "verifier_calls": 20,
            "config": ran,
        }
        for s in range(3)
    ]
    table3 = [line for line in markdown(rows).splitlines() if line.startswith("| sv-gate | ")][-1]
    assert table3.startswith("| sv-gate | 0.3 | 2 | 0 | 100.0%")  # the name alone would say tau 0.2, every 1
