"""Where a policy's own rollouts fail, per task: how many episodes brought the open gripper low and
within 2 cm of the object to pick (reached), lifted that object at least 3 cm (lifted), and
succeeded. Reads policy-driven datasets (`svvla data collect --policy P`), which keep failed
episodes and their MuJoCo states.

    python bench/rollout_outcomes.py --data runs/check/spatial runs/check/object runs/check/goal

For tasks that push or open rather than pick, "lifted" stays near zero by design.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, nargs="+", required=True, help="policy-driven datasets")
    parser.add_argument("--low", type=float, default=0.11, help="gripper height (m) counted as low")
    args = parser.parse_args()
    from svvla.train.data import load_demos
    from svvla.train.planner import replayed_offsets
    from svvla.train.privileged import OFFSET_SCALE

    counts: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0, 0])  # episodes, reached, lifted, succeeded
    demos = load_demos(args.data)
    for demo, offsets in zip(demos, replayed_offsets(demos), strict=True):
        off = offsets * OFFSET_SCALE  # object - gripper, metres
        xy = np.linalg.norm(off[:, :2], axis=1)
        reached = bool(((xy < 0.02) & (demo.proprio[:, 2] < args.low)).any())
        object_z = demo.proprio[:, 2] + off[:, 2]
        lifted = bool((object_z - object_z[0] > 0.03).any())
        row = counts[f"{demo.suite}/{demo.task}"]
        for i, flag in enumerate((True, reached, lifted, demo.success)):
            row[i] += int(flag)
    print(f"{'task':<40} {'episodes':>8} {'reached':>8} {'lifted':>8} {'success':>8}")
    for task, (n, reached, lifted, ok) in sorted(counts.items()):
        print(f"{task:<40} {n:>8} {reached:>8} {lifted:>8} {ok:>8}")
    total = np.sum(list(counts.values()), axis=0)
    print(f"{'all':<40} {total[0]:>8} {total[1]:>8} {total[2]:>8} {total[3]:>8}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
