"""Rerun recordings (`svvla[viz]`): a real episode written and read back, frames dropped rather than
waited for, the live server on loopback, and the CLI's one-line errors."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from svvla.checkpoints import checkpoint_root
from svvla.client.cli import main as edge_main
from svvla.client.gate import TorchGate
from svvla.client.local_planner import free_tcp_port
from svvla.client.recording import (
    EpisodeRecorder,
    RecordingUnavailable,
    RerunServer,
    StepFrame,
    parse_bind,
    read_entity,
    recording_summary,
)

pytestmark = pytest.mark.e2e  # episodes recorded through the CLI and a Rerun worker

pytest.importorskip("rerun", reason="the test environment installs svvla[viz]")


EDGE = (sys.executable, "-m", "svvla.client.cli")  # `svvla-edge`, without relying on PATH
SVVLA = (sys.executable, "-m", "svvla.cli")


def _run(*args: str, env: dict[str, str] | None = None, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    full = {**os.environ, "MUJOCO_GL": "egl", **(env or {})}
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=full)


@pytest.mark.parametrize("checker", ["verifier", "verifier-gate"])
def test_an_edge_episode_recording_holds_its_cameras_actions_and_the_reported_e_t(tmp_path: Path, checker: str) -> None:
    """The shipped verifier (E_t against tau, a'_t beside a_t) and the shipped replan gate (its replan
    probability against its calibrated threshold) through the real server and edge processes."""
    rrd, report = tmp_path / "ep.rrd", tmp_path / "report.json"
    done = _run(
        *(*EDGE, "--sim", "mujoco", "--suite", "spatial", "--episodes", "1", "--max-steps", "30"),
        *("--seed", "20000", "--rerun", str(rrd), "--report", str(report), "--rerun-jpeg-quality", "60"),
        *("--verifier", str(checkpoint_root() / checker)),
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"Rerun recording written: {rrd}" in done.stdout
    episode = json.loads(report.read_text())["episodes"][0]
    steps = episode["steps"]
    assert steps == 30
    rows = dict(recording_summary(rrd))
    for entity in ("/camera/agentview", "/camera/wrist", "/proprio", "/action/executed", "/world/gripper"):
        assert rows[entity] == steps, entity
    # the score and its threshold exactly on the steps the episode checked, with the values its report gives
    score, threshold = ("E_t", "tau") if checker == "verifier" else ("replan_probability", "threshold")
    e_t = read_entity(rrd, f"check/{score}")
    assert [r["step"] for r in e_t] == episode["verify_steps"] and 0 < len(e_t) <= episode["verifier_calls"]
    assert [r["Scalars:scalars"][0] for r in e_t] == pytest.approx(episode["deviations"], abs=1e-5)
    thresholds = {r["Scalars:scalars"][0] for r in read_entity(rrd, f"check/{threshold}")}
    if checker == "verifier":
        assert thresholds == {0.2}
        referenced = [r["step"] for r in read_entity(rrd, "action/reference") if r["step"] is not None]
        assert referenced == episode["verify_steps"]  # (the static row names the series' lines)
    else:  # one calibrated threshold; a correcting gate's estimate of a fresh plan's action on every pass
        assert len(thresholds) == 1 and 0 < next(iter(thresholds)) < 1
        corrects = TorchGate.load(checkpoint_root() / checker).corrects
        assert rows.get("/action/reference", 0) == (episode["verifier_calls"] if corrects else 0)
    # a planned path per chunk received, a chunk_received event with the planner's times for each call
    assert rows["/world/planned_path"] == episode["planner_calls"]
    texts = [r["TextLog:text"][0] for r in read_entity(rrd, "events")]
    received = [t for t in texts if t.startswith("chunk_received")]
    assert len(received) == episode["planner_calls"] and all("inference_ms=" in t for t in received)
    assert sum(t.startswith("deviation_replan") for t in texts) == episode["replans"]
    result = read_entity(rrd, "episode/result")[0]["TextDocument:text"][0]
    assert f"- steps: {steps}" in result and "- frames dropped: 0" in result
    # the cameras are JPEG at the quality asked for: far smaller than the raw frames
    assert rrd.stat().st_size < steps * 2 * 128 * 128 * 3 / 4

    summary = _run(*SVVLA, "view", "--summary", str(rrd))
    assert summary.returncode == 0 and f"/check/{score}" in summary.stdout and f"{steps} rows" in summary.stdout


def _frame(step: int) -> StepFrame:
    image = np.full((32, 32, 3), step % 255, np.uint8)
    action = np.zeros(7, np.float32)
    return StepFrame(step, step * 0.05, {"agentview": image}, np.zeros(8, np.float32), action, score=0.1, threshold=0.2)


def test_a_stalled_recorder_drops_and_counts_frames_and_never_blocks_the_caller(tmp_path: Path) -> None:
    rec = EpisodeRecorder(path=tmp_path / "ep.rrd", one_file=True, max_pending=4)
    rec.begin({"suite": "spatial", "seed": 1})
    os.kill(rec.process.pid, signal.SIGSTOP)  # the consumer is stuck (a slow disk, a viewer that stopped reading)
    try:
        kept: list[bool] = []
        caller = threading.Thread(target=lambda: kept.extend(rec.frame(_frame(t)) for t in range(40)))
        start = time.perf_counter()
        caller.start()
        caller.join(10.0)
        assert not caller.is_alive(), "frame() blocked on a stalled consumer"
        assert time.perf_counter() - start < 5.0
        # four frames wait in the queue; everything after is dropped and counted
        assert kept == [True] * 4 + [False] * 36 and rec.dropped == 36
        rec.event({"kind": "hold", "step": 39})  # events and the end are never dropped
    finally:
        os.kill(rec.process.pid, signal.SIGCONT)
    rec.end({"steps": 40}, wait=True)
    assert rec.frame(_frame(40))  # the queue drained: frames are taken again
    rec.close()
    cameras = read_entity(tmp_path / "ep.rrd", "camera/agentview")
    assert [r["step"] for r in cameras] == [0, 1, 2, 3]
    for r in cameras:  # the image each step gave (a flat grey of its step number), through JPEG
        image = np.asarray(Image.open(io.BytesIO(bytes(r["EncodedImage:blob"][0]))))
        assert image.shape == (32, 32, 3) and np.abs(image.astype(int) - r["step"]).max() <= 2
    assert [r["TextLog:text"][0] for r in read_entity(tmp_path / "ep.rrd", "events")] == ["hold"]
    result = read_entity(tmp_path / "ep.rrd", "episode/result")[0]["TextDocument:text"][0]
    assert "- frames dropped: 36" in result and rec.failed is None


def test_a_recorder_whose_process_dies_stops_recording_and_never_holds_the_edge(tmp_path: Path) -> None:
    rec = EpisodeRecorder(path=tmp_path / "ep.rrd", one_file=True, max_pending=8)
    rec.begin({"suite": "spatial", "seed": 1})
    os.kill(rec.process.pid, signal.SIGKILL)
    rec.process.join(10.0)
    start = time.perf_counter()
    kept = [rec.frame(_frame(t)) for t in range(100)]
    rec.end({"steps": 100}, wait=True)  # noticed: no waiting for a recording nobody writes
    rec.begin({"suite": "spatial", "seed": 2})
    rec.end({"steps": 0})
    rec.close()
    assert time.perf_counter() - start < 5.0
    assert sum(kept) <= 8 and rec.dropped == 100 - sum(kept)
    assert rec.failed is not None and "exited" in rec.failed


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp{,6} writes them) listening on `port`."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(table):
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            address, state = fields[1], fields[3]
            if state == "0A" and int(address.rsplit(":", 1)[1], 16) == port:
                found.append(address.rsplit(":", 1)[0])
    return found


@pytest.mark.skipif(not os.path.exists("/proc/net/tcp"), reason="reads listening sockets from /proc/net/tcp")
def test_the_live_server_listens_on_loopback_only_unless_told_otherwise() -> None:
    assert parse_bind("9876") == ("127.0.0.1", 9876)
    with pytest.raises(ValueError, match="HOST:PORT"):
        parse_bind("localhost:http")
    port = free_tcp_port()
    server = RerunServer(str(port))
    try:
        assert server.url == f"rerun+http://127.0.0.1:{port}/proxy"
        assert _listening(port) == ["0100007F"]  # 127.0.0.1, and nothing on 0.0.0.0 or ::
        with pytest.raises(RecordingUnavailable, match="choose another with --rerun-bind"):
            RerunServer(f"127.0.0.1:{port}")  # taken: said before a child is started
        # an episode streams to it; the recorder finishes without error and drops nothing
        rec = EpisodeRecorder(url=server.url)
        rec.begin({"suite": "spatial", "seed": 1})
        for t in range(10):
            assert rec.frame(_frame(t))
        rec.end({"steps": 10}, wait=True)
        rec.close()
        assert rec.dropped == 0 and rec.failed is None and server.process.poll() is None
    finally:
        server.close()
    assert _listening(port) == []


def test_the_edge_refuses_bad_recording_flags_in_one_line_before_starting_a_planner(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cases = {
        ("--rerun", str(tmp_path / "ep.mp4")): "want a FILE.rrd",
        ("--rerun-bind", "127.0.0.1:9000"): "give --rerun-serve too",
        ("--rerun", str(tmp_path / "a.rrd"), "--rerun-serve"): "pick one",
        ("--rerun", str(tmp_path / "a.rrd"), "--rerun-jpeg-quality", "0"): "1..100",
    }
    for flags, message in cases.items():
        assert edge_main(["--sim", "mujoco", *flags]) == 2
        out, err = capsys.readouterr()
        assert message in err and len(err.strip().splitlines()) == 1, (flags, err)
        assert "planner" not in out and not list(tmp_path.iterdir()), (flags, out)


def test_without_the_viz_extra_recording_says_what_to_install(tmp_path: Path) -> None:
    hidden = tmp_path / "no_rerun"
    hidden.mkdir()
    (hidden / "rerun.py").write_text("raise ImportError('rerun-sdk is not installed')\n")
    env = {"PYTHONPATH": os.pathsep.join([str(hidden), os.environ.get("PYTHONPATH", "")])}
    done = _run(*EDGE, "--rerun", str(tmp_path / "a.rrd"), env=env, timeout=60)
    assert done.returncode == 2 and "pip install 'svvla[viz]'" in done.stderr
    view = _run(*SVVLA, "view", "--summary", str(tmp_path / "a.rrd"), env=env, timeout=60)
    assert view.returncode == 2
    (tmp_path / "a.rrd").write_bytes(b"")
    view = _run(*SVVLA, "view", "--summary", str(tmp_path / "a.rrd"), env=env, timeout=60)
    assert view.returncode == 2 and "pip install 'svvla[viz]'" in view.stderr
