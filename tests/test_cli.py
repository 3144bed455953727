"""The console entry points as a user runs them: embedded default, explicit --connect, JSON report."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

from .conftest import start_server

EPISODE_KEYS = {
    "seed",
    "task",
    "success",
    "steps",
    "planner_calls",
    "verifier_calls",
    "replans",
    "planner_ms",
    "transport_ms",
    "verifier_ms",
}


def edge(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "svvla.client.cli", "--sim", "mujoco", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_embedded_default_starts_a_local_planner_and_reports(tmp_path: Path) -> None:
    report = tmp_path / "out.json"
    run = edge("--episodes", "2", "--max-steps", "25", "--seed", "7", "--report", str(report))
    assert run.returncode == 0, run.stderr
    out = run.stdout
    assert "started a local planner on tcp/127.0.0.1:" in out
    assert "UNTRAINED" in out  # no shipped checkpoint in this tree: it must say so
    data = json.loads(report.read_text())
    assert set(data) == {"config", "episodes", "summary"}
    assert data["config"]["policy"] == "sv" and data["config"]["tau"] == 0.2
    episodes = data["episodes"]
    assert [e["seed"] for e in episodes] == [7, 8]
    for e in episodes:
        assert EPISODE_KEYS <= set(e)
        assert e["steps"] == 25 and e["task"] == "pick_place"
        # every step but planning ones is verified; planning happens at start and after each replan/exhaustion
        assert e["verifier_calls"] + e["planner_calls"] == e["steps"]
        assert e["planner_ms"] > 0 and e["verifier_ms"] > 0
    assert data["summary"]["episodes"] == 2


def test_open_loop_against_a_running_server(endpoint: str, tmp_path: Path) -> None:
    proc = start_server(endpoint, "srv-cli")
    try:
        report = tmp_path / "ol.json"
        run = edge(
            "--connect",
            endpoint,
            "--policy",
            "open-loop",
            "--execute-horizon",
            "8",
            "--episodes",
            "1",
            "--max-steps",
            "30",
            "--report",
            str(report),
            "--events",
        )
        assert run.returncode == 0, run.stderr
        assert "started a local planner" not in run.stdout
        (episode,) = json.loads(report.read_text())["episodes"]
        assert episode["planner_calls"] == math.ceil(30 / 8) and episode["verifier_calls"] == 0
        events = [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]
        assert [e["step"] for e in events if e["kind"] == "chunk_received"] == [0, 8, 16, 24]
    finally:
        proc.kill()
        proc.wait()


def test_bad_arguments_fail_with_a_message() -> None:
    run = edge("--tau", "3")
    assert run.returncode == 2 and "tau" in run.stderr
    run = edge("--connect", "tcp/127.0.0.1:9", "--wait-for-planner", "1")
    assert run.returncode != 0 and "no liveliness" in run.stderr
    run = edge("--image-size", "64", "--episodes", "1")  # the local planner wants 128x128 images
    assert run.returncode != 0 and "see --image-size" in run.stderr
