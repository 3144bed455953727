"""Scripted expert success rate over seeded episodes (physics only; rendering does not change it).

python bench/expert.py [--episodes 200] [--noise 0.0] [--first-seed 1000]
"""

from __future__ import annotations

import argparse
import sys
import time

from svvla.sim.env import TabletopEnv
from svvla.sim.expert import ExpertConfig, run_expert


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="pick_place")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=1000)
    parser.add_argument("--noise", type=float, default=0.0, help="std of action noise on position dims")
    args = parser.parse_args()
    env = TabletopEnv(task=args.task, render_images=False)
    start = time.perf_counter()
    results = [
        run_expert(env, s, ExpertConfig(noise=args.noise))
        for s in range(args.first_seed, args.first_seed + args.episodes)
    ]
    env.close()
    ok = [steps for success, steps in results if success]
    failed = [
        s
        for s, (success, _) in zip(range(args.first_seed, args.first_seed + args.episodes), results, strict=True)
        if not success
    ]
    print(
        f"task {args.task}, noise {args.noise}: success {len(ok)}/{len(results)} = {len(ok) / len(results):.1%}, "
        f"mean steps of successes {sum(ok) / max(len(ok), 1):.1f}, {time.perf_counter() - start:.1f} s"
    )
    if failed:
        print(f"failed seeds: {failed[:20]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
