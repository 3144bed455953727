"""Where a method's successful episodes spend their deviation replans, counted back from the episode's end.

    python research/replan_timing.py RESULTS [RESULTS ...] [--last 8]

RESULTS: `svvla eval` folders or results.jsonl files. Per (scene, method): successes, their deviation replans,
how many fell in the last `--last` steps (where the chunk sets the object down), the share of those whose own plan
lay within the method's tau of the a_t it replaced (`replan_needs`), and their mean need.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from svvla.evaluation.analyze import by_method
from svvla.evaluation.tables import load_results, results_file


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, nargs="+")
    parser.add_argument("--last", type=int, default=8, help="steps before the end that count as late")
    args = parser.parse_args()
    rows = [row for path in args.results for row in load_results(results_file(path)) if row["success"]]
    groups = by_method(rows)
    print(
        f"| scene | method | successes | replans | in the last {args.last} steps | per success | of those unneeded "
        "| mean need |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for (scene, method), rows in sorted(groups.items()):
        total = sum(len(r["replan_steps"]) for r in rows)
        late = [
            need
            for r in rows
            for step, need in zip(r["replan_steps"], r.get("replan_needs", []), strict=False)
            if r["steps"] - step <= args.last
        ]
        tau = rows[0]["config"]["tau"]
        unneeded = sum(n <= tau for n in late) / len(late) if late else float("nan")
        mean = sum(late) / len(late) if late else float("nan")
        print(
            f"| {scene} | {method} | {len(rows)} | {total} | {len(late)} | {len(late) / len(rows):.2f} | "
            f"{unneeded:.0%} | {mean:.3f} |"
        )


if __name__ == "__main__":
    main()
