"""Tables from `results.jsonl`: success with Wilson intervals, calls, time, speed-up vs base-k8."""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

PAPER_COST = (1.373, 0.081)  # seconds per planner call and per verifier call (paper Table 2)
# The cost model every method is projected with (docs/speculative-decoding.md). A pass of the 7B target
# costs PAPER_COST[0] whether it scores one token, gamma drafted ones or a whole parallel-decoded chunk:
# it is bound by reading the weights. An `oft` call is one pass; an autoregressive chunk costs one pass
# per decoding step (its `target_passes`). A draft pass reads a one-layer head beside the 32 layers of
# a LLaMA-2-7B (Spec-VLA's EAGLE-style draft): DRAFT_PASS_FRACTION of a target pass.
DRAFT_PASS_FRACTION = 1 / 32


def planner_seconds(target_passes: float, draft_passes: float, pass_s: float = PAPER_COST[0]) -> float:
    """Projected planner time of the cost model: `pass_s` per target pass, a fraction of it per draft pass."""
    return target_passes * pass_s + draft_passes * pass_s * DRAFT_PASS_FRACTION


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def results_file(path: Path) -> Path:
    """The results file a command-line argument names: the file itself, or an evaluation folder's."""
    return path / "results.jsonl" if path.is_dir() else path


def load_results(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        if line.strip():
            rows.append(json.loads(line))
    return rows


def summarize(rows: list[dict[str, Any]], cost: tuple[float, float] = PAPER_COST) -> dict[tuple[str, str], dict]:
    """Per (suite, method): n, success, interval, calls, time, and speed-ups vs base-k8 on the same seeds."""
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["suite"], r["method"])].append(r)
    out: dict[tuple[str, str], dict] = {}
    for (suite, method), eps in groups.items():
        n = len(eps)
        wins = sum(bool(e["success"]) for e in eps)

        def mean(key: str, e: list[dict] = eps) -> float:
            return sum(float(x.get(key, 0.0)) for x in e) / max(len(e), 1)  # (older rows lack newer keys)

        passes = [x.get("target_passes", 0) or x["planner_calls"] for x in eps]  # an oft call is one pass
        target_passes = sum(passes) / max(n, 1)
        planner_s = planner_seconds(target_passes, mean("draft_passes"), cost[0])
        tokens = sum(x.get("decoded_tokens", 0) for x in eps)
        reported = sum(x.get("target_passes", 0) for x in eps)
        out[(suite, method)] = {
            "n": n,
            "success": wins / n if n else 0.0,
            "interval": wilson(wins, n),
            "planner_calls": mean("planner_calls"),
            "verifier_calls": mean("verifier_calls"),
            "replans": mean("replans"),
            "fallbacks": mean("fallbacks"),
            "hold_steps": mean("hold_steps"),
            "steps": mean("steps"),
            "steps_per_call": sum(e["steps"] for e in eps) / max(sum(e["planner_calls"] for e in eps), 1),
            "inference_ms": mean("planner_ms") + mean("transport_ms") + mean("verifier_ms"),
            "planner_ms": mean("planner_ms"),
            "transport_ms": mean("transport_ms"),
            "verifier_ms": mean("verifier_ms"),
            "target_passes": target_passes,
            "draft_passes": mean("draft_passes"),
            # tokens a target pass settles (1 for plain greedy decoding); None for a planner that reports no passes
            "tokens_per_pass": tokens / reported if reported else None,
            # the paper's per-pass costs, with the checks the method actually made (its schedule)
            "projected_s": planner_s + mean("verifier_calls") * cost[1],
            # the paper's planner cost, with this edge's measured verifier time
            "projected_edge_s": planner_s + mean("verifier_ms") / 1000.0,
        }
    for (suite, _method), s in out.items():
        base = out.get((suite, "base-k8"))
        s["speedup_projected"] = base["projected_s"] / s["projected_s"] if base and s["projected_s"] else None
        s["speedup_measured"] = base["inference_ms"] / s["inference_ms"] if base and s["inference_ms"] else None
    return out


def _fmt(x: float | None, spec: str = ".2f") -> str:
    return "—" if x is None else format(x, spec)


def scene_of(row: dict[str, Any]) -> str:
    """The scene label a results row belongs to (rows from before scenes existed are static)."""
    return row.get("scene", "static")


def by_scene(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Rows grouped by scene label, in order of first appearance."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(scene_of(r), []).append(r)
    return groups


def markdown(rows: list[dict[str, Any]], cost: tuple[float, float] = PAPER_COST) -> str:
    """Tables 1-3 for each kind of scene in `rows` (static, dynamic)."""
    lines = [
        "# Results",
        "",
        f"Projected speed-up: inference time per episode from pass counts at {cost[0]} s per planner pass (an oft "
        "call is one pass) and "
        f"{cost[1]} s per verifier call (paper Table 2), relative to base-k8 on the same suite; measured: this "
        "machine's planner + transport + verifier time.",
    ]
    for scene, part in by_scene(rows).items():
        lines += _tables(part, cost, scene)
    lines += configurations(rows)
    return "\n".join(lines) + "\n"


def configurations(rows: list[dict[str, Any]]) -> list[str]:
    """What each method name ran (its rows' recorded `EdgeConfig`, the fields that differ from the defaults,
    and the planner that served it): `default` says which configuration it was."""
    from dataclasses import fields

    from svvla.client.config import EdgeConfig

    defaults = {f.name: f.default for f in fields(EdgeConfig) if f.name != "plan_timeout"}
    seen: dict[str, tuple[str, str, str]] = {}
    for r in rows:
        if r["method"] in seen or "config" not in r:
            continue
        changed = {k: v for k, v in r["config"].items() if k in defaults and v != defaults[k]}
        planner = r.get("planner", {})
        served = f"{planner.get('model', '?')} {planner.get('checkpoint') or 'untrained'}" if planner else "—"
        settings = ", ".join(f"{k}={v}" for k, v in changed.items()) or "the defaults"
        seen[r["method"]] = (settings, r.get("checker") or "—", served)
    if not seen:
        return []
    lines = [
        "",
        "## Configurations",
        "",
        "| method | EdgeConfig (what differs from the defaults) | checker | planner |",
        "|---|---|---|---|",
    ]
    lines += [f"| {m} | {cfg} | {checker} | {served} |" for m, (cfg, checker, served) in seen.items()]
    return lines


def scene_title(scene: str) -> str:
    """'static' -> 'Static scenes'; 'dynamic-realtime-1373ms' -> 'Dynamic scenes, real time (planner >= 1373ms)'."""
    kind, _, latency = scene.partition("-realtime-")
    return f"{kind.capitalize()} scenes" + (f", real time at 20 Hz (planner ≥ {latency} per pass)" if latency else "")


def known_method(name: str) -> Any:
    """The `Method` a results row names, or None for a name this version does not know (old results)."""
    from svvla.evaluation.methods import method_named  # here, not at the top: methods imports the edge runtime

    try:
        return method_named(name)
    except ValueError:
        return None


def _tables(rows: list[dict[str, Any]], cost: tuple[float, float], scene: str) -> list[str]:
    stats = summarize(rows, cost)
    suites = sorted({s for s, _ in stats})
    methods = list(dict.fromkeys(r["method"] for r in rows))
    averages: dict[str, float | None] = {}
    speedups: dict[str, float | None] = {}
    lines = [
        "",
        f"## {scene_title(scene)}",
        "",
        f"### Table 1 ({scene}): success (95% Wilson interval) and speed-up",
        "",
        "| method | " + " | ".join(suites) + " | average | speed-up projected | speed-up measured |",
        "|---|" + "---|" * (len(suites) + 3),
    ]
    for m in methods:
        cells, rates, proj, meas = [], [], [], []
        for s in suites:
            st = stats.get((s, m))
            if st is None:
                cells.append("—")
                continue
            lo, hi = st["interval"]
            cells.append(f"{st['success']:.1%} [{lo:.0%}, {hi:.0%}] (n={st['n']})")
            rates.append(st["success"])
            proj.append(st["speedup_projected"])
            meas.append(st["speedup_measured"])
        avg = sum(rates) / len(rates) if rates else None
        p = [x for x in proj if x is not None]
        q = [x for x in meas if x is not None]
        averages[m], speedups[m] = avg, (sum(p) / len(p) if p else None)
        lines.append(
            f"| {m} | " + " | ".join(cells) + f" | {_fmt(avg, '.1%')} | "
            f"{_fmt(speedups[m])}× | {_fmt(sum(q) / len(q) if q else None)}× |"
        )
    lines += [
        "",
        f"### Table 2 ({scene}): calls and inference time per episode (all suites)",
        "",
        "Costs three ways: planner calls; measured time on this machine (planner, transport, verifier); and "
        f"projected time, at the paper's {cost[0]} s per planner pass and {cost[1]} s per check for the checks the "
        f"method made, and at {cost[0]} s per planner pass with this edge's measured verifier time.",
        "",
        "| method | planner calls | base-k8 calls / calls | verifier calls | steps | steps per planner call "
        "| hold steps | planner ms | transport ms | verifier ms | projected s (paper costs) "
        "| projected s (edge verifier) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    pooled: dict[str, dict] = {}
    for m in methods:
        eps = [r for r in rows if r["method"] == m]
        pooled[m] = summarize([{**r, "suite": "all"} for r in eps], cost)[("all", m)]
    base_calls = pooled["base-k8"]["planner_calls"] if "base-k8" in pooled else None
    for m in methods:
        st = pooled[m]
        ratio = base_calls / st["planner_calls"] if base_calls and st["planner_calls"] else None
        lines.append(
            f"| {m} | {st['planner_calls']:.1f} | {_fmt(ratio)}× | {st['verifier_calls']:.1f} | {st['steps']:.1f} | "
            f"{st['steps_per_call']:.1f} | {st['hold_steps']:.1f} | {st['planner_ms']:.0f} | "
            f"{st['transport_ms']:.0f} | {st['verifier_ms']:.0f} | {st['projected_s']:.2f} | "
            f"{st['projected_edge_s']:.2f} |"
        )
    decoded = [m for m in methods if pooled[m]["tokens_per_pass"] is not None]
    if decoded:
        base_s = pooled["base-k8"]["projected_s"] if "base-k8" in pooled else None
        greedy_s = pooled["ar"]["projected_s"] if "ar" in pooled else None
        lines += [
            "",
            f"### Table 4 ({scene}): decoding an autoregressive planner's chunks",
            "",
            f"Target passes at {cost[0]} s each (a 7B pass is bound by reading its weights, whatever it scores); "
            f"draft passes at 1/{round(1 / DRAFT_PASS_FRACTION)} of that. Speed-ups: projected time per episode "
            "of base-k8 (one pass per call), or of the same planner decoded greedily, over this method's.",
            "",
            "| method | success | planner calls | target passes | draft passes | tokens per target pass "
            "| projected s | speed-up vs base-k8 | speed-up vs ar (greedy) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for m in decoded:
            st = pooled[m]
            lines.append(
                f"| {m} | {st['success']:.1%} | {st['planner_calls']:.1f} | {st['target_passes']:.1f} | "
                f"{st['draft_passes']:.1f} | {st['tokens_per_pass']:.2f} | {st['projected_s']:.1f} | "
                f"{_fmt(base_s / st['projected_s'] if base_s else None, '.3f')}× | "
                f"{_fmt(greedy_s / st['projected_s'] if greedy_s else None)}× |"
            )
    specs = {m: known_method(m) for m in methods}
    configs = {m: next((r["config"] for r in rows if r["method"] == m and r.get("config")), None) for m in methods}
    verified = [
        m
        for m in methods
        if (configs[m] or {}).get("policy") in ("sv", "verifier-action") or (specs[m] is not None and specs[m].verifier)
    ]
    if verified:
        ref = averages.get("sv")
        lines += [
            "",
            f"### Table 3 ({scene}): ablations and τ sensitivity",
            "",
            "| method | τ | verify every | replan gap | average success | vs sv (points) | replans per episode "
            "| verifier actions per episode | executed steps per replan | speed-up projected |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for m in verified:
            st, avg = pooled[m], averages[m]
            # what the rows ran with; rows written before they carried their config: what the name says
            spec = configs[m] or {
                k: getattr(specs[m].edge, k) for k in ("policy", "tau", "verify_every", "min_replan_gap")
            }
            delta = None if ref is None or avg is None else 100 * (avg - ref)
            own = "every step" if spec["policy"] == "verifier-action" else f"{st['fallbacks']:.1f}"  # a'_t executed
            lines.append(
                f"| {m} | {spec['tau'] if spec['policy'] == 'sv' else '—'} | {spec['verify_every']} | "
                f"{spec['min_replan_gap']} | "
                f"{_fmt(avg, '.1%')} | {_fmt(delta, '+.1f')} | {st['replans']:.1f} | {own} | "
                f"{st['steps_per_call']:.1f} | {_fmt(speedups[m])}× |"
            )
    return lines
