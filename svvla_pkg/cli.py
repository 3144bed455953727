"""`svvla`: umbrella command for the project's jobs besides the two services: `svvla data collect`,
`svvla train planner|verifier`, `svvla router`."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def _data_collect(args: argparse.Namespace) -> int:
    from svvla.sim.record import CollectConfig, collect

    try:
        config = CollectConfig(
            out=args.out,
            suite=args.suite,
            task=args.task,
            episodes=args.episodes,
            first_seed=args.first_seed,
            noise=args.noise,
            grasp_offset=args.grasp_offset,
            image_size=args.image_size,
            policy=args.policy,
            horizon=args.horizon,
            max_steps=args.max_steps,
            dynamic=args.dynamic,
            branch_length=args.branch_length,
            branch_every=args.branch_every,
        )
        driver = None
        if config.policy is not None:  # the planner drives (DAgger), through the edge's own loop
            from svvla.train.rollouts import planner_driver

            driver = planner_driver(config.policy, config.horizon)
        collect(config, progress=lambda line: print(line, flush=True), driver=driver)
    except (ValueError, OSError) as exc:  # OSError: e.g. a --policy folder that holds no checkpoint
        print(f"svvla data collect: {exc}", file=sys.stderr)
        return 2
    return 0


def _data_rollouts(args: argparse.Namespace) -> int:
    from svvla.train.rollouts import RolloutConfig, collect_rollouts

    try:
        config = RolloutConfig(
            out=args.out,
            planner=args.planner,
            planner_connect=tuple(args.planner_connect),
            planner_model=args.planner_model,
            server_id=args.server_id,
            planner_wait=args.wait_for_planner,
            shard_episodes=args.shard_episodes,
            suite=args.suite,
            episodes=args.episodes,
            first_seed=args.first_seed,
            dynamic=args.dynamic,
            image_size=args.image_size,
            max_steps=args.max_steps,
            verifier=args.verifier,
            gate=args.gate,
            gate_tau=args.gate_tau,
            gate_miss=args.gate_miss,
            gate_correct=args.gate_correct,
            expert_horizon=args.expert_horizon,
        )
        collect_rollouts(config, progress=lambda line: print(line, flush=True))
    except (ValueError, OSError) as exc:
        print(f"svvla data rollouts: {exc}", file=sys.stderr)
        return 2
    return 0


def _train_planner(args: argparse.Namespace) -> int:
    from svvla.train.planner import main_args

    return main_args(args, args.argv)


def _train_verifier(args: argparse.Namespace) -> int:
    from svvla.train.verifier import main_args

    return main_args(args, args.argv)


def _train_ar(args: argparse.Namespace) -> int:
    from svvla.train.ar import main_args

    return main_args(args, args.argv)


def _train_gate(args: argparse.Namespace) -> int:
    from svvla.train.gate import main_args

    return main_args(args, args.argv)


def _eval(args: argparse.Namespace) -> int:
    from svvla.client.config import parse_settings
    from svvla.evaluation.runner import EvalConfig, run_eval
    from svvla.sim.simulators import DEFAULT_SUITES, SIMULATORS

    try:
        cfg = EvalConfig(
            out=args.out,
            suites=args.suites.split(",") if args.suites else list(DEFAULT_SUITES[args.sim]),
            methods=args.methods.split(","),
            episodes=args.episodes,
            first_seed=args.first_seed,
            planner=args.planner,
            planner_connect=args.planner_connect,
            planner_model=args.model,
            planner_options=args.option,
            server_id=args.server_id,
            planner_wait=args.wait_for_planner,
            ar_planner=args.ar_planner,
            verifiers={
                "full": args.verifier,
                "no-context": args.verifier_no_context,
                "no-image": args.verifier_no_image,
                "plan": args.verifier_plan,
                "gate": args.gate,
            },
            max_steps=args.max_steps,
            dynamic=args.dynamic,
            command=" ".join(["svvla", *args.argv]),
            realtime=args.realtime,
            video=not args.no_video,
            rerun_all=args.rerun_all,
            planner_latency_ms=args.planner_latency_ms,
            settings=parse_settings(args.set),
            any_planner=args.any_planner,
        )
        known = SIMULATORS[args.sim]
        unknown = [s for s in cfg.suites if s not in known]
        if unknown or cfg.episodes < 1:
            raise ValueError(
                f"unknown suites {unknown} for --sim {args.sim} (known: {', '.join(known)})"
                if unknown
                else "--episodes must be >= 1"
            )
        tables = run_eval(cfg, progress=lambda line: print(line, flush=True))
    except ValueError as exc:
        print(f"svvla eval: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("svvla eval: interrupted; finished episodes are kept, rerun the command to go on", file=sys.stderr)
        return 130
    print(tables.read_text())
    return 0


def _checkpoints(args: argparse.Namespace) -> int:
    from svvla.ship import pack, record_results, verify

    try:
        if args.action == "pack":
            reports = {k: Path(v) for k, v in (item.split("=", 1) for item in args.report)}
            evaluations = {k: Path(v) for k, v in (item.split("=", 1) for item in args.eval)}
            ablations = {k: Path(v) for k, v in (item.split("=", 1) for item in args.ablation)}
            manifest = pack(args.root, args.planner, args.verifier, reports, evaluations, ablations, args.keep_results)
            size = manifest["total_bytes"] / 2**20
            print(f"packed into {args.root}: {size:.2f} MiB, results {sorted(manifest['results'])}")
        elif args.action == "add-gate":
            from svvla.ship import add_gate

            point = None
            if args.operating_point:
                if any("=" not in item for item in args.operating_point):
                    raise ValueError(f"--operating-point takes KEY=VALUE items, not {args.operating_point}")
                point = dict(item.split("=", 1) for item in args.operating_point)
            manifest = add_gate(args.root, args.gate, point)
            print(f"{args.root}: replan gate added; {', '.join(manifest['models'])} listed")
        elif args.action == "add-ar":
            from svvla.ship import add_ar

            manifest = add_ar(args.root, args.planner)
            print(f"{args.root}: ar planner added; {', '.join(manifest['models'])} listed")
        elif args.action == "results":
            evaluations = {k: Path(v) for k, v in (item.split("=", 1) for item in args.eval)}
            if evaluations or not args.markdown:
                manifest = record_results(args.root, evaluations)
                print(f"{args.root}: results {sorted(manifest['results'])}")
            if args.markdown:
                import json

                from svvla.evaluation.report import write_docs

                manifest = json.loads((args.root / "manifest.json").read_text())
                for path in write_docs(args.root.resolve().parent, manifest):
                    print(f"wrote {path}")
        else:
            manifest = verify(args.root)
            print(f"{args.root}: every file matches its manifest; {', '.join(manifest['models'])} load")
    except (ValueError, OSError, KeyError) as exc:
        print(f"svvla checkpoints {args.action}: {exc}", file=sys.stderr)
        return 2
    return 0


def _view(args: argparse.Namespace) -> int:
    import subprocess

    from svvla.client.recording import RecordingUnavailable, recording_summary, viewer_command

    if not args.file.is_file():
        print(f"svvla view: no file {args.file}", file=sys.stderr)
        return 2
    try:
        if args.summary:
            entities = recording_summary(args.file)
            width = max((len(e) for e, _ in entities), default=0)
            for entity, rows in entities:
                print(f"{entity:<{width}}  {rows} rows on the step timeline")
            return 0
        cmd = viewer_command(args.file, web=args.web)
    except RecordingUnavailable as exc:
        print(f"svvla view: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # not a readable recording
        print(f"svvla view: {args.file}: {exc}", file=sys.stderr)
        return 2
    if (
        not args.web
        and sys.platform.startswith("linux")
        and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    ):
        print(
            "svvla view: no display here; `svvla view --web FILE` serves the viewer to a browser on this machine "
            "(127.0.0.1), or copy the file to one with a screen; `--summary` lists what it holds",
            file=sys.stderr,
        )
        return 2
    return subprocess.call(cmd)


def _router(args: argparse.Namespace) -> int:
    from svvla.protocol.router import main_args

    return main_args(args)


def _add_run_args(parser: argparse.ArgumentParser, steps: int, lr: float) -> None:
    """Flags every trainer takes (they map onto `svvla.train.loop.LoopConfig`)."""
    parser.add_argument("--data", type=Path, nargs="+", required=True, help="demo.hdf5 files or their folders")
    parser.add_argument("--out", type=Path, required=True, help="run folder; rerunning resumes it")
    parser.add_argument("--steps", type=int, default=steps)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lr", type=float, default=lr)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--val-fraction", type=float, default=0.1, help="whole demonstrations held out")
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--save-every", type=int, default=250)
    parser.add_argument("--log-every", type=int, default=25)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    precision = parser.add_mutually_exclusive_group()
    precision.add_argument("--fp32", action="store_true", help="no bf16 autocast (default where bf16 is not native)")
    precision.add_argument("--bf16", action="store_true", help="bf16 autocast (default with AMX or AVX512-BF16)")


def build_parser() -> argparse.ArgumentParser:
    from svvla.sim.simulators import SIMULATORS
    from svvla.sim.tasks import SUITES

    parser = argparse.ArgumentParser(prog="svvla", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    data = commands.add_parser("data", help="demonstration data").add_subparsers(dest="action", required=True)
    collect = data.add_parser("collect", help="record scripted-expert demonstrations (robomimic/LIBERO HDF5)")
    collect.add_argument("--suite", default="pick_place", choices=sorted(SUITES), help="task suite to record")
    collect.add_argument("--task", default=None, help="one task of the suite (default: each episode draws one)")
    collect.add_argument("--episodes", type=int, default=50)
    collect.add_argument("--first-seed", type=int, default=0)
    collect.add_argument("--noise", type=float, default=0.05, help="std of action noise executed (labels stay clean)")
    collect.add_argument(
        "--grasp-offset",
        type=float,
        default=0.0,
        help="off-centre descents: the executed action pushes the descending gripper up to this many metres "
        "off the object, the expert re-centres over the last 3 cm (labels stay clean)",
    )
    collect.add_argument(
        "--dynamic",
        action="store_true",
        help="one seeded perturbation per episode (an object displaced, a grasp that slips, a target moved), "
        "so the learners see the expert recover from them",
    )
    collect.add_argument("--image-size", type=int, default=128)
    collect.add_argument(
        "--policy",
        type=Path,
        default=None,
        help="DAgger: a planner checkpoint drives, the expert labels",
    )
    collect.add_argument("--horizon", type=int, default=8, help="with --policy: actions executed per chunk")
    collect.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the suite's)")
    collect.add_argument(
        "--branch-length",
        type=int,
        default=0,
        help="with --policy: also label every --branch-every-th state with this many actions of the expert run on "
        "from it in a copy of the scene (a whole chunk the planner learns, not only its head)",
    )
    collect.add_argument("--branch-every", type=int, default=4, help="with --branch-length: which states to branch")
    collect.add_argument("--out", type=Path, required=True, help="folder; rerunning resumes it")
    collect.set_defaults(run=_data_collect)

    rollouts = data.add_parser(
        "rollouts", help="the planner's own rollouts, each state labelled with what a fresh plan would change"
    )
    rollouts.add_argument("--planner", type=Path, default=None, help="planner checkpoint folder (runs in-process)")
    rollouts.add_argument(
        "--planner-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="or the planner a server serves (svvla-planner-server at tcp/HOST:PORT): every state's fresh plan "
        "and every executed chunk is a request to it",
    )
    rollouts.add_argument("--planner-model", default="oft", help="with --planner-connect: the model it serves")
    rollouts.add_argument("--server-id", default=None, help="with --planner-connect: this server of a pool")
    rollouts.add_argument(
        "--wait-for-planner", type=float, default=15.0, metavar="SECONDS", help="with --planner-connect: how long"
    )
    rollouts.add_argument(
        "--shard-episodes", type=int, default=1, help="episodes per shard file (an interrupted run loses at most one)"
    )
    rollouts.add_argument("--suite", default="spatial", choices=sorted(SUITES))
    rollouts.add_argument("--episodes", type=int, default=50)
    rollouts.add_argument("--first-seed", type=int, default=50_000, help="0-9999 or 50000-89999")
    rollouts.add_argument("--dynamic", action="store_true", help="one seeded perturbation per episode")
    rollouts.add_argument("--image-size", type=int, default=64, help="frames are stored downsampled to this size")
    rollouts.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the suite's)")
    rollouts.add_argument(
        "--verifier", type=Path, default=None, help="also record this verifier's E_t at every state (to compare)"
    )
    rollouts.add_argument("--gate", type=Path, default=None, help="a replan gate decides the replans (DAgger)")
    rollouts.add_argument("--gate-tau", type=float, default=0.2, help="with --gate: its tau")
    rollouts.add_argument("--gate-miss", type=float, default=0.3, help="with --gate: its calibrated miss rate")
    rollouts.add_argument(
        "--gate-correct", action="store_true", help="with --gate: execute its correction head's actions between replans"
    )
    rollouts.add_argument(
        "--expert-horizon",
        type=int,
        default=16,
        help="also record the fresh plan's and the scripted expert's next this many actions (0: neither)",
    )
    rollouts.add_argument("--out", type=Path, required=True, help="folder; rerunning resumes it")
    rollouts.set_defaults(run=_data_rollouts)

    train = commands.add_parser("train", help="train the models").add_subparsers(dest="model", required=True)
    planner = train.add_parser("planner", help="train the oft planner on demonstrations (OpenVLA-OFT recipe)")
    _add_run_args(planner, steps=3000, lr=5e-4)
    planner.add_argument("--model-config", type=Path, default=None, help="JSON of OFTConfig fields")
    planner.add_argument("--augment-shift", type=int, default=4, help="random image shift in pixels (0: none)")
    planner.add_argument("--head-steps", type=int, default=8, help="first actions of a chunk that weigh more")
    planner.add_argument(
        "--dagger-rows",
        choices=("all", "branched"),
        default="all",
        help="DAgger episodes: train on every state (a plain label supervises a chunk's head) or only on the "
        "branched ones (`svvla data collect --branch-length`)",
    )
    planner.add_argument("--head-weight", type=float, default=3.0, help="their loss weight relative to the rest")
    planner.add_argument(
        "--own-data",
        type=Path,
        nargs="+",
        default=[],
        help="the planner's own closed-loop episodes (svvla data collect --policy P --horizon 1): each successful "
        "one supervises whole chunks with the actions it executed, so chunks learn what later fresh plans do",
    )
    planner.add_argument(
        "--path-weight",
        type=float,
        default=0.0,
        help="weight of the L1 between the position path the chunk's deltas add up to and the demonstration's "
        "(the drift an open-loop chunk accumulates)",
    )
    planner.add_argument(
        "--consistency-weight",
        type=float,
        default=0.0,
        help="weight of the L1 between a chunk's actions 1.. and the next state's chunk's 0.. (the planner's "
        "one-step jitter, which a replan trigger reads as a deviation)",
    )
    planner.add_argument("--init", type=Path, default=None, help="start from this planner checkpoint's weights")
    planner.add_argument(
        "--grow-depth",
        type=int,
        default=0,
        help="with --init: add this many transformer layers below the top one, starting as the identity",
    )
    planner.add_argument("--aux-weight", type=float, default=0.5, help="auxiliary object/target offset loss (0: none)")
    planner.set_defaults(run=_train_planner)

    ar = train.add_parser(
        "ar", help="train the autoregressive planner (on a frozen oft encoder) and its draft model (Spec-VLA baseline)"
    )
    _add_run_args(ar, steps=3000, lr=5e-4)
    ar.add_argument(
        "--init", type=Path, required=True, help="the oft planner whose frozen encoder the ar planner reads"
    )
    ar.add_argument(
        "--horizon", type=int, default=4, help="actions per chunk (the paper's speculative-decoding row: 4)"
    )
    ar.add_argument("--decoder-depth", type=int, default=2, help="layers of the target's causal decoder")
    ar.add_argument("--draft-steps", type=int, default=2000, help="training steps of the draft model (0: none)")
    ar.add_argument("--gamma", type=int, default=4, help="draft tokens per target pass, the checkpoint's default")
    ar.set_defaults(run=_train_ar)

    verifier = train.add_parser("verifier", help="train the verifier against a frozen planner (paper Sec. 3.3)")
    _add_run_args(verifier, steps=2000, lr=8e-4)
    verifier.add_argument("--planner", type=Path, default=None, help="the frozen planner checkpoint folder")
    verifier.add_argument(
        "--planner-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="or the planner a service serves (svvla-planner-server at tcp/HOST:PORT), asked over the protocol",
    )
    verifier.add_argument("--planner-model", default="oft", help="with --planner-connect: the model the service serves")
    verifier.add_argument("--window-stride", type=int, default=4, help="a planning window every N demo steps")
    verifier.add_argument("--no-context", action="store_true", help="ablation: verifier without F0")
    verifier.add_argument("--no-image", action="store_true", help="ablation: verifier without I_t")
    verifier.add_argument(
        "--plan",
        action="store_true",
        help="extension: the verifier also sees the planned action it checks and predicts its correction",
    )
    verifier.add_argument("--vit-tiny", action="store_true", help="the paper's encoder size (ViT-Tiny: 192 x 12)")
    verifier.add_argument(
        "--camera", default="agentview", choices=("agentview", "wrist"), help="the camera I_t comes from"
    )
    verifier.add_argument(
        "--encoder-weights", type=Path, default=None, help="timm-format ViT weights (.safetensors/.pth) for the encoder"
    )
    verifier.add_argument("--freeze-encoder", action="store_true", help="keep the loaded encoder fixed (the paper's)")
    verifier.add_argument(
        "--reference",
        default="expert",
        choices=("expert", "planner"),
        help="the target a'_t learns: the demonstrated action (paper) or the planner's fresh first action there",
    )
    verifier.set_defaults(run=_train_verifier)

    gate = train.add_parser("gate", help="train the replan gate on the planner's labelled rollouts, and calibrate it")
    _add_run_args(gate, steps=3000, lr=5e-4)
    gate.add_argument(
        "--calibration", type=Path, nargs="+", required=True, help="rollout folders of other seeds (thresholds)"
    )
    gate.add_argument(
        "--correct",
        action="store_true",
        help="also train a correction head: the fresh plan's a_0, which the edge executes between replans",
    )
    gate.add_argument(
        "--label",
        default="stale",
        choices=("stale", "corrected", "benefit", "arm"),
        help="a replan is needed where the planned a_t (stale) or, with --correct, the corrected a_t deviates "
        "from the fresh plan by more than tau, or (benefit) where a fresh plan's next --label-horizon actions "
        "stay nearer the scripted expert's course than the chunk's by more than tau, or (arm) where the planned "
        "a_t's arm dimensions alone deviate by more than tau (the gripper left to the correction head)",
    )
    gate.add_argument(
        "--label-horizon", type=int, default=8, help="with --label benefit: how many actions ahead it compares"
    )
    gate.add_argument(
        "--taus", type=float, nargs="+", default=None, help="the replan heads' thresholds (default: --init's)"
    )
    gate.add_argument(
        "--label-window",
        type=int,
        default=1,
        help="a replan is needed where E*_t averaged over this many consecutive states of the chunk exceeds tau",
    )
    gate.add_argument("--init", type=Path, default=None, help="start from this exported gate (fine-tune)")
    gate.set_defaults(run=_train_gate)

    ev = commands.add_parser(
        "eval",
        help="suites x methods x seeds through the real planner and edge; tables "
        "(`svvla eval analyze calls|perturbations|replans RESULTS`: questions asked of a results file)",
    )
    ev.add_argument(
        "--sim",
        choices=list(SIMULATORS),
        default="mujoco",
        help="the tabletop suites (mujoco) or LIBERO's (libero: pip install 'svvla[libero]', docs/libero.md)",
    )
    ev.add_argument(
        "--suites", default=None, help="comma-separated (default: spatial,object,goal; on LIBERO libero_spatial,...)"
    )
    ev.add_argument(
        "--methods",
        default="base-k8,base-k64,sv",
        help="comma-separated (`default`: what svvla-edge runs by default; see svvla.evaluation.methods)",
    )
    ev.add_argument("--episodes", type=int, default=50, help="per suite and method")
    ev.add_argument("--first-seed", type=int, default=10_000, help="held-out seeds start here")
    ev.add_argument("--out", type=Path, required=True, help="folder; rerunning resumes it")
    ev.add_argument("--planner", type=Path, default=None, help="planner checkpoint (default: the shipped one)")
    ev.add_argument(
        "--planner-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="evaluate the planner a server already serves (svvla-planner-server at tcp/HOST:PORT); no local server",
    )
    ev.add_argument(
        "--model",
        "--planner-model",
        dest="model",
        default="oft",
        help="the planner under test: the model a --planner-connect server serves, or a plugin started locally "
        "(a name of the svvla.planners entry points, or module:Class; as svvla-planner-server --model)",
    )
    ev.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a setting of the local plugin planner, repeatable (as svvla-planner-server --option)",
    )
    ev.add_argument("--server-id", default=None, help="with --planner-connect: use this server of the pool only")
    ev.add_argument(
        "--wait-for-planner", type=float, default=30.0, metavar="SECONDS", help="with --planner-connect: how long"
    )
    ev.add_argument(
        "--ar-planner",
        type=Path,
        default=None,
        help="autoregressive planner for ar and spec-decoding (`svvla train ar`; default: the shipped one)",
    )
    ev.add_argument("--verifier", type=Path, default=None, help="verifier checkpoint (default: the shipped one)")
    ev.add_argument("--verifier-no-context", type=Path, default=None, help="for sv-no-context")
    ev.add_argument("--verifier-no-image", type=Path, default=None, help="for sv-no-image")
    ev.add_argument("--verifier-plan", type=Path, default=None, help="for sv-plan (a plan-aware verifier)")
    ev.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override an EdgeConfig field for every method (e.g. gate_miss=0.2); the method's name says so",
    )
    ev.add_argument("--gate", type=Path, default=None, help="for sv-gate (a replan gate, `svvla train gate`)")
    ev.add_argument(
        "--any-planner",
        action="store_true",
        help="run verifiers or gates trained for another planner than the one served (refused by default)",
    )
    ev.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the suite's)")
    ev.add_argument(
        "--no-video", action="store_true", help="skip the rerun of one episode for its timeline PNG and video"
    )
    ev.add_argument(
        "--rerun-all",
        action="store_true",
        help="a Rerun recording of every episode run, in OUT/rerun/ (needs svvla[viz]; open with `svvla view`)",
    )
    ev.add_argument("--dynamic", action="store_true", help="dynamic scenes: one seeded perturbation per episode")
    ev.add_argument(
        "--realtime", action="store_true", help="step at 20 Hz of wall time while the planner computes (stalls counted)"
    )
    ev.add_argument(
        "--planner-latency-ms",
        type=float,
        default=0.0,
        help="the server takes at least this long per pass (paper: 1373)",
    )
    ev.set_defaults(run=_eval)

    ship = commands.add_parser("checkpoints", help="the shipped models and their manifest")
    ship_actions = ship.add_subparsers(dest="action", required=True)
    from svvla.checkpoints import checkpoint_root

    for action, text in (
        ("pack", "copy trained models in and write the manifest"),
        ("results", "record svvla eval folders in the manifest, the models untouched"),
        ("add-gate", "ship a trained replan gate (verifier-gate/) and list it in the manifest"),
        ("add-ar", "ship a trained autoregressive planner (ar-planner/) and list it in the manifest"),
        ("verify", "check the manifest"),
    ):
        sub = ship_actions.add_parser(action, help=text)
        sub.add_argument("--root", type=Path, default=checkpoint_root(), help="checkpoint folder")
        if action == "pack":
            sub.add_argument("--planner", type=Path, required=True, help="exported planner folder")
            sub.add_argument("--verifier", type=Path, required=True, help="exported verifier folder")
            sub.add_argument(
                "--report", action="append", default=[], metavar="NAME=FILE", help="svvla-edge --report JSON"
            )
        if action == "add-gate":
            sub.add_argument("--gate", type=Path, required=True, help="exported gate folder (svvla train gate)")
            sub.add_argument(
                "--operating-point",
                nargs="+",
                metavar="KEY=VALUE",
                default=None,
                help="where svvla-edge runs it by default (tau, gate_miss, replan_backoff, replan_budget, "
                "budget_refill, confirm_tau; the rest as "
                "without), chosen on the selection seeds",
            )
        if action == "add-ar":
            sub.add_argument("--planner", type=Path, required=True, help="exported ar planner (svvla train ar)")
        if action == "results":
            sub.add_argument(
                "--markdown", action="store_true", help="write docs/results.md and the README's headline from it"
            )
        if action in ("pack", "results"):
            sub.add_argument(
                "--eval", action="append", default=[], metavar="NAME=DIR", help="an svvla eval folder (results.jsonl)"
            )
        if action == "pack":
            sub.add_argument(
                "--ablation",
                action="append",
                default=[],
                metavar="VARIANT=DIR",
                help="another verifier variant to ship (no-context=DIR, no-image=DIR, plan=DIR): svvla eval's default",
            )
            sub.add_argument(
                "--keep-results",
                action="append",
                default=[],
                metavar="NAME",
                help="carry this record of the current manifest over unchanged (a model shipped again as it was)",
            )
        sub.set_defaults(run=_checkpoints)

    view = commands.add_parser("view", help="open an episode recording (.rrd) in the Rerun viewer")
    view.add_argument("file", type=Path, help="a recording written by svvla-edge --rerun or svvla eval")
    view.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 instead of a window")
    view.add_argument("--summary", action="store_true", help="list the recording's entities and steps, no viewer")
    view.set_defaults(run=_view)

    router = commands.add_parser("router", help="run a Zenoh router between edges and planner servers")
    from svvla.protocol.router import add_router_args

    add_router_args(router)
    router.set_defaults(run=_router)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    argv = sys.argv[1:] if argv is None else argv
    if argv[:2] == ["eval", "analyze"]:  # questions asked of a results file: a parser of its own
        from svvla.evaluation.analyze import main as analyze

        return analyze(argv[2:])
    args = build_parser().parse_args(argv)
    args.argv = argv  # recorded beside trained weights as the command that made them
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
