"""`scripts/reproduce.sh small`: the one command behind every table and figure, as CI's smoke run."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.e2e  # the small grid end to end

ROOT = Path(__file__).resolve().parent.parent
METHODS = 15  # scripts/reproduce.sh: every static/dynamic method
REALTIME_METHODS = 5


def test_reproduce_small_writes_every_table_and_figure(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    one_suite = ["--suites", "goal"]  # every method, scene and figure, on one suite of the three (CI's time)
    run = subprocess.run(
        [str(ROOT / "scripts" / "reproduce.sh"), "small", str(out), *one_suite],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    scenes = {}
    for r in rows:
        scenes.setdefault(r["scene"], set()).add((r["suite"], r["method"], r["seed"]))
    assert {k: len(v) for k, v in scenes.items()} == {
        "static": METHODS,
        "dynamic": METHODS,
        "static-realtime-1373ms": REALTIME_METHODS,
    }
    assert all(r["steps"] <= 40 for r in rows)
    tables, configurations = (out / "tables.md").read_text().split("## Configurations")
    from svvla.evaluation.methods import shipped_operating_point

    default = next(line for line in configurations.splitlines() if line.startswith("| default | "))
    point = shipped_operating_point()  # `default` says which configuration it ran: the shipped gate's point
    assert f"tau={point.tau}" in default and "gate_correct=True" in default and "replan gate" in default
    for title in ("Static scenes", "Dynamic scenes", "Static scenes, real time at 20 Hz (planner ≥ 1373ms per pass)"):
        assert f"## {title}" in tables
    assert tables.count("### Table 3") == 3 and tables.count("| sv-no-replan |") == 6  # Tables 1-3, twice
    assert tables.count("### Table 4") == 2 and tables.count("| spec-decoding |") == 6  # 1, 2 and 4 twice
    for scene in scenes:
        assert (out / f"success_vs_speedup-{scene}.png").read_bytes()[:4] == b"\x89PNG"
        assert (out / f"frontier-{scene}.png").read_bytes()[:4] == b"\x89PNG"  # base-k8 and base-k64 ran
        assert any(p.name.startswith(f"episode-{scene}-") and p.suffix == ".png" for p in out.iterdir())
    assert (out / "tau_sweep-static.png").exists() and (out / "tau_sweep-dynamic.png").exists()
    # rerunning resumes: nothing new is run
    again = subprocess.run(
        [str(ROOT / "scripts" / "reproduce.sh"), "small", str(out), *one_suite, "--no-video"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert again.returncode == 0 and len((out / "results.jsonl").read_text().splitlines()) == len(rows)
    assert again.stdout.count("already in") == 3
