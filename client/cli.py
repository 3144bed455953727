"""`svvla-edge`: run episodes with per-step verification against a planner service.

With no `--connect` and nobody listening on the default endpoint, it starts a planner server on
loopback in its own process (the embedded default) and says so.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import zenoh
from svvla.client.config import EdgeConfig, RealtimeConfig, add_flags, explicit_settings
from svvla.client.edge_session import EdgeRefused, EdgeSession, PlannerLink, PlannerSource, SceneSpec
from svvla.client.gate import TorchGate
from svvla.client.runtime import EpisodeStats, episode_means
from svvla.protocol.session import DEFAULT_ENDPOINT, add_session_args, session_config_from_args
from svvla.sim.simulators import DEFAULT_SUITES, SIMULATORS
from svvla.sim.tasks import SUITES

log = logging.getLogger("svvla.edge")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="svvla-edge", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--sim",
        choices=list(SIMULATORS),
        default="mujoco",
        help="environment: the tabletop suites (mujoco) or LIBERO's (libero; pip install 'svvla[libero]')",
    )
    p.add_argument(
        "--suite",
        default=None,
        choices=[suite for suites in SIMULATORS.values() for suite in suites],
        help="task suite (default: spatial, or libero_spatial with --sim libero)",
    )
    p.add_argument(
        "--task",
        default=None,
        help="one task of the suite: a name, or LIBERO's task index (default: each episode draws one; on LIBERO "
        "seed s runs initial state s mod 50 of task (s // 50) mod the suite's tasks)",
    )
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode; episode i uses seed+i")
    add_flags(p)  # one flag per EdgeConfig field that has one, and --set for any (client/config.py)
    p.add_argument(
        "--planner",
        type=Path,
        default=None,
        help="start a local planner serving this checkpoint folder (instead of connecting to one)",
    )
    p.add_argument(
        "--verifier",
        type=Path,
        default=None,
        help="verifier or replan-gate checkpoint (default: the shipped gate, else the shipped verifier, else an "
        "untrained verifier)",
    )
    p.add_argument(
        "--no-correct",
        action="store_true",
        help="replan gate with a correction head: execute the planned actions between replans as they are "
        "(default: each action past a chunk's first is moved to the gate's estimate of a fresh plan's)",
    )
    p.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the task's)")
    p.add_argument("--dynamic", action="store_true", help="dynamic scene: one seeded perturbation per episode")
    p.add_argument("--realtime", action="store_true", help="step at --hz of wall time while the planner computes")
    p.add_argument("--hz", type=float, default=20.0, help="control rate of --realtime")
    p.add_argument("--prefetch", action="store_true", help="--realtime: ask for the next chunk before this one ends")
    p.add_argument(
        "--align",
        choices=("time", "position"),
        default="time",
        help="--realtime: where a late chunk starts: at the moves made since its observation (time), or at the "
        "action whose planned end-effector position is nearest the robot's (position: after --keep-moving)",
    )
    p.add_argument(
        "--keep-moving",
        action="store_true",
        help="--realtime sv: after a deviation, go on with the chunk until the new one arrives (instead of holding)",
    )
    p.add_argument(
        "--stretch",
        type=int,
        default=1,
        metavar="N",
        help="--prefetch/--keep-moving: spread each action executed while the next chunk computes over N steps "
        "(creep; default 1)",
    )
    p.add_argument(
        "--any-planner",
        action="store_true",
        help="run a verifier or gate trained for another planner than the server serves (refused by default)",
    )
    p.add_argument(
        "--image-size",
        type=int,
        default=None,
        help="camera images' size in pixels (default: the size the planner's ServerInfo asks for)",
    )
    p.add_argument("--plan-timeout", type=float, default=5.0, help="seconds to wait for one chunk")
    p.add_argument("--server-id", default=None, help="use this planner server only")
    p.add_argument("--model", default="oft", help="the planner model the servers serve (a plugin's name for its own)")
    p.add_argument(
        "--wait-for-planner",
        type=float,
        default=15.0,
        metavar="SECONDS",
        help="how long to wait for a planner given by --connect/--config",
    )
    p.add_argument("--report", type=Path, default=None, help="write a JSON report here")
    p.add_argument("--video", type=Path, default=None, help="write an agentview video of all episodes here")
    p.add_argument(
        "--rerun",
        type=Path,
        default=None,
        metavar="FILE.rrd",
        help="write a Rerun recording of every episode (several episodes: FILE-<suite>-<seed>.rrd each; "
        "needs svvla[viz]; open with `svvla view`)",
    )
    p.add_argument("--rerun-serve", action="store_true", help="stream every episode live to Rerun viewers that connect")
    p.add_argument(
        "--rerun-bind",
        default=None,
        metavar="HOST:PORT",
        help="where --rerun-serve listens (default 127.0.0.1:9876: this machine only)",
    )
    p.add_argument("--rerun-jpeg-quality", type=int, default=75, help="JPEG quality of recorded cameras (1-100)")
    p.add_argument("--events", action="store_true", help="print every runtime event as a JSON line")
    p.add_argument("--robot-id", default=None, help="publish events on svvla/edge/<robot-id>/events")
    p.add_argument("--log-level", default="WARNING")
    add_session_args(p)
    return p


def _recorder(args: argparse.Namespace) -> tuple[Any, Any]:
    """The Rerun recorder (and live server) the flags ask for, or (None, None); checked before any
    planner starts, so a missing extra or a taken port is one line."""
    if args.rerun_bind is not None and not args.rerun_serve:
        raise ValueError("--rerun-bind says where --rerun-serve listens: give --rerun-serve too")
    if args.rerun is None and not args.rerun_serve:
        return None, None
    if args.rerun is not None and args.rerun_serve:
        raise ValueError("--rerun writes a file, --rerun-serve streams live: pick one")
    from svvla.client.recording import DEFAULT_BIND, EpisodeRecorder, RerunServer
    from svvla.sim.env import POS_SCALE

    if not 1 <= args.rerun_jpeg_quality <= 100:
        raise ValueError("--rerun-jpeg-quality must lie in 1..100")
    if args.rerun is not None:
        if args.rerun.suffix != ".rrd":
            raise ValueError(f"--rerun {args.rerun}: want a FILE.rrd")
        one = args.episodes == 1
        return EpisodeRecorder(
            path=args.rerun, jpeg_quality=args.rerun_jpeg_quality, position_scale=POS_SCALE, one_file=one
        ), None
    server = RerunServer(args.rerun_bind or DEFAULT_BIND)
    watch = f"watch with `rerun --connect {server.url}` (until the edge stops)"
    print(f"Rerun: streaming to {server.url}; {watch}", flush=True)
    return EpisodeRecorder(url=server.url, jpeg_quality=args.rerun_jpeg_quality, position_scale=POS_SCALE), server


def _say_recorded(recorder: Any) -> None:
    dropped = f" ({recorder.dropped} frames dropped: the recorder fell behind)" if recorder.dropped else ""
    if recorder.events_dropped:
        dropped += f" ({recorder.events_dropped} events dropped)"
    if recorder.written:
        paths = [str(p) for p in recorder.written]
        where = ", ".join(paths) if len(paths) <= 3 else f"{paths[0]} and {len(paths) - 1} more beside it"
        print(f"Rerun recording written: {where}{dropped}; open with `svvla view FILE.rrd`", flush=True)
    elif dropped:
        print(f"Rerun:{dropped}", flush=True)


def _write_report(path: Path, config: dict[str, Any], episodes: list[EpisodeStats]) -> None:
    """`{config, episodes, summary}` as JSON, replaced atomically so a reader never sees half a file."""
    report = {"config": config, "episodes": [e.to_json() for e in episodes], "summary": episode_means(episodes)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2))
    tmp.replace(path)


class _StopAfterEpisode:
    """The first Ctrl-C (SIGINT) asks the run to stop after the episode in progress: an exception
    raised at an arbitrary point could land inside the Zenoh client or a lock it holds and leave the
    shutdown below waiting on it. A second Ctrl-C interrupts at once."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\nstopping after this episode (Ctrl-C again to stop now)", flush=True)

    def __enter__(self) -> _StopAfterEpisode:
        self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        signal.signal(signal.SIGINT, self._previous)


def _episode_line(i: int, s: EpisodeStats) -> str:
    return (
        f"episode {i:3d} seed {s.seed:5d}  {'SUCCESS' if s.success else 'fail   '}  steps {s.steps:4d}  "
        f"planner {s.planner_calls:3d}  verifier {s.verifier_calls:4d}  replans {s.replans:3d}  "
        + (f"deferred {s.deferred:3d}  " if s.deferred else "")
        + (f"verifier actions {s.fallbacks:3d}  " if s.fallbacks else "")
        + f"holds {s.hold_steps:3d}  planner {s.planner_ms:8.1f} ms  transport {s.transport_ms:6.1f} ms  "
        f"verifier {s.verifier_ms:7.1f} ms  ({s.wall_s:.1f} s)"
    )


def _print_summary(
    summary: dict[str, Any], planner_what: str, verifier_what: str, policy: str, untrained: bool
) -> None:
    print("\n=== svvla edge summary ===")
    print(f"planner : {planner_what}")
    print(f"verifier: {verifier_what if policy != 'open-loop' else 'not used (open-loop)'}")
    print(f"success : {summary['success_rate'] * 100:.1f}% of {summary['episodes']} episodes")
    print(
        f"per episode: planner calls {summary['mean_planner_calls']}, verifier calls "
        f"{summary['mean_verifier_calls']}, replans {summary['mean_replans']}"
        + (f" (deferred by the budget {summary['mean_deferred']})" if summary.get("mean_deferred") else "")
        + ", verifier actions "
        f"{summary['mean_fallbacks']}, hold steps "
        f"{summary['mean_hold_steps']}, steps {summary['mean_steps']}"
    )
    print(
        f"inference per episode: planner {summary['mean_planner_ms']:.1f} ms, transport "
        f"{summary['mean_transport_ms']:.1f} ms, verifier {summary['mean_verifier_ms']:.1f} ms"
    )
    if untrained:
        print("NOTE: at least one model is freshly initialised (untrained): the loop, timing and replanning are")
        print("      real, but the actions are not a trained policy's, so success is not meaningful.")


def _source(args: argparse.Namespace) -> PlannerSource:
    """Where `svvla-edge`'s planner comes from, by its flags (refused before anything starts)."""
    given = bool(args.connect or args.config)
    if args.planner is not None and given:
        raise ValueError("--planner starts a local planner; it does not go with --connect/--config")
    if not given and args.model != "oft":
        raise ValueError(f"no {args.model!r} planner given: --connect to its server (the local one serves oft)")
    return PlannerSource(
        session=session_config_from_args(args) if given else None,
        model=args.model,
        server_id=args.server_id,
        checkpoint=args.planner,
        timeout=args.plan_timeout,
        wait=args.wait_for_planner,
    )


def _scene(args: argparse.Namespace) -> SceneSpec:
    """The environment the flags ask for, its suite and task checked before any planner starts."""
    suite = args.suite or DEFAULT_SUITES[args.sim][0]
    if suite not in SIMULATORS[args.sim]:
        raise ValueError(f"suite {suite!r} is not one of --sim {args.sim}'s")
    if args.sim == "libero":
        if args.task is not None and not args.task.isdigit():
            raise ValueError(f"a LIBERO task is its index (0, 1, ...), not {args.task!r}")
    elif args.task is not None and args.task not in SUITES[suite].tasks:
        raise ValueError(f"suite {suite!r} has no task {args.task!r}; tasks: {', '.join(SUITES[suite].tasks)}")
    return SceneSpec(suite, args.task, args.image_size, args.max_steps, args.dynamic)


def _realtime(args: argparse.Namespace, policy: str | None) -> RealtimeConfig | None:
    if args.realtime and policy == "verifier-action":
        raise ValueError("--realtime runs policies sv and open-loop")
    if args.prefetch and not args.realtime:
        raise ValueError("--prefetch needs --realtime")
    if args.keep_moving and not (args.realtime and policy in (None, "sv")):
        raise ValueError("--keep-moving needs --realtime and policy sv")
    if args.stretch != 1 and not (args.keep_moving or args.prefetch):
        raise ValueError("--stretch slows what runs while the next chunk computes: needs --prefetch/--keep-moving")
    if not args.realtime:
        return None
    return RealtimeConfig(
        hz=args.hz, prefetch=args.prefetch, keep_moving=args.keep_moving, align=args.align, stretch=args.stretch
    )


def _running_line(args: argparse.Namespace, scene: SceneSpec, cfg: EdgeConfig, gate: bool) -> str:
    sv = cfg.policy == "sv"
    return (
        f"running {args.episodes} episode(s) of {scene.suite!r}"
        + (f" task {scene.task!r}" if scene.task else "")
        + f", policy {cfg.policy}"
        + (f", tau {cfg.tau:g}" if sv else "")
        + (f", miss rate {cfg.gate_miss:g}" if sv and gate else "")
        + (f", replan backoff {cfg.replan_backoff}" if cfg.replan_backoff else "")
        + (
            f" (a replan whose plan lies within {cfg.confirm_tau:g} of the action it replaced doubles it)"
            if cfg.confirm_tau
            else ""
        )
        + (
            f", replan budget {cfg.replan_budget} (one more every {cfg.budget_refill} steps)"
            if cfg.replan_budget
            else ""
        )
        + (", corrected between replans" if cfg.gate_correct else "")
        + (f", horizon {cfg.horizon}" if not sv or cfg.execute_horizon else "")
        + f", chunk {cfg.chunk}"
        + (f", real time at {args.hz:g} Hz{' with prefetch' if args.prefetch else ''}" if args.realtime else "")
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:  # everything the flags alone can refuse, before a planner is reached
        explicit = explicit_settings(args)
        EdgeConfig(**explicit)  # the user's settings go together (the checker's defaults come later)
        if args.episodes < 1:
            raise ValueError("--episodes must be >= 1")
        source, scene = _source(args), _scene(args)
        realtime = _realtime(args, explicit.get("policy"))
        recorder, rerun_server = _recorder(args)
    except (ValueError, RuntimeError) as exc:
        print(f"svvla-edge: {exc}", file=sys.stderr)
        return 2
    video = None
    if args.video is not None:
        from svvla.client.video import open_writer

        try:
            video = open_writer(args.video)  # before any episode runs: a missing encoder is said at once
        except ValueError as exc:
            print(f"svvla-edge: --video: {exc}", file=sys.stderr)
            return 2

    import torch

    torch.set_num_threads(1)  # the edge shares its cores with the simulator
    link: PlannerLink | None = None
    session: EdgeSession | None = None
    interrupted = False
    try:
        try:
            link = PlannerLink.open(source)
        except (EdgeRefused, zenoh.ZError) as exc:
            print(f"svvla-edge: cannot reach a planner: {exc}", file=sys.stderr)
            return 2
        if link.found:
            why = f"serving {args.planner}" if args.planner else f"no planner reachable at {DEFAULT_ENDPOINT}"
            print(link.found if link.local is None else f"{why}: {link.found}", flush=True)
        sinks = []
        if args.events:
            sinks.append(lambda e: print(json.dumps(e), flush=True))
        if args.robot_id:
            from svvla.client.planner_client import PlannerClient
            from svvla.protocol import keys

            assert isinstance(link.client, PlannerClient)  # (svvla-edge's planner is always a service)
            publisher = link.client.session.declare_publisher(keys.edge_events_key(args.robot_id))
            sinks.append(lambda e: publisher.put(json.dumps(e)))
        try:
            session = EdgeSession.open(
                link,
                scene,
                checker=args.verifier,
                explicit=explicit,
                plan_timeout=args.plan_timeout,
                correct=not args.no_correct,
                allow_any=args.any_planner,
                realtime=realtime,
                sinks=sinks,
                observer=recorder,
            )
        except EdgeRefused as exc:
            print(f"svvla-edge: {exc}", file=sys.stderr)
            return 2
        cfg, gate = session.config, isinstance(session.checker, TorchGate)
        print(_running_line(args, scene, cfg, gate), flush=True)
        episodes: list[EpisodeStats] = []
        on_frame = (lambda obs: video.append_data(obs["images"]["agentview"])) if video is not None else None
        config = {
            **{k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
            "edge": dataclasses.asdict(cfg),  # what ran: the checker's defaults, then the flags and --set
            "planner": link.info.model_dump(mode="json"),
            "verifier": session.checker_what,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        stop = _StopAfterEpisode()
        try:
            with stop:
                for i in range(args.episodes):
                    stats = session.runtime.run_episode(args.seed + i, on_frame=on_frame)
                    episodes.append(stats)
                    print(_episode_line(i, stats), flush=True)
                    if args.report is not None:  # after every episode: an interrupted run keeps what it finished
                        _write_report(args.report, config, episodes)
                    if stop.requested:
                        raise KeyboardInterrupt
        except KeyboardInterrupt:
            interrupted = True
            print(f"\ninterrupted: {len(episodes)} of {args.episodes} episodes finished", flush=True)
        if episodes:
            summary = episode_means(episodes)
            _print_summary(summary, link.describe(), session.checker_what, cfg.policy, session.untrained)
        if args.report is not None and episodes:
            print(f"report written to {args.report}")
    finally:
        if video is not None:
            video.close()
            print(f"video written to {args.video}")
        if recorder is not None:
            recorder.close()
            _say_recorded(recorder)
        if rerun_server is not None:
            rerun_server.close()
        if session is not None:
            session.close()  # the environment (the planner link is this function's)
        if link is not None:
            link.close()
    return 130 if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
