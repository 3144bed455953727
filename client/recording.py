"""Episodes recorded for the Rerun viewer (the `svvla[viz]` extra), to `.rrd` files or live.

One Rerun recording per episode, on the control-step timeline `step` and the episode's wall time
`wall`: both cameras (JPEG), proprio, the executed action, the planned a_t, the verifier's a'_t,
E_t (or the gate's replan probability) and its threshold, each chunk's planned end-effector path
beside the gripper's actual path in 3-D, and the runtime's events as text.

The control loop only hands over: `EpisodeRecorder.frame` copies the step into a slot of a
shared-memory ring (`client/shm_channel.py`) and returns; a worker process compresses and logs. When
the worker falls behind, frames are dropped and counted (`dropped`), never waited for; room is kept
for the episode's start, events and end.
"""

from __future__ import annotations

import io
import logging
import multiprocessing as mp
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from svvla.client.shm_channel import RingReceiver, RingSender

log = logging.getLogger(__name__)

VIZ_HINT = "recording for the Rerun viewer needs the viz extra: pip install 'svvla[viz]' (it brings rerun-sdk)"
DEFAULT_BIND = "127.0.0.1:9876"
APPLICATION_ID = "svvla"
BATCH_FRAMES = 8  # frames logged together (one columnar send per entity)
BATCH_WAIT_S = 0.2  # and no later than this after the last frame came, for a live viewer
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


class RecordingUnavailable(RuntimeError):
    """Rerun is not installed, or its server could not start."""


def require_rerun() -> ModuleType:
    """The `rerun` module, or a `RecordingUnavailable` that says what to install."""
    try:
        import rerun
    except ImportError:
        raise RecordingUnavailable(VIZ_HINT) from None
    return rerun


@dataclass(frozen=True)
class StepFrame:
    """What one control step saw and did (actions in the environment's units)."""

    step: int
    wall_s: float
    images: dict[str, np.ndarray]
    proprio: np.ndarray
    executed: np.ndarray
    planned: np.ndarray | None = None  # the chunk's a_t (None: holding, no chunk)
    reference: np.ndarray | None = None  # the verifier's a'_t, where it was computed this step
    score: float | None = None  # E_t (a gate: P(replan)) where this step was checked
    threshold: float | None = None  # what the score was judged against
    score_name: str = "E_t"  # "E_t" (a verifier's deviation) or "replan_probability" (a replan gate)
    new_chunk: np.ndarray | None = None  # a chunk's actions from this step on, on its first step


def parse_bind(text: str) -> tuple[str, int]:
    """`HOST:PORT` (or `PORT`, on loopback) -> (host, port), with a clear error."""
    host, sep, port = text.rpartition(":")
    host = host if sep else "127.0.0.1"
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--rerun-bind {text!r}: want HOST:PORT, e.g. {DEFAULT_BIND}") from None
    if not 0 < number < 65536 or not host:
        raise ValueError(f"--rerun-bind {text!r}: want HOST:PORT with a port in 1..65535")
    return host.strip("[]"), number


def _rerun_cli() -> list[str]:
    """The `rerun` binary that came with the installed rerun-sdk: run directly, not through its Python
    wrapper, whose child would outlive a terminated wrapper (and keep the port)."""
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if binary.is_file():
            return [str(binary)]
    except ImportError:
        pass
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    return [exe] if exe else [sys.executable, "-m", "rerun_cli"]


class RerunServer:
    """The Rerun message proxy (`rerun --serve-grpc`) in a child process, bound where told (loopback by
    default): the edge streams to it, viewers connect to it (`rerun --connect URL`)."""

    def __init__(self, bind: str = DEFAULT_BIND, memory_limit: str = "1GiB", start_timeout: float = 20.0) -> None:
        require_rerun()
        self.host, self.port = parse_bind(bind)
        self._check_free()
        cmd = [*_rerun_cli(), "--serve-grpc", "--bind", self.host, "--port", str(self.port)]
        self._log = tempfile.TemporaryFile()  # (a pipe nobody reads could fill and stall the server)
        self.process = subprocess.Popen(
            [*cmd, "--server-memory-limit", memory_limit],
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=self._log,
            start_new_session=True,  # its own process group: close() ends it and anything it starts
        )
        deadline = time.monotonic() + start_timeout
        while not self._listening():
            if self.process.poll() is not None:
                self._log.seek(0)
                err = self._log.read().decode(errors="replace").strip()
                raise RecordingUnavailable(f"the Rerun server on {self.host}:{self.port} did not start: {err}")
            if time.monotonic() > deadline:
                self.close()
                raise RecordingUnavailable(
                    f"the Rerun server on {self.host}:{self.port} did not listen within {start_timeout:.0f} s"
                )
            time.sleep(0.05)

    def _check_free(self) -> None:
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            try:
                probe.bind((self.host, self.port))
            except OSError as exc:
                raise RecordingUnavailable(
                    f"cannot serve Rerun on {self.host}:{self.port}: {exc.strerror}; choose another with --rerun-bind"
                ) from None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        connect = "127.0.0.1" if host in ("0.0.0.0", "[::]") else host
        return f"rerun+http://{connect}:{self.port}/proxy"

    def _listening(self) -> bool:
        connect = "127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host
        try:
            with socket.create_connection((connect, self.port), timeout=0.2):
                return True
        except OSError:
            return False

    def close(self) -> None:
        """Stop the server (its whole process group) and wait for it."""
        if self.process.poll() is None:
            self._signal(signal.SIGTERM)
            try:
                self.process.wait(5.0)
            except subprocess.TimeoutExpired:
                self._signal(signal.SIGKILL)
                self.process.wait()
        self._log.close()

    def _signal(self, sig: signal.Signals) -> None:
        try:
            if hasattr(os, "killpg"):
                os.killpg(self.process.pid, sig)
            else:
                self.process.send_signal(sig)
        except ProcessLookupError:
            pass


class EpisodeRecorder:
    """Record each episode the edge runs: to `path` (`.rrd`; with several episodes, one file each,
    `NAME-<suite>-<seed>.rrd` beside it) or streamed to `url` (a `RerunServer`'s).

    The logging runs in a child process (spawned, so it shares neither the GIL nor the control
    loop's threads): building Rerun's messages and compressing the cameras is Python work that, on a
    thread, would hold the GIL for milliseconds a step and stall the control loop. Frames travel
    through a shared-memory ring (`client/shm_channel.py`) with room for `max_pending`; beyond that
    they are dropped and counted."""

    def __init__(
        self,
        path: Path | None = None,
        url: str | None = None,
        jpeg_quality: int = 75,
        max_pending: int = 64,
        position_scale: float | None = None,
        one_file: bool = False,
    ) -> None:
        """`position_scale`: metres per unit of the action's position delta (the chunk's planned path is
        drawn from it; None: no path). `one_file`: `path` is exactly the file (one episode)."""
        require_rerun()
        if (path is None) == (url is None):
            raise ValueError("record to a path or to a url, one of them")
        if not 1 <= jpeg_quality <= 100:
            raise ValueError("jpeg_quality must lie in 1..100")
        self.path, self.url, self.one_file = path, url, one_file
        self.dropped = 0  # frames not recorded because the worker was behind
        self.written: list[Path] = []
        self.failed: str | None = None  # the last error the worker reported (it goes on after one)
        self._episodes = 0
        self._next: Path | None = None
        self.events_dropped = 0  # events and ends not recorded because the ring was full
        self._acks: dict[int, str | None] = {}
        self._stopped = False  # the worker died: nothing more is sent
        ctx = mp.get_context("spawn")
        self._channel = RingSender(ctx, max_frames=max_pending)
        self._done = ctx.Queue()  # (episode number, error or None) as each episode's end is written
        settings = {"jpeg_quality": jpeg_quality, "position_scale": position_scale, "url": url}
        self.process = ctx.Process(
            target=_worker_main, args=(self._channel.receiver(), self._done, settings), name="svvla-rerun"
        )
        self.process.daemon = True
        self.process.start()

    def record_next_to(self, path: Path) -> None:
        """Write the next episode begun to exactly `path` (`svvla eval` names each episode's file)."""
        self._next = path

    # ---- called by the control loop (cheap, never blocks) --------------------------------------

    def begin(self, meta: dict[str, Any]) -> None:
        """A new episode: `meta` has its suite, task, seed, instruction (and anything else to show)."""
        self._episodes += 1
        if not self._worker_alive():
            return
        name = f"{meta.get('suite') or 'episode'}-{meta.get('seed', self._episodes)}"
        target = None
        if self.path is not None:
            target, self._next = self._next or self._target(name), None
            self.written.append(target)
        self._send(_Start(name, dict(meta), self._episodes, target))

    def frame(self, f: StepFrame) -> bool:
        """Enqueue one step; False when it was dropped for a worker behind. The cameras are copied into
        a shared-memory slot (`client/shm_channel.py`); nothing here waits for the worker."""
        if self._stopped or not self._channel.send_frame(replace(f, images={}), f.images):
            self.dropped += 1
            return False
        return True

    def event(self, event: dict[str, Any]) -> None:
        """A runtime event (`EdgeRuntime.emit`): logged as text at its step (not `step_accepted`, one per
        checked step: the score's series says it already)."""
        if event.get("kind") != "step_accepted" and not self._stopped:
            self._send(dict(event))

    def end(self, result: dict[str, Any], wait: bool = True, timeout: float = 30.0) -> None:
        """The episode's result; `wait`: until its recording is written (outside the control loop)."""
        if not self._worker_alive():
            return
        if not self._send(_End(result, self._episodes, self.dropped)):
            return
        if wait and not self._wait_for(self._episodes, timeout) and self._worker_alive():
            log.warning("the Rerun recording of the episode took over %.0f s to finish", timeout)

    def close(self, timeout: float = 60.0) -> None:
        """Finish what is queued and stop the worker."""
        deadline = time.monotonic() + timeout
        while self.process.is_alive() and not self._channel.send(None) and time.monotonic() < deadline:
            time.sleep(0.05)  # the ring is full: let the worker catch up
        if self.process.is_alive():
            self.process.join(max(0.0, deadline - time.monotonic()))
        if self.process.is_alive():
            log.warning("the Rerun recorder did not finish within %.0f s; stopped", timeout)
            self.process.terminate()
            self.process.join()
        self._drain_acks()
        self._channel.close(receiver_alive=self.process.exitcode == 0)
        if self.failed is not None:
            log.warning("recording for Rerun: %s", self.failed)

    def __enter__(self) -> EpisodeRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _send(self, message: Any) -> bool:
        """A start, event or end for the worker; counted in `events_dropped` when the ring is full."""
        if self._channel.send(message):
            return True
        self.events_dropped += 1
        return False

    def _worker_alive(self) -> bool:
        """Whether the worker runs; once it has died, say so once and record nothing more."""
        if not self._stopped and self.process.exitcode is not None:
            self._stopped = True
            self.failed = f"the recorder's process exited (code {self.process.exitcode}); recording stopped"
            log.warning("Rerun: %s", self.failed)
        return not self._stopped

    def _wait_for(self, episode: int, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while episode not in self._acks:
            left = deadline - time.monotonic()
            if left <= 0 or (not self.process.is_alive() and self._done.empty()):
                return False
            try:
                number, error = self._done.get(timeout=min(left, 0.5))
            except queue.Empty:
                continue
            self._ack(number, error)
        return True

    def _drain_acks(self) -> None:
        while True:
            try:
                self._ack(*self._done.get_nowait())
            except (queue.Empty, OSError, ValueError):
                return

    def _ack(self, number: int, error: str | None) -> None:
        self._acks[number] = error
        if error is not None:
            self.failed = error

    def _target(self, name: str) -> Path:
        assert self.path is not None
        if self.one_file and self.path.suffix == ".rrd":
            return self.path
        if self.path.suffix == ".rrd":
            return self.path.with_name(f"{self.path.stem}-{name}.rrd")
        return self.path / f"{name}.rrd"


@dataclass
class _Start:
    name: str
    meta: dict[str, Any]
    number: int
    target: Path | None  # None: stream to the recorder's url


@dataclass
class _End:
    result: dict[str, Any]
    number: int
    dropped: int  # the recorder's drop count when the episode ended


def _worker_main(channel: RingReceiver, done: Any, settings: dict[str, Any]) -> None:
    """The recorder's child process: log what the edge sends until told to stop (None) or orphaned."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the edge's to handle; it then closes us
    _yield_to_the_control_loop()
    writer = _Writer(**settings)
    parent = mp.parent_process()
    while True:
        try:
            item, images = channel.get(timeout=BATCH_WAIT_S if writer.batch else 1.0)
        except queue.Empty:
            try:
                writer.flush()  # nothing more came for a while: a live viewer sees the frames waiting
            except Exception as exc:
                done.put((0, f"{type(exc).__name__}: {exc}"))
            if parent is not None and not parent.is_alive():
                break
            continue
        if item is None:
            break
        if images is not None:
            item = replace(item, images=images)
        try:
            writer.handle(item)
            if isinstance(item, _End):
                done.put((item.number, None))
        except Exception as exc:  # a recording fault must never reach the robot: report it, go on
            done.put((getattr(item, "number", 0), f"{type(exc).__name__}: {exc}"))
    writer.finish()
    channel.close()


def _yield_to_the_control_loop() -> None:
    """Run this process (and the threads Rerun starts in it) only on cores nothing else wants: the
    Linux idle scheduling class, else the lowest nice. The control loop then never waits for a core
    the recorder holds; when cores stay busy, frames queue up and are dropped instead."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # type: ignore[attr-defined]
    except (AttributeError, OSError):
        if hasattr(os, "nice"):
            os.nice(19)


class _Writer:
    """Turns the edge's frames, events and results into Rerun messages (in the recorder's process)."""

    def __init__(self, jpeg_quality: int, position_scale: float | None, url: str | None) -> None:
        self.rr = require_rerun()
        self.jpeg_quality, self.position_scale, self.url = jpeg_quality, position_scale, url
        self.stream: Any = None
        self.path: list[np.ndarray] = []
        self.batch: list[StepFrame] = []
        self.dropped_before = 0  # the edge's drop count at the previous episode's end

    def handle(self, item: Any) -> None:
        """One message from the edge; frames wait in `batch` until `flush` (or any other message)."""
        if isinstance(item, StepFrame):
            if self.stream is not None:
                self.batch.append(item)
                if len(self.batch) >= BATCH_FRAMES:
                    self.flush()
            return
        self.flush()
        if isinstance(item, _Start):
            self.finish()
            self.stream, self.path = self._open(item), []
        elif self.stream is None:
            return
        elif isinstance(item, _End):
            self._log_end(item.result, item.dropped - self.dropped_before)
            self.dropped_before = item.dropped
            self.finish()
        else:
            self._log_event(item)

    def flush(self) -> None:
        """Log the frames waiting in `batch`."""
        frames, self.batch = self.batch, []
        if frames and self.stream is not None:
            self._log_frames(frames)

    def finish(self) -> None:
        self.flush()
        if self.stream is not None:
            self.stream.flush()
            if self.url is None:
                self.stream.disconnect()  # closes the file
            self.stream = None

    def _open(self, start: _Start) -> Any:
        rr = self.rr
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=f"{start.name}-{time.time_ns()}")
        if start.target is not None:
            start.target.parent.mkdir(parents=True, exist_ok=True)
            stream.save(str(start.target))
        else:
            stream.connect_grpc(self.url)
        stream.send_recording_name(start.name)
        meta = start.meta
        lines = [f"# {meta.get('instruction', start.name)}", ""]
        lines += [f"- {k}: {v}" for k, v in meta.items() if k != "instruction"]
        stream.log("episode/info", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)
        for group in ("executed", "planned", "reference"):
            stream.log(f"action/{group}", rr.SeriesLines(names=list(ACTION_NAMES)), static=True)
        return stream

    def _time(self, step: int, wall_s: float | None = None) -> None:
        self.stream.set_time("step", sequence=step)
        if wall_s is not None:
            self.stream.set_time("wall", duration=wall_s)

    def _log_frames(self, frames: list[StepFrame]) -> None:
        """A batch of steps, one columnar send per entity (per-row `log` calls would cost milliseconds a
        step of Python in this process); the gripper's path is drawn once, at the batch's last step."""
        rr, stream = self.rr, self.stream

        def send(entity: str, rows: list[StepFrame], columns: Any) -> None:
            if rows:
                times = [
                    rr.TimeColumn("step", sequence=[f.step for f in rows]),
                    rr.TimeColumn("wall", duration=[f.wall_s for f in rows]),
                ]
                stream.send_columns(entity, indexes=times, columns=columns)

        def stacked(values: list[Any]) -> np.ndarray:
            return np.stack([np.asarray(v, np.float64) for v in values])

        for name in {n for f in frames for n in f.images}:
            rows = [f for f in frames if name in f.images]
            blobs = [self._jpeg(f.images[name]) for f in rows]
            send(f"camera/{name}", rows, rr.EncodedImage.columns(blob=blobs, media_type=["image/jpeg"] * len(rows)))
        send("proprio", frames, rr.Scalars.columns(scalars=stacked([f.proprio for f in frames])))
        send("action/executed", frames, rr.Scalars.columns(scalars=stacked([f.executed for f in frames])))
        for group in ("planned", "reference"):
            rows = [f for f in frames if getattr(f, group) is not None]
            if rows:
                send(f"action/{group}", rows, rr.Scalars.columns(scalars=stacked([getattr(f, group) for f in rows])))
        for score_name, threshold_name in (("E_t", "tau"), ("replan_probability", "threshold")):
            rows = [f for f in frames if f.score is not None and f.score_name == score_name]
            send(f"check/{score_name}", rows, rr.Scalars.columns(scalars=[float(f.score) for f in rows]))
            rows = [f for f in rows if f.threshold is not None]
            send(f"check/{threshold_name}", rows, rr.Scalars.columns(scalars=[float(f.threshold) for f in rows]))
        eefs = stacked([f.proprio[:3] for f in frames])
        colors = [[230, 160, 30]] * len(frames)
        send("world/gripper", frames, rr.Points3D.columns(positions=eefs, radii=[0.01] * len(frames), colors=colors))
        for f, eef in zip(frames, eefs, strict=True):
            self.path.append(eef)
            if f.new_chunk is not None and self.position_scale is not None and len(f.new_chunk):
                steps = np.asarray(f.new_chunk, np.float64)[:, :3] * self.position_scale
                planned = np.vstack([eef, eef + np.cumsum(steps, axis=0)])
                self._time(f.step, f.wall_s)
                stream.log("world/planned_path", rr.LineStrips3D([planned], colors=[[40, 120, 230]]))
        self._time(frames[-1].step, frames[-1].wall_s)
        stream.log("world/gripper_path", rr.LineStrips3D([np.stack(self.path)], colors=[[230, 160, 30]]))

    def _jpeg(self, image: np.ndarray) -> bytes:
        """The frame as JPEG (Pillow straight from the array: half the cost of `rr.Image(...).compress`)."""
        from PIL import Image

        buffer = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(image)).save(buffer, format="JPEG", quality=self.jpeg_quality)
        return buffer.getvalue()

    def _log_event(self, event: dict[str, Any]) -> None:
        rr = self.rr
        kind = str(event.get("kind", "event"))
        self._time(int(event.get("step", 0)), event.get("t_s"))
        details = ", ".join(f"{k}={v}" for k, v in event.items() if k not in ("kind", "step", "t_s"))
        level = rr.TextLogLevel.WARN if kind in ("deviation_replan", "hold", "chunk_stale") else rr.TextLogLevel.INFO
        if kind == "planner_fault":
            level = rr.TextLogLevel.ERROR
        self.stream.log("events", rr.TextLog(f"{kind}: {details}" if details else kind, level=level))

    def _log_end(self, result: dict[str, Any], dropped: int) -> None:
        """The episode's report beside its info (the runtime's `episode_end` event marks the step)."""
        keys = ("success", "steps", "planner_calls", "verifier_calls", "replans", "hold_steps", "faults", "aborted")
        lines = ["# result", ""] + [f"- {k}: {result.get(k)}" for k in keys] + [f"- frames dropped: {dropped}"]
        doc = self.rr.TextDocument("\n".join(lines), media_type=self.rr.MediaType.MARKDOWN)
        self.stream.log("episode/result", doc, static=True)


def recording_summary(path: Path) -> list[tuple[str, int]]:
    """(entity path, rows on the `step` timeline) for each entity of the `.rrd` at `path` that has any."""
    require_rerun()
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream().collect().stream():
        if "step" in chunk.timeline_names:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return sorted(rows.items())


def read_entity(path: Path, entity: str) -> list[dict[str, Any]]:
    """The rows logged to `entity` in the `.rrd` at `path`, in step order: `step` (None when static) and
    each component's values by column name (e.g. `Scalars:scalars`, `TextLog:text`)."""
    require_rerun()
    from rerun.chunk import RrdReader

    entity = entity if entity.startswith("/") else f"/{entity}"
    rows: list[dict[str, Any]] = []
    for chunk in RrdReader(str(path)).stream().collect().stream():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        steps = batch.column("step").to_pylist() if "step" in batch.column_names else [None] * batch.num_rows
        columns = {n: batch.column(n).to_pylist() for n in batch.column_names if ":" in n}
        rows += [{"step": steps[i], **{n: v[i] for n, v in columns.items()}} for i in range(batch.num_rows)]
    return sorted(rows, key=lambda r: -1 if r["step"] is None else r["step"])


def viewer_command(path: Path, web: bool = False) -> list[str]:
    """The command that opens `path` in the Rerun viewer (native, or `web`: served to a browser on loopback)."""
    require_rerun()
    return _rerun_cli() + (["--web-viewer", "--bind", "127.0.0.1"] if web else []) + [str(path)]
