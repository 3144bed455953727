"""What a trained planner has learnt, on held-out demonstrations: L1 (normalised actions) by position
t in the chunk and by action dimension, and with its inputs taken away: instructions shuffled across
the batch (does it read the instruction?), images blanked (does it look?).

    python research/planner_probe.py --planner runs/planner/planner --data data/spatial data/object data/goal

Uses the checkpoint's own validation split (same seed and fraction as its training record), or with
`--all` every episode of `--data` (data the planner never saw: fresh seeds, another policy's DAgger
episodes; of a DAgger episode only the first 8 labels of a chunk are the expert's, so read t < 8).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planner", type=Path, required=True, help="exported planner folder")
    parser.add_argument("--data", type=Path, nargs="+", required=True)
    parser.add_argument("--samples", type=int, default=512)
    parser.add_argument("--all", action="store_true", help="every episode of --data, not the validation split")
    args = parser.parse_args()
    from svvla.server.oft import OFTPlanner
    from svvla.train.data import load_demos, split_by_demo
    from svvla.train.planner import Batches

    torch.set_num_threads(1)
    planner = OFTPlanner.load(args.planner)
    record = json.loads((args.planner / "config.json").read_text()).get("training", {})
    fraction = record.get("val_demonstrations", 1) / max(record.get("demonstrations", 10), 1)
    demos = load_demos(args.data)
    val = demos if args.all else split_by_demo(demos, round(fraction, 3) or 0.1, record.get("seed", 0))[1]
    batches = Batches(val, planner.cfg, planner.norm)
    rows = batches.rows[np.linspace(0, len(batches.rows) - 1, min(args.samples, len(batches.rows))).astype(int)]
    images, words, proprio, targets, *_ = batches.make(rows)
    model = planner.model.eval()
    with torch.no_grad():
        err = (model(images, words, proprio)[0] - targets).abs()
        shuffled = words[torch.randperm(len(words), generator=torch.Generator().manual_seed(0))]
        err_words = (model(images, shuffled, proprio)[0] - targets).abs()
        blank = {k: torch.zeros_like(v) for k, v in images.items()}
        err_blank = (model(blank, words, proprio)[0] - targets).abs()
    k = err.shape[1]
    print(f"{len(val)} {'' if args.all else 'held-out '}demonstrations, {len(rows)} windows")
    print("L1 by t:        " + "  ".join(f"t{t}: {err[:, t].mean():.3f}" for t in (0, 1, 3, 7, 15, 31, k - 1) if t < k))
    print("L1 t<8 by dim:  " + "  ".join(f"{d}: {err[:, :8, d].mean():.3f}" for d in range(err.shape[2])))
    print(
        f"L1 t<8: {err[:, :8].mean():.3f}; instructions shuffled {err_words[:, :8].mean():.3f}; "
        f"images blanked {err_blank[:, :8].mean():.3f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
