"""`svvla eval`: real planner server and edge runtime, resumable results, tables with Wilson intervals."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v2 as imageio
import pytest
from svvla.client.recording import read_entity
from svvla.evaluation.methods import method_named, resolve
from svvla.evaluation.runner import EvalConfig, run_eval
from svvla.evaluation.tables import load_results, markdown, summarize, wilson


def test_wilson_interval_matches_the_published_values() -> None:
    lo, hi = wilson(0, 10)  # standard 95% Wilson intervals (e.g. Brown, Cai & DasGupta 2001)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    lo, hi = wilson(50, 50)
    assert lo == pytest.approx(0.9287, abs=1e-4) and hi == 1.0


def test_unknown_methods_and_methods_this_mode_cannot_run_are_refused_with_a_reason() -> None:
    with pytest.raises(ValueError, match="unknown method"):
        resolve(["base-kx"])
    with pytest.raises(ValueError, match="unknown method"):  # a draft proposes at least one token
        resolve(["spec-decoding-gamma0"])
    with pytest.raises(ValueError, match="autoregressive chunk"):
        resolve(["spec-decoding"], realtime=True)
    with pytest.raises(ValueError, match="only with --realtime"):
        resolve(["sv+prefetch"])


def test_any_point_of_the_tau_by_verify_every_grid_is_a_method() -> None:
    m = method_named("sv-tau0.3-every8")
    assert (m.edge.policy, m.verifier, m.edge.tau, m.edge.verify_every) == ("sv", "full", 0.3, 8)
    assert (method_named("sv-every4").edge.tau, method_named("sv-every4").edge.verify_every) == (0.2, 4)
    m = method_named("sv-tau0.25-every2-gap16")
    assert (m.edge.tau, m.edge.verify_every, m.edge.min_replan_gap) == (0.25, 2, 16)
    assert m.edge_config(plan_timeout=1.0).min_replan_gap == 16
    assert (method_named("sv-tau.35").edge.tau, method_named("sv-tau.35").edge.verify_every) == (0.35, 1)
    assert method_named("sv-tau0.4") is method_named("sv-tau0.4")  # listed names stay the listed methods
    g = method_named("base-k64-vgrip")
    assert (g.edge.policy, g.edge.execute_horizon, g.verifier, g.edge.verifier_gripper) == (
        "open-loop",
        64,
        "full",
        True,
    )
    assert method_named("sv-tau0.3-every8-vgrip").edge_config(plan_timeout=1.0).verifier_gripper
    assert not method_named("sv-every8").edge.verifier_gripper
    k16 = method_named("base-k16")
    assert (k16.edge.policy, k16.edge.execute_horizon, k16.verifier) == ("open-loop", 16, None)
    assert k16.edge_config(plan_timeout=1.0).execute_horizon == 16
    assert method_named("base-k8") is method_named("base-k8")
    sp = method_named("sv-plan-tau0.1-every4")
    assert (sp.edge.policy, sp.verifier, sp.edge.tau, sp.edge.verify_every) == ("sv", "plan", 0.1, 4)
    assert method_named("sv-plan-vgrip").verifier == "plan" and method_named("sv-tau0.1").verifier == "full"
    capped = method_named("sv-no-image-tau0.4-k8")
    assert (capped.edge.policy, capped.verifier, capped.edge.tau, capped.edge.execute_horizon) == (
        "sv",
        "no-image",
        0.4,
        8,
    )
    assert capped.edge_config(plan_timeout=1.0).execute_horizon == 8
    assert method_named("sv-no-context-gap4").verifier == "no-context" and method_named("sv-k16").verifier == "full"
    assert method_named("sv-tau0.3").edge.execute_horizon is None  # no cap: a chunk runs until it deviates or ends
    gc = method_named("sv-gripcheck-tau0.5-k16")
    assert (gc.verifier, gc.edge.tau, gc.edge.execute_horizon, gc.edge.gripper_check) == ("full", 0.5, 16, True)
    assert gc.edge_config(plan_timeout=1.0).gripper_check and not method_named("sv-tau0.5").edge.gripper_check
    rel = method_named("sv-no-image-rel-tau0.3")
    assert (rel.verifier, rel.edge.tau, rel.edge.relative_check, rel.edge.gripper_check) == (
        "no-image",
        0.3,
        True,
        False,
    )
    assert rel.edge_config(plan_timeout=1.0).relative_check and not method_named("sv").edge.relative_check
    bad_names = (
        "sv-tau1.5",
        "sv-tau0.1-plan",
        "sv-plan-plan",
        "sv-every0",
        "sv-every8-tau0.3",
        "sv-tau0.3x",
        "sv-gap65",
        "sv-k65",
        "sv-k0",
        "sv-k8-tau0.3",
        "sv-no-image-plan",
        "sv-tau0.5-gripcheck",
        "sv-rel-gripcheck",
        "sv-gripcheck-vgrip",
        "-vgrip",
    )
    bad_names += ("base-k65", "base-k0", "base-k08")
    p = method_named("sv-no-image+prefetch")
    assert (p.edge.policy, p.verifier, p.edge.tau, p.pacing.prefetch) == ("sv", "no-image", 0.2, True)
    assert (
        method_named("base-k3+prefetch").edge.execute_horizon,
        method_named("base-k3+prefetch").pacing.prefetch,
    ) == (3, True)
    assert method_named("sv+prefetch") == method_named("sv+prefetch")
    with pytest.raises(ValueError, match="only with --realtime"):
        resolve(["base-k3+prefetch"])
    assert resolve(["sv-tau0.3-every8+prefetch"], realtime=True)[0].edge.verify_every == 8
    c = method_named("sv-gate-correct+creep4+align")
    assert (c.pacing.keep_moving, c.pacing.stretch, (c.pacing.align == "position"), c.edge.gate_correct) == (
        True,
        4,
        True,
        True,
    )
    c = method_named("base-k12+prefetch+creep3")
    assert (c.edge.policy, c.edge.execute_horizon, c.pacing.prefetch, c.pacing.keep_moving, c.pacing.stretch) == (
        "open-loop",
        12,
        True,
        False,
        3,
    )
    with pytest.raises(ValueError, match="only with --realtime"):
        resolve(["sv+creep2"])
    bad_names += ("sv-no-replan+prefetch", "sv+prefetch+prefetch", "+prefetch")
    bad_names += ("base-k8+creep4", "sv+moving+creep2", "sv+creep0", "sv+creep4+creep4")
    for bad in bad_names:
        with pytest.raises(ValueError):
            method_named(bad)


def test_the_tau_sweep_plots_only_plain_sv_points(tmp_path: Path) -> None:
    from svvla.evaluation.plots import tau_sweep

    def rows(method: str) -> list[dict]:
        timing = {"planner_ms": 1.0, "transport_ms": 1.0, "verifier_ms": 1.0}
        return [{"suite": "goal", "method": method, "seed": s, "success": s % 2 == 0, "steps": 40,
                 "planner_calls": 5, "verifier_calls": 39, **timing} for s in range(4)]  # fmt: skip

    base = rows("base-k8")
    # sv-gap8 and sv-every8 share sv's tau but are other algorithms: no second tau point
    assert tau_sweep(base + rows("sv") + rows("sv-gap8") + rows("sv-every8"), tmp_path / "a.png", "t") is None
    assert tau_sweep(base + rows("sv") + rows("sv-tau0.35"), tmp_path / "b.png", "t") == tmp_path / "b.png"
    assert (tmp_path / "b.png").read_bytes()[:4] == b"\x89PNG"

    # a results row whose method this version does not know (an older file) still tabulates
    text = markdown(base + rows("sv") + rows("sv-retired-name"))
    assert "| sv-retired-name |" in text and "| sv | 0.2 | 1 | 0 |" in text


@pytest.mark.e2e  # episodes through a planner server process
def test_eval_runs_appends_resumes_and_tabulates(tmp_path: Path) -> None:
    cfg = EvalConfig(out=tmp_path, suites=["goal"], methods=["base-k8", "sv"], episodes=2, max_steps=12)
    lines: list[str] = []
    tables = run_eval(cfg, progress=lines.append)
    rows = load_results(tmp_path / "results.jsonl")
    assert sorted((r["method"], r["seed"]) for r in rows) == [
        ("base-k8", 10_000), ("base-k8", 10_001), ("sv", 10_000), ("sv", 10_001)
    ]  # fmt: skip
    for r in rows:
        assert r["suite"] == "goal" and r["steps"] == 12
        # base-k8 plans every 8 steps; sv verifies every step but those starting a chunk unchecked
        # (a deviation step is verified, then replanned)
        if r["method"] == "base-k8":
            assert r["planner_calls"] == 2 and r["verifier_calls"] == 0
        else:
            assert r["verifier_calls"] + r["planner_calls"] - r["replans"] == 12
    text = tables.read_text()
    assert "| base-k8 |" in text and "| sv |" in text and "(n=2)" in text
    # plots, and one sv episode rerun with its frames (the one with the most replans, ties to the lower
    # seed): timeline PNG and video of the same 12 steps
    pick = max((r for r in rows if r["method"] == "sv"), key=lambda r: (r["replans"], -r["seed"]))["seed"]
    stem = f"episode-static-sv-goal-{pick}"
    for name in ("success_vs_speedup-static.png", f"{stem}.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    video = next(p for p in tmp_path.iterdir() if p.stem == stem and p.suffix in (".gif", ".mp4"))
    assert len(imageio.mimread(video)) == 12
    # and its Rerun recording (the test environment has svvla[viz]): the same 12 steps, E_t as reported
    rerun_rows = read_entity(tmp_path / f"{stem}.rrd", "check/E_t")
    rerun_row = next(r for r in rows if r["method"] == "sv" and r["seed"] == pick)
    assert [r["step"] for r in rerun_rows] == rerun_row["verify_steps"]
    assert [r["Scalars:scalars"][0] for r in rerun_rows] == pytest.approx(rerun_row["deviations"], abs=1e-4)
    assert len(read_entity(tmp_path / f"{stem}.rrd", "camera/agentview")) == 12
    stats = summarize(rows)
    assert stats[("goal", "base-k8")]["speedup_projected"] == pytest.approx(1.0)

    # a second run of the same command runs nothing new; a larger budget runs only the new seeds
    lines.clear()
    cfg = EvalConfig(**{**cfg.__dict__, "video": False})
    run_eval(cfg, progress=lines.append)
    assert any("4 of 4 episodes already" in line for line in lines)
    assert len(load_results(tmp_path / "results.jsonl")) == 4
    run_eval(EvalConfig(**{**cfg.__dict__, "episodes": 3, "methods": ["base-k8"], "rerun_all": True}), lines.append)
    rows = [json.loads(x) for x in (tmp_path / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 5 and rows[-1]["seed"] == 10_002 and rows[-1]["method"] == "base-k8"
    # --rerun-all: a recording of each episode run, and only those
    assert [p.name for p in (tmp_path / "rerun").iterdir()] == ["static-base-k8-goal-10002.rrd"]
    assert len(read_entity(tmp_path / "rerun" / "static-base-k8-goal-10002.rrd", "action/executed")) == 1 + 12
    assert "Table 3 (static)" in tables.read_text() and "| sv | 0.2 | 1 |" in tables.read_text()

    # dynamic scenes are their own rows (same seeds, not mistaken for done) and their own tables
    dyn = EvalConfig(**{**cfg.__dict__, "methods": ["base-k8"], "dynamic": True})
    text = run_eval(dyn, progress=lines.append).read_text()
    rows = load_results(tmp_path / "results.jsonl")
    assert [(r["scene"], r["seed"]) for r in rows if r.get("scene") == "dynamic"] == [
        ("dynamic", 10_000), ("dynamic", 10_001)
    ]  # fmt: skip
    assert all(isinstance(r["perturbations"], list) for r in rows if r.get("scene") == "dynamic")
    assert "## Static scenes" in text and "## Dynamic scenes" in text and "Table 1 (dynamic)" in text


@pytest.mark.e2e  # episodes through a planner server process
def test_realtime_eval_counts_stalls_that_prefetch_removes(tmp_path: Path) -> None:
    """A planner padded to 150 ms per pass (3 ticks at 20 Hz): BASE-k8 stalls at every chunk, with
    prefetch only while waiting for the first."""
    cfg = EvalConfig(
        out=tmp_path,
        suites=["goal"],
        methods=["base-k8", "base-k8+prefetch"],
        episodes=1,
        max_steps=40,
        realtime=True,
        planner_latency_ms=150.0,
        video=False,
        command="svvla eval (realtime test)",
    )
    text = run_eval(cfg, progress=lambda _: None).read_text()
    rows = {r["method"]: r for r in load_results(tmp_path / "results.jsonl")}
    assert {r["scene"] for r in rows.values()} == {"static-realtime-150ms"}
    base, pre = rows["base-k8"], rows["base-k8+prefetch"]
    # a trained planner may succeed before the 40-tick cap: compare stalls per tick, not in total
    for row in (base, pre):
        assert 0 < row["steps"] <= 40 and row["wall_s"] >= row["steps"] / 20 * 0.95
    assert base["hold_steps"] >= 2 * base["planner_calls"]  # >= 2 of every ~3 ticks of a pass are stalls
    assert pre["hold_steps"] / pre["steps"] < base["hold_steps"] / base["steps"] / 2
    assert "## Static scenes, real time at 20 Hz (planner ≥ 150ms per pass)" in text
    assert (tmp_path / "commands.txt").read_text() == "svvla eval (realtime test)\n"


def _row(method: str, success: bool, calls: int, steps: int, scene: str = "static", **extra: object) -> dict:
    return {"scene": scene, "suite": "goal", "method": method, "seed": 0, "success": success, "planner_calls": calls,
            "steps": steps, "chunk_steps": [], "verify_steps": [], "deviations": [], **extra}  # fmt: skip


def test_eval_analyze_answers_its_three_questions_from_results_rows(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from svvla.cli import main as svvla_main
    from svvla.evaluation.analyze import calls_by_outcome, perturbation_outcomes, replan_index

    base = [_row("base-k8", True, 2, 40), _row("base-k8", True, 4, 60), _row("base-k8", False, 30, 300)]
    (calls,) = calls_by_outcome(base)
    assert calls["calls_success"] == 3.0 and calls["calls_failure"] == 30.0 and calls["steps_failure"] == 300.0
    assert calls["success"] == pytest.approx(2 / 3) and calls["failure_share_of_calls"] == pytest.approx(30 / 36)
    assert calls["unneeded_replans_success"] is None  # open loop: no deviation replans
    gated = [_row("sv-gate-tau0.1", True, 3, 40, replan_needs=[0.02, 0.3]), _row("sv-gate-tau0.1", True, 2, 30,
             replan_needs=[0.1]), _row("sv-gate-tau0.1", False, 9, 300, replan_needs=[0.01] * 8)]  # fmt: skip
    # the successes' three replans: 0.02 and 0.1 within tau 0.1 (the failure's are left out)
    assert calls_by_outcome(gated)[0]["unneeded_replans_success"] == pytest.approx(2 / 3)

    dynamic = [
        _row("base-k8", False, 9, 300, "dynamic", perturbations=[{"kind": "slip", "step": 5}], chunk_steps=[0, 8, 16]),
        _row("base-k8", True, 5, 90, "dynamic", perturbations=[{"kind": "slip", "step": 9}], chunk_steps=[0, 8, 16]),
        _row("base-k8", True, 5, 90, "dynamic", perturbations=[{"kind": "target", "step": 3, "skipped": "no room"}]),
    ]
    table = {r["kind"]: r for r in perturbation_outcomes(base + dynamic)}  # static rows are left out
    assert (table["slip"]["successes"], table["slip"]["episodes"]) == (1, 2)
    assert table["target-skipped"]["episodes"] == 1 and "none" not in table
    assert table["reaction"]["episodes"] == 2 and table["reaction"]["median_steps"] == 7  # steps 3 and 7
    assert table["reaction"]["within_4"] == 0.5

    # chunks start at steps 0 and 5; the check at step 5 rejected the first chunk (its index 5), the one
    # at step 6 is the new chunk's index 1
    sv = _row("sv", False, 2, 7, config={"policy": "sv", "tau": 0.2}, chunk_steps=[0, 5],
              verify_steps=[1, 2, 3, 4, 5, 6], deviations=[0.1, 0.3, 0.1, 0.1, 0.25, 0.1])  # fmt: skip
    bins = {r["bin"]: r for r in replan_index([*base, sv])}  # base-k8 is not verified: no rows
    assert bins["1"]["checks"] == 2 and bins["1"]["over_tau"] == 0.0
    assert bins["2-7"]["checks"] == 4 and bins["2-7"]["over_tau"] == 0.5 and bins["8-15"]["checks"] == 0
    assert bins["chunks"]["checks"] == 2 and bins["chunks"]["one_action"] == 0.0

    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in [*base, *dynamic, sv]))
    assert svvla_main(["eval", "analyze", "calls", str(tmp_path)]) == 0
    other = tmp_path / "other"  # several files: their rows together, as one table
    other.mkdir()
    (other / "results.jsonl").write_text(json.dumps(_row("base-k8", False, 10, 300)) + "\n")
    capsys.readouterr()
    assert svvla_main(["eval", "analyze", "calls", str(tmp_path), str(other / "results.jsonl")]) == 0
    (line,) = [row for row in capsys.readouterr().out.splitlines() if "base-k8" in row and "static" in row]
    assert "| 4 |" in line and "0.500" in line  # 4 static base-k8 episodes, 2 of them successes
    with pytest.raises(SystemExit) as exit_info:
        svvla_main(["eval", "analyze", "calls", str(tmp_path / "missing.jsonl")])
    assert exit_info.value.code == 2
    results.write_text(json.dumps(base[0]) + "\n{not json\n")
    with pytest.raises(SystemExit) as exit_info:  # a broken file is one line and status 2, not a traceback
        svvla_main(["eval", "analyze", "calls", str(results)])
    assert exit_info.value.code == 2
