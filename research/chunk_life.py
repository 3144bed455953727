"""A planner's chunk life on demonstrations (`svvla.train.chunk_life`): what `svvla train planner` reports
at the end of a run, for any checkpoint and data.

    python research/chunk_life.py --planner checkpoints/planner --data data/spatial data/object data/goal
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from svvla.server.oft import OFTPlanner
from svvla.train.chunk_life import chunk_life
from svvla.train.data import load_demos, observation


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planner", type=Path, required=True)
    parser.add_argument("--data", type=Path, nargs="+", required=True)
    parser.add_argument("--tau", type=float, default=0.2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    planner = OFTPlanner.load(args.planner)
    demos = load_demos(args.data)
    episodes = [[observation(d, t) for t in range(len(d.actions))] for d in demos]
    low, high = np.asarray(planner.norm.action_low), np.asarray(planner.norm.action_high)
    out = chunk_life(lambda obs: planner.plan(obs).actions, episodes, low, high, tau=args.tau)
    print(json.dumps({"planner": str(args.planner), "demonstrations": len(demos), **out}, indent=1))


if __name__ == "__main__":
    main()
