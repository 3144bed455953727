"""How far do a planner's fresh plans lie from its chunks, by the chunk's age? Read from `svvla data rollouts`
folders (each state's E*_t and the index of the action it compares); also how many rollouts succeeded.

A chunk's second action compared with the next state's fresh plan is the planner's one-step jitter, which a
replan trigger reads as deviation at every age.

    python research/deviation_by_age.py runs/roll21/train-{static,dynamic}-{spatial,object,goal}
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from svvla.train.gate import load_rollouts

AGES = ((1, 1), (2, 2), (3, 4), (5, 8), (9, 16), (17, 32))


def successes(folder: Path) -> tuple[int, int]:
    """(succeeded, episodes) over a rollout folder's shards."""
    done = [np.load(shard)["success"] for shard in sorted(folder.glob("shard-*.npz"))]
    flags = np.concatenate(done) if done else np.zeros(0, bool)
    return int(flags.sum()), len(flags)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("rollouts", type=Path, nargs="+", help="svvla data rollouts folders")
    args = parser.parse_args()
    for folder in args.rollouts:
        ok, n = successes(folder)
        print(f"{folder}: {ok} of {n} rollouts succeeded")
    data = load_rollouts(args.rollouts)
    index, dev = data["index"], data["deviation"]
    print(f"{len(dev)} states; over tau 0.2: {(dev > 0.2).mean():.1%}")
    for lo, hi in AGES:
        at = (index >= lo) & (index <= hi)
        d = dev[at]
        print(
            f"index {lo}-{hi}: {at.sum()} states, mean E* {d.mean():.3f}, median {np.median(d):.3f}, "
            f"over 0.1 {(d > 0.1).mean():.0%}, over 0.2 {(d > 0.2).mean():.0%}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
