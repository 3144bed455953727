"""Does the planner see how far off the object its gripper is when it closes? At the last four steps
up to each episode's first close command, the true horizontal offset of the instructed object from
the gripper (replayed MuJoCo states) beside the error of the planner's auxiliary head, which was
trained to regress exactly that offset (`svvla.train.privileged`).

    python research/grasp_perception.py --planner runs/planner/planner --data runs/check_S ...   # its own rollouts
    python research/grasp_perception.py --planner runs/planner/planner --data data/fresh/S ...   # expert episodes

An error about as large as the true offset in the planner's own rollouts, small on the expert's, says
it has learnt "the gripper is centred when it closes" rather than to see the offset: the expert's
demonstrations never close off-centre (`svvla data collect --grasp-offset` records such states).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planner", type=Path, required=True, help="exported planner folder (with an aux head)")
    parser.add_argument("--data", type=Path, nargs="+", required=True, help="datasets with MuJoCo states")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    from svvla.server.oft import OFTPlanner
    from svvla.train.data import load_demos
    from svvla.train.planner import Batches, replayed_offsets
    from svvla.train.privileged import OFFSET_SCALE

    torch.set_num_threads(args.threads)
    planner = OFTPlanner.load(args.planner)
    if not planner.cfg.aux_dim:
        parser.error(f"{args.planner} has no auxiliary head")
    demos = load_demos(args.data)
    batches = Batches(demos, planner.cfg, planner.norm, 0, replayed_offsets(demos))
    truth, error = [], []
    for d, demo in enumerate(demos):
        ran = demo.ran
        closes = np.nonzero((ran[1:, 6] > 0) & (ran[:-1, 6] <= 0))[0] + 1
        if not len(closes):
            continue
        rows = np.array([(d, t) for t in range(max(0, closes[0] - 3), closes[0] + 1)])
        images, words, proprio, _, offsets, *_ = batches.make(rows)
        with torch.inference_mode():
            aux = planner.model(images, words, proprio, with_aux=True)[-1].float().numpy()
        true_xy = offsets.numpy()[:, :2]
        truth.append(np.abs(true_xy).mean(0))
        error.append(np.abs(aux[:, :2] - true_xy).mean(0))
    if not truth:
        parser.error("no episode of --data closes the gripper")
    mm = OFFSET_SCALE * 1000
    t, e = np.median(truth, axis=0) * mm, np.median(error, axis=0) * mm
    print(f"{len(truth)} grasps; median over episodes (mm), x (along the finger pads) / y (closing direction):")
    print(f"  true offset of the object from the gripper  {t[0]:5.1f} / {t[1]:4.1f}")
    print(f"  planner's auxiliary estimate, its error     {e[0]:5.1f} / {e[1]:4.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
