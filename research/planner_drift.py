"""How far a planner's open-loop chunks drift from the demonstrated path, on held-out demonstrations:
the planner trainer's validation terms (`val_l1`, `val_l1_head`, `val_path_l1`) for any checkpoint,
over the validation split a `svvla train planner` run with the same data and seed holds out.

    python research/planner_drift.py --planner checkpoints/planner --data data/spatial data/object data/goal
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from svvla.server.oft import OFTPlanner
from svvla.train.data import load_demos, split_by_demo
from svvla.train.planner import Batches, chunk_weights, evaluate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planner", type=Path, required=True)
    parser.add_argument("--data", type=Path, nargs="+", required=True)
    parser.add_argument("--val-fraction", type=float, default=0.1, help="as the training run's")
    parser.add_argument("--seed", type=int, default=0, help="as the training run's")
    args = parser.parse_args()
    torch.set_num_threads(1)
    planner = OFTPlanner.load(args.planner)
    _, val = split_by_demo(load_demos(args.data), args.val_fraction, args.seed)
    planner.model.eval()
    with torch.no_grad():
        terms = evaluate(planner.model, Batches(val, planner.cfg, planner.norm), chunk_weights(64, 8, 1.0), 0.0)
    print(json.dumps({"planner": str(args.planner), "demonstrations": len(val), **terms}, indent=1))


if __name__ == "__main__":
    main()
