"""How well planners fit the expert's labels on a trainer's validation split, demonstrations and
policy-driven (DAgger) episodes apart: chunk L1 (normalised actions) by action dimension, over the steps
the trainer supervises (a DAgger state's chunk head, or its whole branch where it was branched).

    python research/dagger_fit.py --planners checkpoints/planner runs/planner20/planner --data runs/cdata/* runs/bdata/*
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from svvla.server.oft import OFTPlanner
from svvla.train.data import load_demos, split_by_demo
from svvla.train.planner import Batches


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planners", type=Path, nargs="+", required=True)
    parser.add_argument("--data", type=Path, nargs="+", required=True)
    parser.add_argument("--seed", type=int, default=0, help="the trainer's --seed (its split)")
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--samples", type=int, default=512)
    args = parser.parse_args()
    torch.set_num_threads(2)
    val = split_by_demo(load_demos(args.data), args.val_fraction, args.seed)[1]
    for path in args.planners:
        planner = OFTPlanner.load(path)
        model = planner.model.eval()
        for driver in sorted({d.driver for d in val}):
            group = [d for d in val if d.driver == driver]
            batches = Batches(group, planner.cfg, planner.norm)
            total, count = np.zeros(planner.cfg.action_dim), 0.0
            with torch.no_grad():
                for rows in batches.fixed(args.samples):
                    images, words, proprio, targets, _, mask, _ = batches.make(rows)
                    err = (model(images, words, proprio)[0] - targets).abs() * mask[..., None]
                    total += err.sum((0, 1)).numpy()
                    count += mask.sum().item()
            dims = " ".join(f"{v:.3f}" for v in total / count)
            print(f"{path}  {driver} ({len(group)} episodes): L1 by dimension {dims}")


if __name__ == "__main__":
    main()
