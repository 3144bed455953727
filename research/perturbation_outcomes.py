"""Success on dynamic scenes by what happened to the scene, per method, from an eval's results file.

Each dynamic episode records its perturbation (`displace`, `slip`, `target`; `none` when its trigger
never came, e.g. the object was never lifted; `-skipped` when no free spot was found). Which kind a
method fails on says what it cannot do: after a `slip` the planner must regrasp.

A second table says how soon each method acted on the change: the steps from the perturbation to the
first chunk planned after it (a clock of horizon K waits up to K; a verifier that notices the change
should cut that short), as the median and the share of episodes within 4 steps.

    python research/perturbation_outcomes.py --results runs/eval14d/results.jsonl
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path


def kind_of(episode: dict) -> str:
    """The episode's perturbation kind(s), as one label."""
    kinds = sorted({p["kind"] + ("-skipped" if "skipped" in p else "") for p in episode.get("perturbations", [])})
    return ",".join(kinds) or "none"


def reaction(episode: dict) -> int | None:
    """Steps from the episode's first applied perturbation to the first chunk that began after it
    (None: nothing applied, or the episode ended first)."""
    applied = [p["step"] for p in episode.get("perturbations", []) if "skipped" not in p]
    if not applied:
        return None
    later = [t for t in episode.get("chunk_steps", []) if t > applied[0]]
    return later[0] - applied[0] if later else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, required=True, help="an eval's results.jsonl (dynamic episodes)")
    args = parser.parse_args()
    table: dict[str, dict[str, list[int]]] = defaultdict(lambda: defaultdict(lambda: [0, 0]))
    delays: dict[str, list[int]] = defaultdict(list)
    with args.results.open() as f:
        for line in f:
            if line.strip():
                ep = json.loads(line)
                if ep.get("scene") == "dynamic":
                    cell = table[ep["method"]][kind_of(ep)]
                    cell[0] += bool(ep["success"])
                    cell[1] += 1
                    delay = reaction(ep)
                    if delay is not None:
                        delays[ep["method"]].append(delay)
    if not table:
        parser.error(f"{args.results} holds no dynamic episodes")
    kinds = sorted({k for row in table.values() for k in row})
    print(f"{'method':<24} " + " ".join(f"{k:>14}" for k in kinds))
    for method, row in table.items():
        cells = [f"{row[k][0]:>5} / {row[k][1]:<5}" if k in row else f"{'—':>14}" for k in kinds]
        print(f"{method:<24} " + " ".join(f"{c:>14}" for c in cells))
    print(f"\n{'method':<24} {'episodes':>8} {'median steps to a new chunk':>28} {'within 4 steps':>15}")
    for method, values in delays.items():
        values.sort()
        within = sum(v <= 4 for v in values) / len(values)
        print(f"{method:<24} {len(values):>8} {values[len(values) // 2]:>28} {within:>15.0%}")


if __name__ == "__main__":
    main()
