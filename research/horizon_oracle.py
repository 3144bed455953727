"""How few planner calls could a fixed replanning clock need, chosen per episode in hindsight? And how
do a method's successful episodes spend their calls?

For every (scene, suite, seed) that the open-loop rows base-k<N> of a results file ran, the oracle takes
the horizon that succeeded with the fewest calls (a failure's fewest calls where none succeeded): a
bound no fixed clock reaches without knowing the episode in advance, to set beside what a trigger
reaches. For `--method M` it also prints how M's successful episodes split their chunks: the share of
episodes that needed three calls or fewer, and of chunks replaced within two actions.

    python research/horizon_oracle.py runs/frontier/results.jsonl --method sv-gate-correct-tau0.1
"""

from __future__ import annotations

import argparse
import re
from collections import defaultdict
from pathlib import Path
from statistics import mean, median

from svvla.evaluation.tables import load_results, results_file

_BASE = re.compile(r"base-k\d+")


def horizon_oracle(rows: list[dict]) -> dict[str, dict[str, float]]:
    """Per scene: episodes, the oracle's success and mean calls, over the seeds the base-k rows ran."""
    by_seed: dict[tuple[str, str, int], list[dict]] = defaultdict(list)
    for r in rows:
        if _BASE.fullmatch(r["method"]):
            by_seed[(r.get("scene", "static"), r["suite"], r["seed"])].append(r)
    out: dict[str, dict[str, float]] = {}
    for scene in sorted({k[0] for k in by_seed}):
        seeds = [v for k, v in by_seed.items() if k[0] == scene]
        best = []
        for runs in seeds:
            won = [r["planner_calls"] for r in runs if r["success"]]
            best.append((bool(won), min(won) if won else min(r["planner_calls"] for r in runs)))
        out[scene] = {
            "episodes": len(best),
            "horizons": len({r["method"] for v in seeds for r in v}),
            "success": mean(float(ok) for ok, _ in best),
            "calls": mean(c for _, c in best),
        }
    return out


def chunk_pattern(rows: list[dict], method: str) -> dict[str, dict[str, float]]:
    """Per scene, `method`'s successful episodes: calls (mean, median), the share with at most three
    calls, and the share of their chunks that ran two actions or fewer before a replan."""
    out: dict[str, dict[str, float]] = {}
    for scene in sorted({r.get("scene", "static") for r in rows if r["method"] == method}):
        won = [r for r in rows if r["method"] == method and r.get("scene", "static") == scene and r["success"]]
        if not won:
            continue
        lengths = [b - a for r in won for a, b in zip(r["chunk_steps"], r["chunk_steps"][1:], strict=False)]
        out[scene] = {
            "successes": len(won),
            "calls_mean": mean(r["planner_calls"] for r in won),
            "calls_median": median(r["planner_calls"] for r in won),
            "at_most_3_calls": mean(float(r["planner_calls"] <= 3) for r in won),
            "chunks_replaced_within_2": mean(float(n <= 2) for n in lengths) if lengths else 0.0,
        }
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, nargs="+", help="results.jsonl files (their rows together)")
    parser.add_argument("--method", default=None, help="also: how this method's successes spend their calls")
    args = parser.parse_args()
    rows = [r for p in args.results for r in load_results(results_file(p))]
    for scene, o in horizon_oracle(rows).items():
        print(
            f"{scene}: hindsight-best fixed horizon over {o['horizons']} horizons, {o['episodes']} episodes: "
            f"success {o['success']:.1%} at {o['calls']:.2f} calls"
        )
    if args.method:
        for scene, c in chunk_pattern(rows, args.method).items():
            print(
                f"{scene}: {args.method}, {c['successes']} successes: calls {c['calls_mean']:.2f} (median "
                f"{c['calls_median']:g}), {c['at_most_3_calls']:.0%} with at most 3, "
                f"{c['chunks_replaced_within_2']:.0%} of their chunks replaced within 2 actions"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
