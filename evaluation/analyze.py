"""`svvla eval analyze`: questions asked of an evaluation's `results.jsonl`, answered as tables.

- `calls`: where the planner calls go — per method, the mean calls of the episodes that succeed and
  of those that fail, and the share of all calls spent in failing episodes (a failing episode runs to
  the step limit, so it can dominate the mean); and, where the rows record each deviation replan's E*_t
  (its own plan's first action against the a_t it replaced), the share of those replans that were not
  needed at the method's τ.
- `perturbations` (dynamic scenes): success by what the scene did (`displace`, `slip`, `target`;
  `none` when the trigger never came, `-skipped` when no free spot was found), and how soon each
  method acted on the change: steps from the perturbation to the first chunk that began after it.
- `replans` (verified methods): the checks by the checked action's index in its chunk, the share
  over the method's threshold at each, and how many chunks ran a single action.

Each function returns rows of plain values (what the tests check); `markdown` renders them.
"""

from __future__ import annotations

import argparse
import bisect
from collections import defaultdict
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
from svvla.evaluation.tables import known_method, load_results, results_file, scene_of

INDEX_BINS = ((1, 1), (2, 7), (8, 15), (16, 31), (32, 63))
Row = dict[str, Any]


def by_method(rows: list[Row], scene: str | None = None) -> dict[tuple[str, str], list[Row]]:
    """Rows grouped by (scene, method), in order of first appearance; only `scene`'s where one is given."""
    groups: dict[tuple[str, str], list[Row]] = defaultdict(list)
    for r in rows:
        if scene is None or scene_of(r) == scene:
            groups[scene_of(r), r["method"]].append(r)
    return dict(groups)


def calls_by_outcome(rows: list[Row], scene: str | None = None) -> list[Row]:
    """Per (scene, method): episodes, success rate, mean planner calls overall / in successes / in
    failures, mean steps of the failures, the share of all calls made in failing episodes, and the share
    of the successes' deviation replans whose own plan came within the method's τ of the a_t it replaced
    (None where no such replan is recorded: open loop, or results from before the record)."""
    out = []
    for (sc, method), eps in by_method(rows, scene).items():
        won = [e for e in eps if e["success"]]
        lost = [e for e in eps if not e["success"]]
        calls = sum(e["planner_calls"] for e in eps)
        named = known_method(method)
        needs = [x for e in won for x in e.get("replan_needs", ())]
        unneeded = float(np.mean([x <= named.edge.tau for x in needs])) if needs and named is not None else None
        out.append(
            {
                "scene": sc,
                "method": method,
                "episodes": len(eps),
                "success": len(won) / len(eps),
                "calls": calls / len(eps),
                "calls_success": float(np.mean([e["planner_calls"] for e in won])) if won else None,
                "calls_failure": float(np.mean([e["planner_calls"] for e in lost])) if lost else None,
                "steps_failure": float(np.mean([e["steps"] for e in lost])) if lost else None,
                "failure_share_of_calls": sum(e["planner_calls"] for e in lost) / calls if calls else 0.0,
                "unneeded_replans_success": unneeded,
            }
        )
    return out


def perturbation_kind(row: Row) -> str:
    """The episode's perturbation kind(s), as one label."""
    kinds = sorted({p["kind"] + ("-skipped" if "skipped" in p else "") for p in row.get("perturbations") or []})
    return ",".join(kinds) or "none"


def reaction_steps(row: Row) -> int | None:
    """Steps from the episode's first applied perturbation to the first chunk that began after it
    (None: nothing applied, or no chunk began after it)."""
    applied = [p["step"] for p in row.get("perturbations") or [] if "skipped" not in p]
    if not applied:
        return None
    later = [t for t in row.get("chunk_steps", []) if t > applied[0]]
    return later[0] - applied[0] if later else None


def perturbation_outcomes(rows: list[Row]) -> list[Row]:
    """Per dynamic method and perturbation kind: successes and episodes; per method, the median steps
    to the first chunk after the change and the share within 4 steps (kind `reaction`)."""
    out = []
    for (_, method), eps in by_method(rows, "dynamic").items():
        cells: dict[str, list[int]] = defaultdict(lambda: [0, 0])
        for e in eps:
            cell = cells[perturbation_kind(e)]
            cell[0] += bool(e["success"])
            cell[1] += 1
        for kind in sorted(cells):
            out.append({"method": method, "kind": kind, "successes": cells[kind][0], "episodes": cells[kind][1]})
        delays = sorted(d for d in map(reaction_steps, eps) if d is not None)
        if delays:
            out.append(
                {
                    "method": method,
                    "kind": "reaction",
                    "episodes": len(delays),
                    "median_steps": delays[len(delays) // 2],
                    "within_4": sum(d <= 4 for d in delays) / len(delays),
                }
            )
    return out


def chunk_indices(verify_steps: list[int], chunk_steps: list[int]) -> list[int]:
    """Index of each checked step inside the chunk it checked: the latest chunk started before it (a
    replan at step s starts a new chunk at s, after the check that rejected the old one)."""
    out = []
    for step in verify_steps:
        i = bisect.bisect_left(chunk_steps, step) - 1
        out.append(step - chunk_steps[i] if i >= 0 else step)
    return out


def chunk_lengths(row: Row) -> list[int]:
    """Actions each of the episode's chunks ran before the next one started (the last: until the end)."""
    return [b - a for a, b in pairwise([*row["chunk_steps"], row["steps"]])]


def _threshold(row: Row) -> tuple[str | None, float | None]:
    """(policy, tau) the row ran with: its recorded config, else what its method name says (old rows)."""
    config = row.get("config")
    if config:
        return config.get("policy"), config.get("tau")
    method = known_method(row["method"])
    return (method.edge.policy, method.edge.tau) if method is not None else (None, None)


def replan_index(rows: list[Row], scene: str = "static") -> list[Row]:
    """Per verified method (E_t against tau; not a replan gate, whose score is a probability): per
    chunk-index bin, the checks, their share of all checks, the share over tau and the median E_t;
    and a row (bin `chunks`) with the chunks run and the share that ran one action."""
    out = []
    for (_, method), eps in by_method(rows, scene).items():
        policy, tau = _threshold(eps[0])
        known = known_method(method)
        if policy != "sv" or tau is None or (known is not None and known.verifier == "gate"):
            continue
        eps = [e for e in eps if e.get("verify_steps")]
        if not eps:
            continue
        by_bin: dict[int, list[float]] = defaultdict(list)
        for e in eps:
            for idx, dev in zip(chunk_indices(e["verify_steps"], e["chunk_steps"]), e["deviations"], strict=True):
                for b, (lo, hi) in enumerate(INDEX_BINS):
                    if lo <= idx <= hi:
                        by_bin[b].append(dev)
        total = sum(len(v) for v in by_bin.values())
        for b, (lo, hi) in enumerate(INDEX_BINS):
            devs = np.asarray(by_bin[b])
            out.append(
                {
                    "method": method,
                    "bin": f"{lo}" if lo == hi else f"{lo}-{hi}",
                    "checks": int(devs.size),
                    "share": devs.size / total if total else 0.0,
                    "over_tau": float((devs > tau).mean()) if devs.size else None,
                    "median_e_t": float(np.median(devs)) if devs.size else None,
                }
            )
        lengths = [n for e in eps for n in chunk_lengths(e)]
        one = sum(n == 1 for n in lengths) / len(lengths) if lengths else None
        out.append({"method": method, "bin": "chunks", "checks": len(lengths), "one_action": one})
    return out


def markdown(rows: list[Row]) -> str:
    """A markdown table of `rows` (columns: the union of their keys, in first-seen order)."""
    if not rows:
        return "(nothing to show)\n"
    columns: list[str] = []
    for r in rows:
        columns += [k for k in r if k not in columns]

    def cell(v: Any) -> str:
        if v is None:
            return "—"
        if isinstance(v, float):
            return f"{v:.3f}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


ANALYSES = {
    "calls": lambda rows, scene: calls_by_outcome(rows, scene),
    "perturbations": lambda rows, scene: perturbation_outcomes(rows),
    "replans": lambda rows, scene: replan_index(rows, scene or "static"),
}


def main(argv: list[str]) -> int:
    """`svvla eval analyze WHAT RESULTS [--scene S]`."""
    parser = argparse.ArgumentParser(
        prog="svvla eval analyze",
        description=__doc__.split("\n\nEach function")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("what", choices=sorted(ANALYSES), help="the question (above)")
    parser.add_argument(
        "results", type=Path, nargs="+", help="evaluations' results.jsonl files or their folders (their rows together)"
    )
    parser.add_argument("--scene", default=None, help="static, dynamic, … (default: every scene; replans: static)")
    args = parser.parse_args(argv)
    rows: list[dict] = []
    for given in args.results:
        path = results_file(given)
        if not path.is_file():
            parser.exit(2, f"svvla eval analyze: no results file {path}\n")
        try:
            rows += load_results(path)
        except (ValueError, KeyError, TypeError) as exc:  # a line that is not JSON
            parser.exit(2, f"svvla eval analyze: {path} is not a results file svvla eval wrote ({exc!r})\n")
    named = " ".join(str(p) for p in args.results)
    if not rows:
        parser.exit(2, f"svvla eval analyze: no results in {named}\n")
    try:
        table = ANALYSES[args.what](rows, args.scene)
    except (ValueError, KeyError, TypeError) as exc:  # a row without a field
        parser.exit(2, f"svvla eval analyze: {named} holds rows svvla eval did not write ({exc!r})\n")
    if not table:
        parser.exit(2, f"svvla eval analyze: {named} has no episodes {args.what!r} applies to\n")
    print(markdown(table), end="")
    return 0
