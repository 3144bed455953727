"""The gate's rollouts through a served planner against in-process, side by side: episodes per minute and
planner passes per episode (the same planner, the same seeds; the shipped one served on loopback by
`svvla-planner-server` in its own process, standing in for a remote VLA).

    python bench/rollouts.py --episodes 6 --suite goal
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def passes(progress_line: str) -> str:
    """'N planner passes an episode' from the collector's last progress line."""
    found = re.search(r"(\d+) planner passes an episode", progress_line)
    return found.group(0) if found else "?"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--suite", default="goal")
    p.add_argument("--first-seed", type=int, default=50_000)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--planner", type=Path, default=None, help="default: the shipped one")
    args = p.parse_args()
    from svvla.checkpoints import default_planner_checkpoint
    from svvla.client.local_planner import LocalPlanner
    from svvla.train.rollouts import RolloutConfig, collect_rollouts

    planner = args.planner or default_planner_checkpoint()
    assert planner is not None, "no planner shipped: give --planner"
    lines: list[str] = []
    common = dict(suite=args.suite, episodes=args.episodes, first_seed=args.first_seed, max_steps=args.max_steps)
    with tempfile.TemporaryDirectory() as tmp, LocalPlanner(["--checkpoint", str(planner), "--threads", "1"]) as server:
        timings = {}
        for name, where in (("in-process", {"planner": planner}), ("served", {"planner_connect": (server.endpoint,)})):
            start = time.perf_counter()
            collect_rollouts(RolloutConfig(out=Path(tmp) / name, **where, **common), progress=lines.append)
            timings[name] = time.perf_counter() - start
            print(
                f"{name:10s}: {args.episodes} episodes in {timings[name]:.1f} s = "
                f"{60 * args.episodes / timings[name]:.1f} episodes/min; {lines[-1].split(', ')[-1]}",
                flush=True,
            )
    print(f"served / in-process episodes per minute: {timings['in-process'] / timings['served']:.2f}")


if __name__ == "__main__":
    main()
