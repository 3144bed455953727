"""How far do a planner's fresh plans lie from its chunks, by the chunk's age? Read from `svvla data rollouts`
folders (each state's E*_t and the index of the action it compares); also how many rollouts succeeded.

A chunk's second action compared with the next state's fresh plan is the planner's one-step jitter, which a
replan trigger reads as deviation at every age. With `--benefit H` (rollouts that record the expert's course),
also what a replan buys over the next H actions (`svvla.train.gate.replan_benefit`) by age, and how often it
exceeds `--benefit-tau`.

    python research/deviation_by_age.py runs/roll21/train-{static,dynamic}-{spatial,object,goal}
    python research/deviation_by_age.py runs/rollx/train-{static,dynamic}-{spatial,object,goal} --benefit 8
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from svvla.train.gate import load_rollouts, replan_benefit

AGES = ((1, 1), (2, 2), (3, 4), (5, 8), (9, 16), (17, 32), (33, 63))


def successes(folder: Path) -> tuple[int, int]:
    """(succeeded, episodes) over a rollout folder's shards."""
    done = [np.load(shard)["success"] for shard in sorted(folder.glob("shard-*.npz"))]
    flags = np.concatenate(done) if done else np.zeros(0, bool)
    return int(flags.sum()), len(flags)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("rollouts", type=Path, nargs="+", help="svvla data rollouts folders")
    parser.add_argument("--benefit", type=int, default=0, help="also a replan's benefit over this many actions")
    parser.add_argument("--benefit-tau", type=float, default=0.6)
    args = parser.parse_args()
    for folder in args.rollouts:
        ok, n = successes(folder)
        print(f"{folder}: {ok} of {n} rollouts succeeded")
    data = load_rollouts(args.rollouts)
    index, dev = data["index"], data["deviation"]
    print(f"{len(dev)} states; over tau 0.2: {(dev > 0.2).mean():.1%}")
    bought = replan_benefit(data, args.benefit) if args.benefit else None
    if bought is not None:
        share = (bought > args.benefit_tau).mean()
        print(
            f"benefit over {args.benefit} actions: over {args.benefit_tau:g} at {share:.1%} of states; "
            f"correlation with E* {np.corrcoef(bought, dev)[0, 1]:.2f}"
        )
    for lo, hi in AGES:
        at = (index >= lo) & (index <= hi)
        d = dev[at]
        line = (
            f"index {lo}-{hi}: {at.sum()} states, mean E* {d.mean():.3f}, median {np.median(d):.3f}, "
            f"over 0.1 {(d > 0.1).mean():.0%}, over 0.2 {(d > 0.2).mean():.0%}"
        )
        if bought is not None:
            b = bought[at]
            line += f"; benefit mean {b.mean():.3f}, over {args.benefit_tau:g} {(b > args.benefit_tau).mean():.0%}"
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
