"""What a method's replans after an episode's first N actions buy: late rescues against the calls of stuck episodes.

    python research/late_replans.py RESULTS [RESULTS ...] [--after 100] [--confirm 0.2]

RESULTS: `svvla eval` folders or results.jsonl files. Per (scene, method): episodes; successes that still made a
deviation replan after step `--after` (what a late replan budget puts at risk); the calls failures made from then
on (what it could save); and the share of those late failure replans that their own plan confirmed (`replan_needs`
over `--confirm`), which the backoff's verdicts do not slow. Paused runs only: there a step is an executed action.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from svvla.evaluation.analyze import by_method
from svvla.evaluation.tables import load_results, results_file


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, nargs="+")
    parser.add_argument("--after", type=int, default=100, help="the step from which a replan counts as late")
    parser.add_argument("--confirm", type=float, default=0.2, help="a replan's own E*_t over this confirms it")
    args = parser.parse_args()
    groups = by_method([row for path in args.results for row in load_results(results_file(path))])
    print(
        f"| scene | method | episodes | successes replanning after step {args.after} | calls of failures from then "
        f"on (per failure) | of those replans confirmed (E*_t > {args.confirm:g}) |"
    )
    print("|---|---|---|---|---|---|")
    for (scene, method), rows in sorted(groups.items()):
        at_risk = sum(1 for r in rows if r["success"] and any(s >= args.after for s in r["replan_steps"]))
        failures = [r for r in rows if not r["success"]]
        late_calls = [sum(1 for s in r["chunk_steps"] if s >= args.after) for r in failures]
        needs = [
            need
            for r in failures
            for step, need in zip(r["replan_steps"], r.get("replan_needs", []), strict=False)
            if step >= args.after
        ]
        per_failure = f"{sum(late_calls) / len(failures):.1f}" if failures else "—"
        confirmed = f"{sum(n > args.confirm for n in needs) / len(needs):.0%}" if needs else "—"
        risk = f"{at_risk} ({at_risk / len(rows):.1%})"
        print(f"| {scene} | {method} | {len(rows)} | {risk} | {per_failure} | {confirmed} |")


if __name__ == "__main__":
    main()
