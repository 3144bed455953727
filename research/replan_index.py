"""Which seeds one method solves and another does not, and how long the loser's first chunk ran.

The tables of where a verified method's checks and replans fall inside its chunks are
`svvla eval analyze replans RESULTS`; this probe keeps the pairwise question that led to them:

    python research/replan_index.py --results runs/eval7/results.jsonl --pair base-k8 sv-every8
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

from svvla.evaluation.analyze import chunk_lengths


def first_chunk_length(ep: dict) -> int:
    """Actions of the episode's first chunk that ran before the next chunk started (the whole episode
    when no chunk ever arrived)."""
    lengths = chunk_lengths(ep)
    return lengths[0] if lengths else ep["steps"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, required=True, help="an eval's results.jsonl")
    parser.add_argument("--scene", default="static", choices=("static", "dynamic"))
    parser.add_argument("--pair", nargs=2, metavar=("A", "B"), required=True, help="seeds A solves and B does not")
    args = parser.parse_args()
    episodes: dict[str, list[dict]] = defaultdict(list)
    with args.results.open() as f:
        for line in f:
            if line.strip():
                ep = json.loads(line)
                if ep.get("scene", "static") == args.scene:
                    episodes[ep["method"]].append(ep)
    a, b = args.pair
    for name in (a, b):
        if name not in episodes:
            parser.error(f"{args.results} has no {args.scene} episodes of {name!r}")
    won = {(ep["suite"], ep["seed"]): ep for ep in episodes[a] if ep["success"]}
    lost = {(ep["suite"], ep["seed"]): ep for ep in episodes[b] if not ep["success"]}
    keys = sorted(set(won) & set(lost))
    print(f"{len(keys)} seeds {a} solves and {b} does not; {b}'s first chunk ran this many actions:")
    lengths = defaultdict(list)
    for suite, seed in keys:
        lengths[suite].append(first_chunk_length(lost[(suite, seed)]))
    for suite, ls in sorted(lengths.items()):
        counts = {n: ls.count(n) for n in sorted(set(ls))}
        print(f"  {suite}: {len(ls)} seeds, first-chunk length: count {counts}")


if __name__ == "__main__":
    main()
