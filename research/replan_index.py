"""Where a verified method's checks and replans fall inside its chunks, from an eval's results file.

For each sv-family method in `results.jsonl`: the checks grouped by the checked action's index in
its chunk (1, 2-7, 8-15, 16-31, 32-63), how many there are, the share whose E_t exceeds the method's
tau (a replan), and their median E_t. A verifier that tells stale from fresh rejects few checks at
index 1 (a chunk planned from the current observation) and more further in; one that rejects most
index-1 checks drives sv into a replan loop, one planned action per planner call (the share of chunks
that ran a single action, printed below each table).

    python research/replan_index.py --results runs/eval9/results.jsonl
    python research/replan_index.py --results runs/eval9/results.jsonl --pair base-k8 sv-every8

`--pair A B` also lists the seeds A solves and B does not, with the number of actions of B's first
chunk that ran before its first replan (or its second planner call).
"""

from __future__ import annotations

import argparse
import bisect
import json
from collections import defaultdict
from itertools import pairwise
from pathlib import Path

import numpy as np

BINS = ((1, 1), (2, 7), (8, 15), (16, 31), (32, 63))


def chunk_indices(verify_steps: list[int], chunk_steps: list[int]) -> list[int]:
    """Index of each checked step inside the chunk it checked: the latest chunk started before it (a
    replan at step s starts a new chunk at s, after the check that rejected the old one)."""
    out = []
    for step in verify_steps:
        i = bisect.bisect_left(chunk_steps, step) - 1
        out.append(step - chunk_steps[i] if i >= 0 else step)
    return out


def index_table(episodes: list[dict], tau: float) -> list[tuple[str, int, float, float]]:
    """(bin label, checks, share above tau, median E_t) per index bin, over `episodes`."""
    by_bin: dict[int, list[float]] = defaultdict(list)
    for ep in episodes:
        for idx, dev in zip(chunk_indices(ep["verify_steps"], ep["chunk_steps"]), ep["deviations"], strict=True):
            for b, (lo, hi) in enumerate(BINS):
                if lo <= idx <= hi:
                    by_bin[b].append(dev)
    rows = []
    for b, (lo, hi) in enumerate(BINS):
        devs = np.array(by_bin[b])
        label = f"{lo}" if lo == hi else f"{lo}-{hi}"
        if len(devs):
            rows.append((label, len(devs), float((devs > tau).mean()), float(np.median(devs))))
        else:
            rows.append((label, 0, float("nan"), float("nan")))
    return rows


def chunk_lengths(ep: dict) -> list[int]:
    """Actions each of the episode's chunks ran before the next one started (the last: until the end)."""
    starts = [*ep["chunk_steps"], ep["steps"]]
    return [b - a for a, b in pairwise(starts)]


def first_chunk_length(ep: dict) -> int:
    """Actions of the episode's first chunk that ran before the next chunk started (the whole episode
    when no chunk ever arrived)."""
    lengths = chunk_lengths(ep)
    return lengths[0] if lengths else ep["steps"]


def main() -> None:
    from svvla.evaluation.tables import known_method

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, required=True, help="an eval's results.jsonl")
    parser.add_argument("--scene", default="static", choices=("static", "dynamic"))
    parser.add_argument("--pair", nargs=2, metavar=("A", "B"), default=None, help="seeds A solves and B does not")
    args = parser.parse_args()

    episodes: dict[str, list[dict]] = defaultdict(list)
    with args.results.open() as f:
        for line in f:
            if line.strip():
                ep = json.loads(line)
                if ep["scene"] == args.scene:
                    episodes[ep["method"]].append(ep)
    if not episodes:
        parser.error(f"{args.results} holds no {args.scene} episodes (--scene picks static or dynamic)")
    for name in sorted(episodes):
        method = known_method(name)
        if method is None or method.policy != "sv" or not any(ep["verify_steps"] for ep in episodes[name]):
            continue
        eps = episodes[name]
        total = sum(len(ep["verify_steps"]) for ep in eps)
        print(f"{name} (tau {method.tau}): {len(eps)} episodes, {total} checks")
        print(f"  {'index':>6} {'checks':>8} {'share':>7} {'> tau':>7} {'median E_t':>11}")
        for label, n, above, median in index_table(eps, method.tau):
            print(f"  {label:>6} {n:8d} {n / total:7.1%} {above:7.1%} {median:11.3f}")
        lengths = [n for ep in eps for n in chunk_lengths(ep)]
        if lengths:
            one = sum(n == 1 for n in lengths)
            share = one / len(lengths)
            print(f"  {len(lengths)} chunks, {share:.0%} of them ran one action; mean {np.mean(lengths):.1f}")
    if args.pair:
        a, b = args.pair
        for name in (a, b):
            if name not in episodes:
                parser.error(f"{args.results} has no {args.scene} episodes of {name!r}")
        won = {(ep["suite"], ep["seed"]): ep for ep in episodes[a] if ep["success"]}
        lost = {(ep["suite"], ep["seed"]): ep for ep in episodes[b] if not ep["success"]}
        keys = sorted(set(won) & set(lost))
        print(f"\n{len(keys)} seeds {a} solves and {b} does not; {b}'s first chunk ran this many actions:")
        lengths = defaultdict(list)
        for suite, seed in keys:
            lengths[suite].append(first_chunk_length(lost[(suite, seed)]))
        for suite, ls in sorted(lengths.items()):
            counts = {n: ls.count(n) for n in sorted(set(ls))}
            print(f"  {suite}: {len(ls)} seeds, first-chunk length: count {counts}")


if __name__ == "__main__":
    main()
