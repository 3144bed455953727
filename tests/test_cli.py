"""The console entry points as a user runs them: embedded default, explicit --connect, JSON report."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from svvla.checkpoints import default_planner_checkpoint
from svvla.client import PlannerClient
from svvla.client.local_planner import free_tcp_port
from svvla.protocol import keys
from svvla.protocol.session import SessionConfig

from .conftest import start_server

pytestmark = pytest.mark.e2e  # svvla-edge and svvla as subprocesses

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
    if default_planner_checkpoint() is None:
        assert "UNTRAINED" in out  # no shipped checkpoint in this tree: it must say so
    else:  # the shipped models: named, and nothing claims to be untrained
        assert str(default_planner_checkpoint()) in out and "UNTRAINED" not in out and "untrained" not in out
    data = json.loads(report.read_text())
    assert set(data) == {"config", "episodes", "summary"}
    assert data["config"]["policy"] is None and data["config"]["tau"] is None  # no --policy nor --tau given
    assert data["config"]["edge"]["policy"] == "sv"  # what ran
    ran = data["config"]["edge"]
    if default_planner_checkpoint() is not None:  # what ran: the shipped correcting gate's defaults
        from svvla.client.gate import GATE_CORRECT_MIN
        from svvla.evaluation.methods import edge_default, method_named, shipped_operating_point

        point = shipped_operating_point()  # the shipped gate's own, from its folder
        assert (ran["replan_backoff"], ran["gate_correct"], ran["correct_min"]) == (
            point.replan_backoff,
            True,
            GATE_CORRECT_MIN,
        )
        assert (ran["tau"], ran["gate_miss"]) == (point.tau, point.gate_miss)
        assert (ran["replan_budget"], ran["budget_refill"]) == (point.replan_budget, point.budget_refill)
        assert f"tau {point.tau:g}, miss rate {point.gate_miss:g}" in out

        assert dataclasses.asdict(method_named(edge_default()).edge_config(ran["plan_timeout"])) == ran
    else:  # an untrained verifier: the paper's tau
        assert ran["tau"] == 0.2
    episodes = data["episodes"]
    assert [e["seed"] for e in episodes] == [7, 8]
    for e in episodes:
        assert EPISODE_KEYS <= set(e)
        assert e["steps"] <= 25 and e["suite"] == "spatial" and e["task"] in ("left", "right", "near", "far")
        # every step is verified except those that start a chunk without a check (the first one, and
        # after a chunk ran out); a deviation step is verified, then replanned
        assert e["verifier_calls"] + e["planner_calls"] - e["replans"] == e["steps"]
        assert e["planner_ms"] > 0 and e["verifier_ms"] > 0
    assert data["summary"]["episodes"] == 2


def test_open_loop_against_a_running_server_publishes_events(endpoint: str, tmp_path: Path) -> None:
    proc = start_server(endpoint, "srv-cli")
    monitor = f"tcp/127.0.0.1:{free_tcp_port()}"  # a telemetry monitor the edge connects to directly
    watcher = SessionConfig(listen=(monitor,)).open()
    published: list[dict] = []
    watcher.declare_subscriber(
        keys.edge_events_key("robot-7"), lambda sample: published.append(json.loads(sample.payload.to_string()))
    )
    try:
        report = tmp_path / "ol.json"
        run = edge(
            "--connect",
            endpoint,
            "--connect",
            monitor,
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
            "--robot-id",
            "robot-7",
        )
        assert run.returncode == 0, run.stderr
        assert "started a local planner" not in run.stdout
        (episode,) = json.loads(report.read_text())["episodes"]
        assert episode["planner_calls"] == math.ceil(30 / 8) and episode["verifier_calls"] == 0
        printed = [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]
        assert [e["step"] for e in printed if e["kind"] == "chunk_received"] == [0, 8, 16, 24]
        deadline = time.monotonic() + 5
        while len(published) < len(printed):
            assert time.monotonic() < deadline, f"{len(published)} of {len(printed)} events published"
            time.sleep(0.01)
        assert published == printed  # the same event log, over Zenoh, in order
    finally:
        watcher.close()
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def shared_server() -> Iterator[str]:
    """One planner server for the refusals that need a planner to be refused against."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = start_server(endpoint, "srv-refusals")
    yield endpoint
    proc.kill()
    proc.wait()


def _refused(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    """`svvla-edge ARGS` in this process: exit status 2 and one line on stderr, no traceback; the line."""
    from svvla.client.cli import main

    try:
        status = main(["--sim", "mujoco", *args])
    except SystemExit as exc:  # argparse's own refusals
        status = exc.code
    err = capsys.readouterr().err
    assert status == 2, err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize(
    ("args", "said"),
    [
        (["--tau", "3"], "tau"),
        (["--suite", "juggle"], "invalid choice"),
        (["--suite", "spatial", "--task", "juggle"], "no task 'juggle'"),
        (["--connect", "not-an-endpoint"], "tcp/HOST:PORT"),
        (["--set", "nope=1"], "--set 'nope=1'"),
        (["--set", "confirm_tau=0.2"], "needs replan_backoff"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--prefetch"], "--prefetch needs --realtime"),
        (["--model", "pi0"], "no 'pi0' planner given"),
        (["--planner", "checkpoints/planner", "--connect", "tcp/127.0.0.1:1"], "does not go with --connect"),
    ],
)
def test_bad_flags_are_refused_in_one_line_before_any_planner_starts(
    args: list[str], said: str, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _refused(capsys, *args)
    assert said in err
    assert "started a local planner" not in capsys.readouterr().out


def test_refusals_that_need_the_planner_are_said_against_it(
    shared_server: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert "no liveliness" in _refused(capsys, "--connect", "tcp/127.0.0.1:9", "--wait-for-planner", "1")
    at = ("--connect", shared_server, "--episodes", "1", "--max-steps", "5")
    assert "see --image-size" in _refused(capsys, *at, "--image-size", "64")  # the planner wants 128x128 images
    for flag in ("--relative-check", "--gripper-check"):  # a replan gate (the default) has no a'_t for them
        assert "replan gate" in _refused(capsys, *at, flag)
    assert "not an exported planner" in _refused(capsys, "--planner", str(tmp_path))
    if importlib.util.find_spec("imageio_ffmpeg") is None:  # refused before any episode runs, not at its end
        err = _refused(capsys, *at, "--video", str(tmp_path / "episode.mp4"))
        assert "needs imageio-ffmpeg" in err and ".gif" in err


def test_interrupted_run_keeps_finished_episodes_and_stops_its_local_planner(tmp_path: Path) -> None:
    report = tmp_path / "partial.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "svvla.client.cli", "--episodes", "500", "--max-steps", "5", "--report", str(report)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    deadline = time.monotonic() + 120
    while not (report.exists() and len(json.loads(report.read_text())["episodes"]) >= 2):
        assert time.monotonic() < deadline and proc.poll() is None, "no episode finished"
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, out
    assert "interrupted:" in out and "stopped: served" in out  # the local planner was shut down too
    data = json.loads(report.read_text())  # complete JSON, never half-written
    assert 2 <= len(data["episodes"]) < 500
    assert data["summary"]["episodes"] == len(data["episodes"])


def test_server_refuses_a_listen_endpoint_in_use(endpoint: str) -> None:
    first = start_server(endpoint, "srv-a")
    try:
        with PlannerClient(connect=[endpoint], timeout=5.0) as client:
            client.wait_for_server(timeout=90.0)
        second = start_server(endpoint, "srv-b")
        out, _ = second.communicate(timeout=60)
        assert second.returncode == 2 and b"Address already in use" in out
    finally:
        first.kill()
        first.wait()
