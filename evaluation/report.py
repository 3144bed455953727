"""`docs/results.md` and the README's headline table, written from the manifest's recorded evaluations.

Nothing here is typed in: every figure comes from `checkpoints/manifest.json`'s `results` (what
`svvla checkpoints results --eval NAME=DIR` recorded from an `svvla eval` folder), and a test checks
that the committed files equal what `write_docs` renders.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from svvla.evaluation.methods import DEFAULT, edge_default
from svvla.evaluation.tables import DRAFT_PASS_FRACTION, PAPER_COST, planner_seconds, scene_title, wilson

HEADLINE: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("replan gate (default)", DEFAULT, ("heldout", "heldout-confirm", "heldout-realtime", "heldout-realtime-confirm")),
    ("replan every 8", "base-k8", ("heldout", "heldout-realtime")),
    ("the paper's verifier", "sv", ("heldout", "heldout-realtime")),
    ("Spec-VLA (speculative decoding)", "spec-decoding", ("heldout-ar",)),
)
"""The README headline's rows: (plain name, method, the manifest records it is read from; a later record's row
wins). `default` stands for what `svvla-edge` runs by default (`edge_default()`); docs/results.md has every row
of every record."""
HEADLINE_SCENES = {
    "static": "static",
    "dynamic": "dynamic",
    "dynamic-realtime-1373ms": "dynamic, real time (1.373 s a plan)",
}
RECORD_NOTES = {
    "heldout-ar": "Made with `ar-planner/`, whose encoder is planner 18's (the planner shipped before planner 21).",
    "selection-ar": "Made with `ar-planner/`, whose encoder is planner 18's (the planner shipped before planner 21).",
    "selection-schedule": "Schedule levers on the seeds of `selection` (20600–20619 per suite), where base-k8 and "
    'the default are; docs/replan-gate.md, "Where the calls go".',
    "confirmation": "Fresh seeds 20700–20729 per suite, where a point that passed the selection rule had to hold "
    "again beside base-k8 and the default; none did.",
    "heldout-confirm": "The default since a replan's own plan moves the backoff (`-confirm0.2`, docs/replan-gate.md, "
    '"What each replan shows"), on the seeds and with the models of `heldout`, run once.',
    "heldout-realtime-confirm": "The same default in real time, on the seeds and with the settings of "
    "`heldout-realtime`.",
    "selection-confirm": "Stage B for the replans' verdicts (`-confirm<C>`), seeds 20860–20899 per suite.",
    "confirmation-confirm": "Fresh seeds 20620–20659 per suite, where the verdict points that passed had to hold "
    "beside base-k8 and the previous default; both did, and the one with fewer calls ships.",
}
BEGIN, END = "<!-- results:begin (svvla checkpoints results --markdown) -->", "<!-- results:end -->"


def pooled(per_suite: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """One method's per-suite summaries pooled over suites (episode-weighted means, Wilson interval)."""
    n = sum(s["episodes"] for s in per_suite.values())
    wins = round(sum(s["success"] * s["episodes"] for s in per_suite.values()))

    def mean(key: str) -> float | None:
        if not all(key in s for s in per_suite.values()):
            return None  # recorded before this figure was kept
        return sum(s[key] * s["episodes"] for s in per_suite.values()) / n

    keys = ("planner_calls", "verifier_calls", "steps", "hold_steps", "verifier_ms", "target_passes", "draft_passes")
    out = {"episodes": n, "success": wins / n, "interval95": wilson(wins, n), **{k: mean(k) for k in keys}}
    # an oft call is one pass; an autoregressive chunk a pass per decoding step
    passes = out["target_passes"] if out["target_passes"] is not None else out["planner_calls"]
    out["planner_s"] = planner_seconds(passes, out["draft_passes"] or 0.0)
    return out


def _f(x: float | None, spec: str) -> str:
    return "—" if x is None else format(x, spec)


def scene_table(methods: dict[str, dict[str, dict[str, Any]]], notes: dict[str, str] | None = None) -> list[str]:
    """Markdown rows for one scene: success per suite and pooled, and the costs; `notes` labels methods."""
    suites = sorted({s for per in methods.values() for s in per})
    base = pooled(methods["base-k8"]) if "base-k8" in methods else None
    head = "| method | " + " | ".join(suites) + " | success [95%] | planner calls | base-k8 calls / calls "
    head += "| verifier calls | steps | of which still | projected s (paper costs) | projected s (edge verifier) |"
    lines = [head, "|---|" + "---|" * (len(suites) + 8)]
    for method, per in methods.items():
        p = pooled(per)
        lo, hi = p["interval95"]
        calls, checks = p["planner_calls"], p["verifier_calls"]
        ratio = base["planner_calls"] / calls if base and calls else None
        paper = p["planner_s"] + checks * PAPER_COST[1]
        edge = p["planner_s"] + p["verifier_ms"] / 1000 if p["verifier_ms"] is not None else None
        name = f"{method} ({notes[method]})" if notes and method in notes else method
        cells = [f"{per[s]['success']:.0%}" if s in per else "—" for s in suites]
        lines.append(
            f"| {name} | " + " | ".join(cells) + f" | {p['success']:.1%} [{lo:.1%}, {hi:.1%}] | {calls:.1f} | "
            f"{_f(ratio, '.2f')}× | {checks:.1f} | {_f(p['steps'], '.1f')} | {_f(p['hold_steps'], '.1f')} | "
            f"{paper:.1f} | {_f(edge, '.1f')} |"
        )
    return lines


def decoding_table(methods: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    """For the methods of an autoregressive planner: target and draft passes per episode and the tokens a
    target pass settled (none: no lines)."""
    decoded = {m: per for m, per in methods.items() if all("tokens_per_pass" in s for s in per.values())}
    if not decoded:
        return []
    greedy = pooled(decoded["ar"])["planner_s"] if "ar" in decoded else None
    lines = [
        "| method | target passes | draft passes | tokens per target pass | projected planner s | vs ar (greedy) |",
        "|---|---|---|---|---|---|",
    ]
    for method, per in decoded.items():
        p = pooled(per)
        tokens = sum(s["tokens_per_pass"] * s["target_passes"] * s["episodes"] for s in per.values())
        per_pass = tokens / (p["target_passes"] * p["episodes"]) if p["target_passes"] else None
        lines.append(
            f"| {method} | {p['target_passes']:.1f} | {p['draft_passes']:.1f} | {_f(per_pass, '.2f')} | "
            f"{p['planner_s']:.1f} | {_f(greedy / p['planner_s'] if greedy else None, '.2f')}× |"
        )
    return [*lines, ""]


def results_markdown(manifest: dict[str, Any]) -> str:
    """docs/results.md: every recorded evaluation of the shipped models, scene by scene."""
    out = [
        "# Results of the shipped models",
        "",
        "Written by `svvla checkpoints results --markdown` from `checkpoints/manifest.json`; do not edit by hand.",
        f"Costs: planner calls per episode; projected time per episode at the paper's {PAPER_COST[0]} s per planner",
        f"pass and {PAPER_COST[1]} s per check for the checks the method made; and at {PAPER_COST[0]} s per planner",
        "pass with this edge's measured verifier (or gate) time. An `oft` call is one pass; an autoregressive",
        f"chunk one per decoding step, and a draft pass 1/{round(1 / DRAFT_PASS_FRACTION)} of one",
        "(docs/speculative-decoding.md). Steps count every control step of an episode, the still ones (no valid",
        "action: waiting for a plan in real time) among them.",
    ]
    for name, record in manifest.get("results", {}).items():
        out += ["", f"## Evaluation `{name}`", ""]
        if name in RECORD_NOTES:
            out += [RECORD_NOTES[name], ""]
        if "results" not in record:  # an svvla-edge --report summary
            out += ["```json", json.dumps(record.get("summary", {}), indent=1), "```"]
            continue
        for scene, methods in record["results"].items():
            out += [f"### {scene_title(scene)}", "", *scene_table(methods), ""]
            out += decoding_table(methods)
        if record.get("commands"):
            out += ["Commands:", "", "```", *record["commands"], "```"]
    return "\n".join(out).rstrip() + "\n"


def headline_markdown(manifest: dict[str, Any]) -> str:
    """The README's headline: one table, a row per `HEADLINE` method (plain names), per scene its success and
    planner calls (and in real time its seconds per episode at 20 Hz), from the manifest's held-out records."""
    recorded = manifest.get("results", {})
    found: dict[str, dict[str, dict[str, Any]]] = {}  # plain name -> scene -> pooled
    default = edge_default()
    for plain, method, records in HEADLINE:
        name = default if method == DEFAULT else method
        for record_name in records:
            for scene, methods in recorded.get(record_name, {}).get("results", {}).items():
                if scene in HEADLINE_SCENES and name in methods:
                    found.setdefault(plain, {})[scene] = pooled(methods[name])
    scenes = [s for s in HEADLINE_SCENES if any(s in per for per in found.values())]
    if not scenes:
        names = sorted({r for _, _, records in HEADLINE for r in records})
        return f"(no {' or '.join(names)} evaluation recorded in the manifest yet)\n"
    head, rule = "| method |", "|---|"
    for scene in scenes:
        title = HEADLINE_SCENES[scene]
        head += f" {title}: success | planner calls |" + (" s per episode |" if "realtime" in scene else "")
        rule += "---|---|" + ("---|" if "realtime" in scene else "")
    lines = [head, rule]
    for plain, _, _ in HEADLINE:
        if plain not in found:
            continue
        cells = []
        for scene in scenes:
            p = found[plain].get(scene)
            cells += [f"{p['success']:.1%}", f"{p['planner_calls']:.1f}"] if p else ["—", "—"]
            if "realtime" in scene:
                cells.append(_f(p["steps"] / 20.0 if p and p["steps"] is not None else None, ".1f"))
        lines.append(f"| {plain} | " + " | ".join(cells) + " |")
    sizes = sorted({p["episodes"] for per in found.values() for p in per.values()})
    size = " or ".join(str(n) for n in sizes)
    return "\n".join([*lines, "", f"Held-out seeds 10000–10049 of each suite, {size} episodes a cell.", ""])


def write_docs(repo: Path, manifest: dict[str, Any]) -> list[Path]:
    """Write docs/results.md and the README block between the results markers; the paths written."""
    results = repo / "docs" / "results.md"
    results.write_text(results_markdown(manifest))
    readme = repo / "README.md"
    text = readme.read_text()
    block = f"{BEGIN}\n{headline_markdown(manifest)}{END}"
    pattern = re.compile(re.escape(BEGIN) + ".*?" + re.escape(END), re.S)
    if not pattern.search(text):
        raise ValueError(f"{readme} has no results markers ({BEGIN} ... {END})")
    readme.write_text(pattern.sub(lambda _: block, text))
    return [results, readme]
