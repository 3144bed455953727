"""`svvla`: umbrella command for the project's offline jobs (`svvla data collect`, ...)."""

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
            task=args.suite,
            episodes=args.episodes,
            first_seed=args.first_seed,
            noise=args.noise,
            image_size=args.image_size,
        )
        collect(config, progress=lambda line: print(line, flush=True))
    except ValueError as exc:
        print(f"svvla data collect: {exc}", file=sys.stderr)
        return 2
    return 0


def build_parser() -> argparse.ArgumentParser:
    from svvla.sim.tasks import TASKS

    parser = argparse.ArgumentParser(prog="svvla", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    data = commands.add_parser("data", help="demonstration data").add_subparsers(dest="action", required=True)
    collect = data.add_parser("collect", help="record scripted-expert demonstrations (robomimic/LIBERO HDF5)")
    collect.add_argument("--suite", default="pick_place", choices=sorted(TASKS), help="task family to record")
    collect.add_argument("--episodes", type=int, default=50)
    collect.add_argument("--first-seed", type=int, default=0)
    collect.add_argument("--noise", type=float, default=0.05, help="std of action noise executed (labels stay clean)")
    collect.add_argument("--image-size", type=int, default=128)
    collect.add_argument("--out", type=Path, required=True, help="folder; rerunning resumes it")
    collect.set_defaults(run=_data_collect)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
