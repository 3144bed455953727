"""Training frames held compressed (`train/data.py`'s `Frames`, the default) against decoded uint8
arrays: bytes held for the camera frames, time to build a planner batch from each (same rows, same
generator, so the batches are identical — checked), and one planner training step (forward,
backward, AdamW, bf16 autocast as `svvla train planner` runs it) for scale.

    python research/frame_memory.py --data runs/suites/spatial runs/suites/object runs/suites/goal

Prints the memory ratio and the batch-building overhead as a share of a training step.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, nargs="+", required=True, help="recorded datasets")
    parser.add_argument("--planner", type=Path, default=None, help="planner checkpoint (default: shipped)")
    parser.add_argument("--batches", type=int, default=30, help="batches timed per representation")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1, help="torch threads for the training step")
    args = parser.parse_args()
    import torch
    from svvla.checkpoints import default_planner_checkpoint
    from svvla.server.oft import OFTPlanner
    from svvla.train.data import Frames, load_demos
    from svvla.train.planner import Batches, chunk_weights, planner_loss

    torch.set_num_threads(args.threads)
    planner = OFTPlanner.load(args.planner or default_planner_checkpoint())
    compressed = load_demos(args.data)
    decoded = [
        dataclasses.replace(d, images={c: np.stack([f[t] for t in range(len(f))]) for c, f in d.images.items()})
        for d in compressed
    ]
    held = sum(
        sum(map(len, f.blobs)) if isinstance(f, Frames) else f.nbytes for d in compressed for f in d.images.values()
    )
    full = sum(f.nbytes for d in decoded for f in d.images.values())
    print(f"{len(compressed)} demonstrations, {sum(len(d.actions) for d in compressed)} steps")
    print(f"frames held: compressed {held / 2**20:.0f} MiB, decoded {full / 2**20:.0f} MiB ({full / held:.1f}x)")

    sets = {
        name: Batches(demos, planner.cfg, planner.norm)
        for name, demos in (("compressed", compressed), ("decoded", decoded))
    }
    rows = sets["decoded"].rows[
        np.random.default_rng(0).integers(0, len(sets["decoded"].rows), (args.batches, args.batch_size))
    ]
    times: dict[str, float] = {}
    for name, batches in sets.items():
        start = time.perf_counter()
        for r in rows:
            batches.make(r)
        times[name] = (time.perf_counter() - start) / args.batches
    a, b = sets["compressed"].make(rows[0]), sets["decoded"].make(rows[0])
    if not all(torch.equal(a[0][c], b[0][c]) for c in a[0]):
        print("batches differ between the two representations", file=sys.stderr)
        return 1

    model = planner.model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-5)
    weights = chunk_weights(planner.cfg.chunk_size, 8, 3.0)
    step_times = []
    for r in rows[: min(5, len(rows))]:
        batch = sets["decoded"].make(r)
        start = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss, _ = planner_loss(model, batch, weights, 0.5)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step_times.append(time.perf_counter() - start)
    step = float(np.median(step_times))
    extra = times["compressed"] - times["decoded"]
    print(
        f"batch of {args.batch_size}: compressed {times['compressed'] * 1e3:.1f} ms, "
        f"decoded {times['decoded'] * 1e3:.1f} ms"
    )
    print(f"training step (median of {len(step_times)}, {args.threads} thread(s)): {step * 1e3:.0f} ms")
    print(
        f"compressed frames cost {extra * 1e3:.1f} ms a batch: {100 * extra / (step + times['decoded']):.1f}% of a step"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
