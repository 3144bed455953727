"""PNG figures from `results.jsonl`: success vs speed-up, the tau sweep, one episode's timeline.

matplotlib with the Agg backend (no display needed); one figure per scene label, as the tables.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import itertools

import matplotlib.pyplot as plt
from svvla.evaluation.methods import method_named
from svvla.evaluation.tables import PAPER_COST, known_method, scene_of, summarize


def _averages(rows: list[dict[str, Any]], cost: tuple[float, float]) -> dict[str, dict[str, float]]:
    """Per method: success and projected speed-up averaged over suites, planner calls pooled."""
    stats = summarize(rows, cost)
    out: dict[str, dict[str, float]] = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        per = [s for (_suite, m), s in stats.items() if m == method]
        speed = [s["speedup_projected"] for s in per if s["speedup_projected"] is not None]
        out[method] = {
            "success": sum(s["success"] for s in per) / len(per),
            "speedup": sum(speed) / len(speed) if speed else float("nan"),
            "planner_calls": sum(s["planner_calls"] * s["n"] for s in per) / sum(s["n"] for s in per),
        }
    return out


MARKERS = "os^Dv<>PX*"


def success_vs_speedup(rows: list[dict[str, Any]], path: Path, title: str, cost=PAPER_COST) -> Path:
    """One marker per method, named in a legend beside the axes: methods crowd into the same corner
    (several near 80-95% at 0.2-0.7x), where labels beside the points overprint or mislead."""
    avg = _averages(rows, cost)
    fig, ax = plt.subplots(figsize=(7.6, 4.2))
    colours = plt.get_cmap("tab10").colors
    for i, (method, a) in enumerate(avg.items()):
        ax.scatter(
            a["speedup"],
            100 * a["success"],
            s=42,
            color=colours[i % 10],
            marker=MARKERS[(i // 10) % len(MARKERS)],
            label=method,
            edgecolors="black",
            linewidths=0.4,
        )
    ax.set_xlabel(f"projected speed-up vs base-k8 ({cost[0]} s / planner call, {cost[1]} s / verifier call)")
    ax.set_ylabel("success, average over suites (%)")
    ax.set_ylim(-3, 103)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _tau_point(name: str) -> bool:
    """Whether a method is a point of the tau sweep: Algorithm 1 as written (the full verifier checking
    every step, any rejection replanning), only tau differing."""
    m = known_method(name)
    if m is None:
        return False
    plain = (
        m.edge.verify_every == 1
        and m.edge.min_replan_gap == 0
        and m.edge.execute_horizon is None
        and not (m.hides_latency or m.edge.verifier_gripper or m.edge.gripper_check or m.edge.relative_check)
    )
    return m.edge.policy == "sv" and m.verifier == "full" and plain


def tau_sweep(rows: list[dict[str, Any]], path: Path, title: str, cost=PAPER_COST) -> Path | None:
    """Success and planner calls against tau; None when fewer than two tau values were run."""
    avg = _averages(rows, cost)
    run = sorted((m for m in avg if _tau_point(m)), key=lambda m: method_named(m).edge.tau)
    if len(run) < 2:
        return None
    taus = [method_named(m).edge.tau for m in run]
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.plot(taus, [100 * avg[m]["success"] for m in run], "o-", color="tab:blue", label="success")
    ax.set_xlabel("τ")
    ax.set_ylabel("success (%)", color="tab:blue")
    calls = ax.twinx()
    calls.plot(taus, [avg[m]["planner_calls"] for m in run], "s--", color="tab:red", label="planner calls")
    calls.set_ylabel("planner calls per episode", color="tab:red")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def open_loop_frontier(avg: dict[str, dict[str, float]]) -> list[tuple[float, float]]:
    """(planner calls, success) of the open-loop methods base-k<N> no other one beats in both, by calls."""
    points = sorted(
        (a["planner_calls"], a["success"])
        for m, a in avg.items()
        if (k := known_method(m)) is not None and k.edge.policy == "open-loop" and not k.pacing.prefetch
    )
    best: list[tuple[float, float]] = []
    for calls, success in sorted(points, key=lambda p: (p[0], -p[1])):
        if not best or success > best[-1][1]:
            best.append((calls, success))
    return best


def frontier_margin(frontier: list[tuple[float, float]], calls: float, success: float) -> float | None:
    """How far (success, 0-1) a point lies above the open-loop frontier at its number of planner calls
    (linear between the frontier's points; past its ends, the nearest end's success); None without one."""
    if not frontier:
        return None
    xs, ys = [c for c, _ in frontier], [s for _, s in frontier]
    if calls <= xs[0]:
        return success - ys[0]
    if calls >= xs[-1]:
        return success - ys[-1]
    for (x0, y0), (x1, y1) in itertools.pairwise(frontier):
        if x0 <= calls <= x1:
            return success - (y0 + (y1 - y0) * (calls - x0) / (x1 - x0) if x1 > x0 else max(y0, y1))
    return None


def frontier(rows: list[dict[str, Any]], path: Path, title: str, cost=PAPER_COST) -> Path | None:
    """Success against planner calls per episode: the open-loop methods base-k<N> as a line (the
    frontier any verification must lie beyond), sv-self swept over tau as a line, every other method
    a marker. None when no open-loop method was run."""
    avg = _averages(rows, cost)
    loop = sorted(
        (
            (known_method(m).edge.execute_horizon or 64, m)
            for m in avg
            if (k := known_method(m)) and k.edge.policy == "open-loop" and not k.pacing.prefetch
        ),
    )
    if not loop:
        return None
    fig, ax = plt.subplots(figsize=(7.6, 4.4))
    xs = [avg[m]["planner_calls"] for _, m in loop]
    ys = [100 * avg[m]["success"] for _, m in loop]
    ax.scatter(xs, ys, color="0.45", s=22, zorder=2, label="open loop base-k<N> (N beside each)")
    for (k, _), x, y in zip(loop, xs, ys, strict=True):
        ax.annotate(str(k), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7, color="0.35")
    line = open_loop_frontier(avg)
    ax.plot(
        [c for c, _ in line],
        [100 * s for _, s in line],
        "-",
        color="0.45",
        lw=1.5,
        label="open-loop frontier (none beats it in both)",
    )
    selfs = sorted(
        (method_named(m).edge.tau, m)
        for m in avg
        if (k := known_method(m))
        and k.verifier == "self"
        and k.edge.verify_every == 1
        and k.edge.execute_horizon is None
    )
    if selfs:
        ax.plot(
            [avg[m]["planner_calls"] for _, m in selfs],
            [100 * avg[m]["success"] for _, m in selfs],
            "s--",
            color="tab:green",
            label="sv-self (fresh plan as reference), τ sweep",
        )
        for tau, m in selfs:
            ax.annotate(
                f"τ {tau:g}",
                (avg[m]["planner_calls"], 100 * avg[m]["success"]),
                textcoords="offset points",
                xytext=(4, -10),
                fontsize=7,
                color="tab:green",
            )
    shown = {m for _, m in loop} | {m for _, m in selfs}
    colours = plt.get_cmap("tab10").colors
    for i, (m, a) in enumerate((m, a) for m, a in avg.items() if m not in shown):
        ax.scatter(
            a["planner_calls"],
            100 * a["success"],
            s=46,
            color=colours[(i + 3) % 10],
            marker=MARKERS[(i // 10 + 1) % len(MARKERS)],
            label=m,
            edgecolors="black",
            linewidths=0.4,
            zorder=3,
        )
    ax.set_xscale("log")
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(
        matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}" if v in (2, 3, 5, 20, 30, 50) else "")
    )
    ax.set_xlabel("planner calls per episode (log scale)")
    ax.set_ylabel("success, average over suites (%)")
    ax.set_ylim(-3, 103)
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def timeline_marks(row: dict[str, Any], tau: float | None = None) -> tuple[bool, float, list[tuple[int, float]]]:
    """What one episode's timeline draws: (whether its scores are a replan gate's probabilities, the
    threshold they are compared with, the (step, score) of each check that asked for a plan). Rows
    recorded before the runtime kept its replan steps mark every score over the threshold instead."""
    gate = row.get("score_name") == "replan_probability"
    threshold = tau if tau is not None else row.get("score_threshold")
    threshold = float(threshold if threshold is not None else method_named(row["method"]).edge.tau)
    scores = dict(zip(row.get("verify_steps", []), row.get("deviations", []), strict=True))
    if "replan_steps" in row:
        replans = [(s, scores[s]) for s in row["replan_steps"] if s in scores]
    else:
        replans = [(s, d) for s, d in scores.items() if d > threshold]
    return gate, threshold, replans


def timeline(row: dict[str, Any], path: Path, tau: float | None = None) -> Path:
    """A check's score over one episode against its threshold (`timeline_marks`), chunk starts (grey),
    the checks that asked for a plan (red) and perturbations (orange)."""
    gate, threshold, replans = timeline_marks(row, tau)
    fig, ax = plt.subplots(figsize=(8, 3.2))
    for i, step in enumerate(row.get("chunk_steps", [])):
        ax.axvline(step, color="0.7", lw=0.8, label="new chunk" if i == 0 else None)
    steps, devs = row.get("verify_steps", []), row.get("deviations", [])
    ax.plot(steps, devs, ".-", lw=1, ms=3, label="$p_{replan}$" if gate else "$\\mathcal{E}_t$")
    if replans:
        ax.scatter(*zip(*replans, strict=True), color="tab:red", zorder=3, s=18, label="replan")
    for i, p in enumerate(row.get("perturbations", [])):
        if "skipped" not in p:
            ax.axvline(p["step"], color="tab:orange", lw=1.5, ls="--", label=p["kind"] if i == 0 else None)
    name = "calibrated p" if gate else "τ"
    ax.axhline(threshold, color="k", ls=":", lw=1, label=f"{name} = {threshold:.3g}")
    ax.set_xlim(0, max(row["steps"], 1))
    ax.set_ylim(0, 1.25 * max([threshold, *devs]))
    ax.set_xlabel("step")
    ax.set_ylabel("replan probability" if gate else "deviation $\\mathcal{E}_t$")
    outcome = "success" if row["success"] else "failure"
    scene = scene_of(row)
    ax.set_title(f"{scene} · {row['method']} · {row['suite']} · seed {row['seed']} · {outcome} in {row['steps']} steps")
    ax.legend(fontsize=7, loc="upper right", ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
