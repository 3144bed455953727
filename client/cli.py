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
from svvla.client.checkers import load_checker
from svvla.client.checks import check_images
from svvla.client.config import RealtimeConfig, parse_settings
from svvla.client.errors import PlannerUnavailable
from svvla.client.gate import GATE_BACKOFF, GATE_CORRECT_MIN, TorchGate
from svvla.client.local_planner import LocalPlanner
from svvla.client.planner_client import PlannerClient
from svvla.client.runtime import EdgeConfig, EdgeRuntime, EpisodeStats, episode_means
from svvla.client.verifier import Verifier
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
    p.add_argument(
        "--tau",
        type=float,
        default=None,
        help="deviation threshold in (0, 1) (default: a correcting gate's operating point, else the paper's 0.2)",
    )
    p.add_argument("--chunk", type=int, default=64, help="actions of each plan that may be used")
    p.add_argument(
        "--policy",
        choices=["sv", "open-loop", "verifier-action"],
        default="sv",
        help="sv: verify every step (SV-VLA); open-loop: BASE; verifier-action: the no-replanning ablation",
    )
    p.add_argument(
        "--execute-horizon",
        type=int,
        default=None,
        help="actions executed per chunk at most (open-loop: BASE's horizon; sv: replan after them even without a "
        "deviation)",
    )
    p.add_argument("--verify-every", type=int, default=1, help="sv: check every N-th action of a chunk (default 1)")
    p.add_argument(
        "--min-replan-gap",
        type=int,
        default=0,
        help="sv: never replan a chunk younger than G actions; a rejected action executes the verifier's a'_t "
        "(a gate leaves them unchecked, a correcting gate corrects them; default 0: every rejection replans, as in "
        "the paper)",
    )
    p.add_argument(
        "--replan-backoff",
        type=int,
        default=None,
        help="sv: after a quick replan double the replan gap, up to B actions (default: a correcting gate's "
        "operating point, 16 with another replan gate, 0 with a verifier, as in the paper)",
    )
    p.add_argument(
        "--gripper-check",
        action="store_true",
        help="sv: E_t compares the gripper command alone (the verifier sees the fingers through the wrist camera)",
    )
    p.add_argument(
        "--relative-check",
        action="store_true",
        help="sv: E_t measures how far a'_t - a_t has moved since the chunk's first action (one more verifier "
        "call per chunk), so a verifier that disagrees with every fresh plan does not replan each step",
    )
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
        "--miss-rate",
        type=float,
        default=None,
        help="replan gate: the share of needed replans its calibrated threshold may miss (default: a correcting "
        "gate's operating point, else 0.1)",
    )
    p.add_argument(
        "--no-correct",
        action="store_true",
        help="replan gate with a correction head: execute the planned actions between replans as they are "
        "(default: each action past a chunk's first is moved to the gate's estimate of a fresh plan's)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="set any EdgeConfig field by name (e.g. --set gate_miss=0.2 --set verify_every=4), after the flags",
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


def _connect(args: argparse.Namespace) -> tuple[PlannerClient, LocalPlanner | None]:
    """A client to the requested planner, or to a local one started here."""
    if args.connect or args.config:
        client = PlannerClient(
            model=args.model,
            session=session_config_from_args(args),
            server_id=args.server_id,
            timeout=args.plan_timeout,
        )
        try:
            client.wait_for_server(timeout=args.wait_for_planner)
        except PlannerUnavailable as exc:
            client.close()
            raise SystemExit(f"svvla-edge: {exc} at {', '.join(args.connect) or args.config}") from None
        return client, None
    if args.planner is None:
        probe = PlannerClient(
            model=args.model, connect=[DEFAULT_ENDPOINT], server_id=args.server_id, timeout=args.plan_timeout
        )
        try:
            sid = probe.wait_for_server(timeout=1.5)
            print(f"using planner {sid!r} found at {DEFAULT_ENDPOINT}", flush=True)
            return probe, None
        except PlannerUnavailable:
            probe.close()
    if args.model != "oft":
        raise SystemExit(
            f"svvla-edge: no {args.model!r} planner at {DEFAULT_ENDPOINT}; the local one serves oft (--connect)"
        )
    local = LocalPlanner(["--checkpoint", str(args.planner)] if args.planner else []).start()
    why = f"serving {args.planner}" if args.planner else f"no planner reachable at {DEFAULT_ENDPOINT}"
    print(
        f"{why}: started a local planner on {local.endpoint} (pid {local.process.pid if local.process else '?'})",
        flush=True,
    )
    client = PlannerClient(connect=[local.endpoint], server_id=local.server_id, timeout=args.plan_timeout)
    try:
        client.wait_for_server(timeout=120.0)
    except PlannerUnavailable as exc:
        client.close()
        local.stop()
        raise SystemExit(f"svvla-edge: the local planner did not come up: {exc}") from None
    return client, local


def _planner_image_size(info: Any) -> int:
    """The one square image size every camera of the planner's `ServerInfo` has."""
    sizes = {tuple(shape[:2]) for shape in info.image_shapes.values()}
    if len(sizes) != 1 or len(set(next(iter(sizes)))) != 1:
        raise ValueError(f"planner {info.server_id} asks for images of {sorted(sizes)}: give --image-size")
    return next(iter(sizes))[0]


def _check_planner(checker: Verifier | TorchGate, what: str, info: Any, allow_any: bool) -> None:
    """Refuse a checker trained for another planner than the server serves (its F0 and chunks mean
    nothing to it), unless `allow_any`; a checker whose record predates the planner's identity is not checked."""
    from svvla.protocol.identity import PlannerIdentity

    trained_for = checker.trained_for
    serving = PlannerIdentity.of(info)
    if trained_for is None or trained_for.matches(serving):
        return
    message = f"the {what} was trained for planner {trained_for}, the server serves {serving}"
    if allow_any:
        print(f"svvla-edge: warning: {message} (--any-planner)", file=sys.stderr)
        return
    print(
        f"svvla-edge: {message}; train one against it (svvla train verifier --planner-connect ENDPOINT, or "
        "svvla data rollouts + svvla train gate) or pass --any-planner",
        file=sys.stderr,
    )
    raise SystemExit(2)


def _check_compatible(env: Any, info: Any, checker: Verifier | TorchGate | None) -> None:
    """Refuse to start when the planner or checker cannot consume what the environment renders."""
    rendered = {cam: space.shape for cam, space in env.observation_space["images"].spaces.items()}
    for cam, shape in info.image_shapes.items():
        if rendered.get(cam) != tuple(shape):
            raise SystemExit(
                f"svvla-edge: planner {info.server_id} expects {cam} images of {tuple(shape)}, "
                f"the environment renders {rendered.get(cam)} (see --image-size)"
            )
    if checker is not None:
        try:
            check_images(checker, rendered)
        except ValueError as exc:
            raise SystemExit(f"svvla-edge: {exc}") from None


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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        edge_config = EdgeConfig(
            policy=args.policy,
            tau=EdgeConfig.tau if args.tau is None else args.tau,
            chunk=args.chunk,
            execute_horizon=args.execute_horizon,
            verify_every=args.verify_every,
            min_replan_gap=args.min_replan_gap,
            gripper_check=args.gripper_check,
            relative_check=args.relative_check,
            gate_miss=EdgeConfig.gate_miss if args.miss_rate is None else args.miss_rate,
            replan_backoff=args.replan_backoff or 0,
            plan_timeout=args.plan_timeout,
        )
        settings = parse_settings(args.set)  # checked here, before a planner is reached
        edge_config = dataclasses.replace(edge_config, **settings)
        if args.realtime and args.policy == "verifier-action":
            raise ValueError("--realtime runs policies sv and open-loop")
        if args.prefetch and not args.realtime:
            raise ValueError("--prefetch needs --realtime")
        if args.keep_moving and not (args.realtime and args.policy == "sv"):
            raise ValueError("--keep-moving needs --realtime and policy sv")
        if args.stretch != 1 and not (args.keep_moving or args.prefetch):
            raise ValueError("--stretch slows what runs while the next chunk computes: needs --prefetch/--keep-moving")
        if args.planner is not None and (args.connect or args.config):
            raise ValueError("--planner starts a local planner; it does not go with --connect/--config")
        if args.planner is not None and not (args.planner / "config.json").is_file():
            raise ValueError(f"--planner {args.planner}: not an exported planner (no config.json)")
    except ValueError as exc:
        print(f"svvla-edge: {exc}", file=sys.stderr)
        return 2
    if args.episodes < 1:
        print("svvla-edge: --episodes must be >= 1", file=sys.stderr)
        return 2
    args.suite = args.suite or DEFAULT_SUITES[args.sim][0]
    if args.suite not in SIMULATORS[args.sim]:
        print(f"svvla-edge: suite {args.suite!r} is not one of --sim {args.sim}'s", file=sys.stderr)
        return 2
    if args.sim == "libero":
        if args.task is not None and not args.task.isdigit():
            print(f"svvla-edge: a LIBERO task is its index (0, 1, ...), not {args.task!r}", file=sys.stderr)
            return 2
    elif args.task is not None and args.task not in SUITES[args.suite].tasks:
        tasks = ", ".join(SUITES[args.suite].tasks)
        print(f"svvla-edge: suite {args.suite!r} has no task {args.task!r}; tasks: {tasks}", file=sys.stderr)
        return 2
    try:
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
    from svvla.sim.simulators import make_environment

    torch.set_num_threads(1)  # the edge shares its cores with the simulator
    try:
        client, local = _connect(args)
    except (ValueError, zenoh.ZError) as exc:
        print(f"svvla-edge: cannot reach a planner: {exc}", file=sys.stderr)
        return 2
    env = None
    interrupted = False
    try:
        info = client.info()
        planner_what = f"{info.model} server {info.server_id}: " + (
            f"trained checkpoint {info.checkpoint}" if info.trained else "UNTRAINED (freshly initialised)"
        )
        try:
            verifier, verifier_what = load_checker(args.verifier, info.context_dim)
        except ValueError as exc:
            raise SystemExit(f"svvla-edge: {exc}") from None
        if args.policy != "open-loop":
            _check_planner(verifier, verifier_what, info, args.any_planner)
        try:  # the checker's defaults, --set and the flags must go together: one line and status 2 if not
            if args.replan_backoff is None and isinstance(verifier, TorchGate):
                edge_config = dataclasses.replace(edge_config, replan_backoff=GATE_BACKOFF)
            if args.policy == "sv" and not args.no_correct and isinstance(verifier, TorchGate) and verifier.corrects:
                point = verifier.operating_point.edge_settings()  # the gate's own: head, miss rate, backoff, budget
                flags = {"tau": args.tau, "gate_miss": args.miss_rate, "replan_backoff": args.replan_backoff}
                point.update({k: v for k, v in flags.items() if v is not None})  # the flags given win
                edge_config = dataclasses.replace(edge_config, gate_correct=True, correct_min=GATE_CORRECT_MIN, **point)
            edge_config = dataclasses.replace(edge_config, **settings)  # --set wins over the gate's default too
            env = make_environment(
                args.suite,
                args.task,
                image_size=args.image_size or _planner_image_size(info),
                max_steps=args.max_steps,
                dynamic=args.dynamic,
            )
            uses_verifier = args.policy != "open-loop"
            _check_compatible(env, info, verifier if uses_verifier else None)
            sinks = []
            if args.events:
                sinks.append(lambda e: print(json.dumps(e), flush=True))
            if args.robot_id:
                from svvla.protocol import keys

                publisher = client.session.declare_publisher(keys.edge_events_key(args.robot_id))
                sinks.append(lambda e: publisher.put(json.dumps(e)))
            if args.realtime:
                runtime: EdgeRuntime = EdgeRuntime(
                    env,
                    client,
                    verifier if uses_verifier else None,
                    edge_config,
                    info,
                    tuple(sinks),
                    realtime=RealtimeConfig(
                        hz=args.hz,
                        prefetch=args.prefetch,
                        keep_moving=args.keep_moving,
                        align=args.align,
                        stretch=args.stretch,
                    ),
                    observer=recorder,
                )
            else:
                runtime = EdgeRuntime(
                    env, client, verifier if uses_verifier else None, edge_config, info, tuple(sinks), observer=recorder
                )
        except ValueError as exc:
            print(f"svvla-edge: {exc}", file=sys.stderr)
            return 2
        print(
            f"running {args.episodes} episode(s) of {args.suite!r}"
            + (f" task {args.task!r}" if args.task else "")
            + f", policy {args.policy}"
            + (f", tau {edge_config.tau:g}" if args.policy == "sv" else "")
            + (
                f", miss rate {edge_config.gate_miss:g}"
                if args.policy == "sv" and isinstance(verifier, TorchGate)
                else ""
            )
            + (f", replan backoff {edge_config.replan_backoff}" if edge_config.replan_backoff else "")
            + (
                f" (a replan whose plan lies within {edge_config.confirm_tau:g} of the action it replaced doubles it)"
                if edge_config.confirm_tau
                else ""
            )
            + (
                f", replan budget {edge_config.replan_budget} (one more every {edge_config.budget_refill} steps)"
                if edge_config.replan_budget
                else ""
            )
            + (", corrected between replans" if edge_config.gate_correct else "")
            + (f", horizon {edge_config.horizon}" if args.policy != "sv" or args.execute_horizon else "")
            + f", chunk {args.chunk}"
            + (f", real time at {args.hz:g} Hz{' with prefetch' if args.prefetch else ''}" if args.realtime else ""),
            flush=True,
        )
        episodes: list[EpisodeStats] = []
        on_frame = (lambda obs: video.append_data(obs["images"]["agentview"])) if video is not None else None
        config = {
            **{k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
            "edge": dataclasses.asdict(edge_config),  # what ran: the flags with the checker's defaults and --set
            "planner": info.model_dump(mode="json"),
            "verifier": verifier_what,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        stop = _StopAfterEpisode()
        try:
            with stop:
                for i in range(args.episodes):
                    stats = runtime.run_episode(args.seed + i, on_frame=on_frame)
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
            untrained = not info.trained or (uses_verifier and not verifier.trained)
            _print_summary(episode_means(episodes), planner_what, verifier_what, args.policy, untrained)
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
        if env is not None:
            env.close()
        client.close()
        if local is not None:
            local.stop()
    return 130 if interrupted else 0


if __name__ == "__main__":
    sys.exit(main())
