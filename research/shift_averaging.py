"""Does averaging a planner's chunks over shifted views (test-time augmentation), or over planners, lengthen chunk life?

Each plan is the mean of the planner's chunks for the images shifted by the given pixel offsets (edge-padded, as
the trainer's `--augment-shift` shifts them), so the chunk and every later fresh plan are averaged alike. Prints
`svvla.train.chunk_life` on the demonstrations for the plain planner and for each set of shifts, at each tau, and how
far the averaging moves a chunk (`mean_change`, beside the mean size of an action value, `mean_action`). With
`--ensemble P ...` it also gives each of those planners alone and the mean of all their chunks with `--planner`'s
(an ensemble: each plan then costs one pass of every member).

    python research/shift_averaging.py --planner checkpoints/planner --data data/spatial data/object data/goal \\
        [--ensemble runs/planner25/planner runs/planner27/planner]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from svvla.protocol import Observation
from svvla.server.oft import OFTPlanner
from svvla.train.chunk_life import life_of_chunks, plan_states
from svvla.train.data import load_demos, observation

SHIFTS = {
    "plain": [(0, 0)],
    "cross5": [(0, 0), (2, 0), (-2, 0), (0, 2), (0, -2)],
    "grid9": [(x, y) for x in (-2, 0, 2) for y in (-2, 0, 2)],
}


def shifted(images: torch.Tensor, dx: int, dy: int) -> torch.Tensor:
    """(B, 3, H, W) moved by (dx, dy) pixels, the edge pixels repeated into the gap."""
    s = max(abs(dx), abs(dy))
    if not s:
        return images
    h, w = images.shape[-2:]
    padded = torch.nn.functional.pad(images, (s, s, s, s), mode="replicate")
    return padded[..., s + dy : s + dy + h, s + dx : s + dx + w]


def averaged(planner: OFTPlanner, shifts: Sequence[tuple[int, int]]) -> Callable[[Sequence[Observation]], np.ndarray]:
    """A chunk function: the planner's unnormalised chunks, averaged (in normalised space) over `shifts`."""

    @torch.inference_mode()
    def plan(observations: Sequence[Observation]) -> np.ndarray:
        images, words, proprio = planner.preprocess(observations)
        chunks = [
            planner.model({cam: shifted(img, dx, dy) for cam, img in images.items()}, words, proprio)[0]
            for dx, dy in shifts
        ]
        return planner.unnormalize(torch.stack(chunks).mean(0).float().numpy())

    return plan


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planner", type=Path, required=True)
    parser.add_argument("--data", type=Path, nargs="+", required=True)
    parser.add_argument("--taus", type=float, nargs="+", default=[0.1, 0.2])
    parser.add_argument("--ensemble", type=Path, nargs="*", default=[], help="more planners to average with")
    args = parser.parse_args()
    torch.set_num_threads(2)
    planner = OFTPlanner.load(args.planner)
    demos = load_demos(args.data)
    episodes = [[observation(d, t) for t in range(len(d.actions))] for d in demos]
    low, high = np.asarray(planner.norm.action_low), np.asarray(planner.norm.action_high)
    print(f"{len(demos)} demonstrations, {sum(map(len, episodes))} states", flush=True)
    lengths = [len(e) for e in episodes]
    sets = {name: plan_states(averaged(planner, shifts), episodes) for name, shifts in SHIFTS.items()}
    if args.ensemble:
        members = [sets["plain"]]
        for path in args.ensemble:
            members.append(plan_states(averaged(OFTPlanner.load(path), SHIFTS["plain"]), episodes))
            sets[f"planner {path}"] = members[-1]
        sets[f"ensemble of {len(members)}"] = np.mean(members, axis=0)
    plain = sets["plain"]
    for name, chunks in sets.items():
        # how much the averaging moves a chunk, against the size of its actions (both in the action's units)
        change = {"mean_change": float(np.abs(chunks - plain).mean()), "mean_action": float(np.abs(plain).mean())}
        for tau in args.taus:
            life = life_of_chunks(chunks, lengths, low, high, tau=tau)
            print(json.dumps({"views": name, **{k: round(v, 4) for k, v in {**change, **life}.items()}}), flush=True)


if __name__ == "__main__":
    main()
