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
    tables, configurations = markdown(rows).split("## Configurations")
    table3 = [line for line in tables.splitlines() if line.startswith("| sv-gate | ")][-1]
    assert table3.startswith("| sv-gate | 0.3 | 2 | 0 | 100.0%")  # the name alone would say tau 0.2, every 1
    assert "| sv-gate | tau=0.3, verify_every=2, replan_backoff=16 |" in configurations  # what the name ran


# ---- the schema: flags, precedence and method names are derived from EdgeConfig's declarations ----


def test_every_flagged_field_has_its_flag_and_only_given_flags_count() -> None:
    import argparse

    from svvla.client.config import add_flags, explicit_settings, flagged

    parser = argparse.ArgumentParser()
    add_flags(parser)
    names = {f.name for f in flagged()}
    assert {"policy", "tau", "gate_miss", "verify_every", "execute_horizon", "relative_check"} <= names
    helps = {a.dest: a.help for a in parser._actions}
    assert all(f.metadata["doc"] in helps[f.name] for f in flagged())  # the field's own text is its help
    assert explicit_settings(parser.parse_args([])) == {}  # nothing given: the checker's defaults stand
    got = explicit_settings(parser.parse_args(["--miss-rate", "0.3", "--relative-check", "--set", "gate_miss=0.2"]))
    assert got == {"gate_miss": 0.2, "relative_check": True}  # --set wins over the flag


def test_one_precedence_rule_the_checkers_defaults_then_the_users() -> None:
    from svvla.client.config import resolve_config

    gate = {"replan_backoff": 16, "tau": 0.1, "confirm_tau": 0.2}
    assert resolve_config(gate, {}).tau == 0.1
    cfg = resolve_config(gate, {"tau": 0.3}, plan_timeout=2.0)
    assert (cfg.tau, cfg.replan_backoff, cfg.confirm_tau, cfg.plan_timeout) == (0.3, 16, 0.2, 2.0)
    with pytest.raises(ValueError, match="confirm_tau"):  # what goes together is checked on the result
        resolve_config(gate, {"replan_backoff": 0})


@pytest.mark.parametrize(
    "settings",
    [
        {},
        {"tau": 0.3},
        {"gripper_check": True, "tau": 0.5, "execute_horizon": 16},
        {"relative_check": True, "verify_every": 8, "min_replan_gap": 0},
        {"gate_miss": 0.2, "replan_backoff": 8, "replan_budget": 6, "budget_refill": 24, "confirm_tau": 0.15},
        {"min_replan_gap": 4, "replan_budget": 2, "budget_refill": 48},
    ],
)
def test_a_configs_name_parts_spell_it_and_parse_back(settings: dict) -> None:
    """Names are written from the schema and read by the grammar built from the same schema."""
    from dataclasses import asdict

    from svvla.client.config import spell_parts

    base = method_named("sv-gate")
    name = "sv-gate" + spell_parts(settings, asdict(base.edge))
    assert asdict(method_named(name).edge) == {**asdict(base.edge), **settings}
    assert spell_parts({}, asdict(base.edge)) == ""


def test_a_gate_operating_point_is_an_edge_config_fragment_named_by_the_same_parts() -> None:
    from svvla.client.gate import OperatingPoint

    op = OperatingPoint(tau=0.1, confirm_tau=0.2)
    assert op.method() == "sv-gate-correct-tau0.1-confirm0.2"
    assert {k: getattr(method_named(op.method()).edge, k) for k in op.edge_settings()} == op.edge_settings()
    assert OperatingPoint(tau="0.1", confirm_tau="0.2") == op  # typed from text (add-gate --operating-point)
    assert OperatingPoint(tau=0.1, confirm_tau=0.2, confirm_reset=False, budget_after=0) == op  # retired, off
    with pytest.raises(ValueError, match="no longer has"):
        OperatingPoint(tau=0.1, confirm_reset=True)
    with pytest.raises(ValueError, match="not EdgeConfig fields"):
        OperatingPoint(tau=0.1, quick=2)


def test_default_is_what_svvla_edge_runs() -> None:
    from svvla.evaluation.methods import edge_default, shipped_operating_point

    default = method_named("default")
    assert default.name == "default" and default.edge == method_named(edge_default()).edge
    assert edge_default() == shipped_operating_point().method()
