"""A planner's chunk life on demonstrations (`svvla.train.chunk_life`): what `svvla train planner` reports
at the end of a run, for any checkpoint and data.

    python research/chunk_life.py --planner checkpoints/planner --data data/spatial data/object data/goal

`--val-split SEED` keeps only the demonstrations `svvla train planner --seed SEED` held out of that data
(to compare a fine-tune with its starting point on the same states); the result is given for the
expert's demonstrations and the policy-driven (DAgger) episodes apart, whose states are a planner's own.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from svvla.server.oft import OFTPlanner
from svvla.train.chunk_life import chunk_life
from svvla.train.data import load_demos, observation, split_by_demo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planner", type=Path, required=True)
    parser.add_argument("--data", type=Path, nargs="+", required=True)
    parser.add_argument("--tau", type=float, default=0.2)
    parser.add_argument("--val-split", type=int, default=None, metavar="SEED", help="only the held-out split")
    parser.add_argument("--val-fraction", type=float, default=0.1)
    args = parser.parse_args()
    torch.set_num_threads(1)
    planner = OFTPlanner.load(args.planner)
    demos = load_demos(args.data)
    if args.val_split is not None:
        demos = split_by_demo(demos, args.val_fraction, args.val_split)[1]
    low, high = np.asarray(planner.norm.action_low), np.asarray(planner.norm.action_high)
    report: dict = {"planner": str(args.planner), "tau": args.tau}
    for driver in sorted({d.driver for d in demos}):
        group = [d for d in demos if d.driver == driver]
        episodes = [[observation(d, t) for t in range(len(d.actions))] for d in group]
        out = chunk_life(lambda obs: planner.plan(obs).actions, episodes, low, high, tau=args.tau)
        report[driver] = {"demonstrations": len(group), **out}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
