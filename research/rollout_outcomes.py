"""Where a policy's own rollouts fail, per task: how many episodes brought the open gripper low and
within 2 cm of the object to pick (reached), lifted that object at least 3 cm (lifted), dropped it
back onto the table while the executed gripper command stayed "closed" (slipped: the grasp did not
hold), and succeeded. Then, for lifts that slipped and lifts that held, how far off centre the
object sat between the fingers when it left the table (x: along the finger pads, which the front
camera sees as depth; y: the closing direction). Reads policy-driven datasets (`svvla data collect
--policy P`), which keep failed episodes, their MuJoCo states and the executed actions.

    python research/rollout_outcomes.py --data runs/check/spatial runs/check/object runs/check/goal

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

    counts: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0, 0, 0])  # episodes, reached, lifted, slipped, succeeded
    lift_offsets: dict[str, list[np.ndarray]] = {"slipped": [], "held": []}
    demos = load_demos(args.data)
    for demo, offsets in zip(demos, replayed_offsets(demos), strict=True):
        off = offsets * OFFSET_SCALE  # object - gripper, metres
        xy = np.linalg.norm(off[:, :2], axis=1)
        reached = bool(((xy < 0.02) & (demo.proprio[:, 2] < args.low)).any())
        object_z = demo.proprio[:, 2] + off[:, 2]
        above = object_z - object_z[0] > 0.03
        lifted = bool(above.any())
        slipped = False
        if lifted:
            lift = int(np.argmax(above))
            back = np.nonzero(object_z[lift:] - object_z[0] < 0.01)[0]
            slipped = bool(len(back)) and bool((demo.ran[lift : lift + back[0] + 1, 6] > 0).all())
            lift_offsets["slipped" if slipped else "held"].append(np.abs(off[lift, :2]))
        row = counts[f"{demo.suite}/{demo.task}"]
        for i, flag in enumerate((True, reached, lifted, slipped, demo.success)):
            row[i] += int(flag)
    columns = ("episodes", "reached", "lifted", "slipped", "success")
    print(f"{'task':<40}" + "".join(f" {c:>8}" for c in columns))
    for task, row in sorted(counts.items()):
        print(f"{task:<40}" + "".join(f" {v:>8}" for v in row))
    total = np.sum(list(counts.values()), axis=0)
    print(f"{'all':<40}" + "".join(f" {v:>8}" for v in total))
    print("\nobject offset from the gripper when it left the table, median |x| / |y| (mm):")
    for kind, rows in lift_offsets.items():
        if rows:
            med = np.median(np.array(rows), axis=0) * 1000
            print(f"  {kind:<8} {len(rows):>4} lifts   {med[0]:5.1f} / {med[1]:4.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
