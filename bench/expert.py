"""Scripted expert success rate per task over seeded episodes (physics only; rendering does not
change it). Goal: every task of every suite >= 95%.

    python bench/expert.py [--suites spatial,object,goal] [--episodes 40] [--noise 0.0] [--first-seed 1000] [--dynamic]

`--episodes` is per task.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter

from svvla.sim.env import TabletopEnv
from svvla.sim.expert import ExpertConfig, run_expert


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suites", default="spatial,object,goal")
    parser.add_argument("--episodes", type=int, default=40, help="episodes per task")
    parser.add_argument("--first-seed", type=int, default=1000)
    parser.add_argument("--noise", type=float, default=0.0, help="std of action noise on position dims")
    parser.add_argument("--dynamic", action="store_true", help="one seeded perturbation per episode")
    args = parser.parse_args()
    worst = 1.0
    for suite in args.suites.split(","):
        for task in TabletopEnv(suite, render_images=False).suite.tasks:
            env = TabletopEnv(suite, task, render_images=False, dynamic=args.dynamic)
            start = time.perf_counter()
            seeds = range(args.first_seed, args.first_seed + args.episodes)
            results, kinds = [], Counter()
            for s in seeds:
                results.append(run_expert(env, s, ExpertConfig(noise=args.noise)))
                if env.perturber is not None:
                    event = env.perturber.event
                    kinds[("skipped " if event is None or "skipped" in event else "") + env.perturber.p.kind] += 1
            env.close()
            ok = [steps for success, steps in results if success]
            failed = [s for s, (success, _) in zip(seeds, results, strict=True) if not success]
            rate = len(ok) / len(results)
            worst = min(worst, rate)
            print(
                f"{suite}/{task}, noise {args.noise}: {len(ok)}/{len(results)} = {rate:.1%}, "
                f"mean steps {sum(ok) / max(len(ok), 1):.0f}, {time.perf_counter() - start:.1f} s"
                + (f"; failed seeds {failed[:10]}" if failed else "")
                + (f"; perturbations {dict(sorted(kinds.items()))}" if kinds else ""),
                flush=True,
            )
    print(f"worst task: {worst:.1%} (goal >= 95%)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
