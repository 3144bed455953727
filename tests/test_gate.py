"""The replan gate: its calibration rule, its AUC, the runtime's use of it, and rollouts -> training -> thresholds."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from svvla.client.gate import GateConfig, GateModel, TorchGate, calibrate, lookahead, roc_auc
from svvla.client.runtime import EdgeConfig, EdgeRuntime
from svvla.evaluation.methods import method_named

from tests.fakes import TINY_GATE, ScriptedGate, ScriptedPlanner, StepEnv, tags


def test_calibrated_threshold_misses_about_the_stated_share_of_needed_replans_on_new_data() -> None:
    rng = np.random.default_rng(0)
    n = 4000
    needed = rng.random(n) < 0.3
    scores = np.where(needed, rng.beta(5, 2, n), rng.beta(2, 5, n))
    fresh_needed = rng.random(n) < 0.3
    fresh = np.where(fresh_needed, rng.beta(5, 2, n), rng.beta(2, 5, n))
    previous = -1.0
    for miss in (0.05, 0.1, 0.2, 0.4):
        p = calibrate(scores, needed, miss)
        assert p > previous  # a larger tolerated miss rate never lowers the threshold
        previous = p
        # conformal: a new exchangeable needed replan is missed with probability misses / (n + 1) <= miss
        assert np.sum(scores[needed] <= p) / (needed.sum() + 1) <= miss
        assert abs(np.mean(fresh[fresh_needed] <= p) - miss) < 0.03  # on new data: about the stated rate
    assert calibrate(scores, needed, 0.0) < scores[needed].min()  # miss nothing: below every needed score
    assert calibrate(scores, np.zeros(n, bool), 0.1) == 1.0  # nothing needed: never replan
    with pytest.raises(ValueError):
        calibrate(scores, needed, 1.0)


def test_roc_auc_is_the_share_of_positive_negative_pairs_ranked_right() -> None:
    rng = np.random.default_rng(1)
    scores = rng.integers(0, 6, 300).astype(float)  # many ties
    labels = rng.random(300) < 0.4
    pos, neg = scores[labels], scores[~labels]
    pairs = (pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean()
    assert roc_auc(scores, labels) == pytest.approx(pairs)
    assert roc_auc(labels.astype(float), labels) == 1.0
    assert np.isnan(roc_auc(scores, np.zeros(300, bool)))


def test_lookahead_repeats_the_last_action_past_the_chunk_end() -> None:
    chunk = np.arange(5 * 7, dtype=np.float32).reshape(5, 7)
    assert np.array_equal(lookahead(chunk, 1).reshape(4, 7), chunk[[1, 2, 3, 4]])
    assert np.array_equal(lookahead(chunk, 3).reshape(4, 7), chunk[[3, 4, 4, 4]])


def test_the_runtime_replans_where_the_gate_passes_its_threshold_and_never_past_the_chunk() -> None:
    env = StepEnv(length=80)
    planner = ScriptedPlanner()
    gate = ScriptedGate(high_at={5, 12})
    rt = EdgeRuntime(env, planner, gate, EdgeConfig(policy="sv", tau=0.2, gate_miss=0.1))
    stats = rt.run_episode(seed=0)
    assert planner.seen_steps == [0, 5, 12, 76]  # the two gated replans, then the third chunk runs out at 64
    assert stats.replans == 2 and stats.planner_calls == 4
    assert all(i < 64 for _, i in tags(env))  # never an index past the chunk
    assert [s for s, _, _ in gate.seen][:4] == [1, 2, 3, 4]  # checked from the chunk's second action
    # the gate sees the index of the action it checks and that action, normalised (bounds [-1, 1] here)
    for step, idx, tag in gate.seen:
        assert tag == pytest.approx(0.001 * (planner.seen_steps.index(step - idx) * 100 + 100 + idx), abs=1e-6)
    assert stats.deviations[:4] == [0.1] * 4 and stats.deviations[4] == 0.9
    # the episode says what its scores are and where it replanned; its timeline marks those checks
    from svvla.evaluation.plots import timeline_marks

    row = {**stats.to_json(), "method": "sv-gate"}
    assert row["score_name"] == "replan_probability" and row["score_threshold"] == gate.threshold(0.2, 0.1)
    assert row["replan_steps"] == [5, 12]
    assert timeline_marks(row) == (True, gate.threshold(0.2, 0.1), [(5, 0.9), (12, 0.9)])


def test_a_timeline_marks_the_checks_that_replanned_not_every_score_over_the_threshold() -> None:
    from svvla.evaluation.plots import timeline_marks

    row = {"method": "sv", "verify_steps": [1, 2, 3], "deviations": [0.1, 0.5, 0.6], "score_threshold": 0.2}
    # step 2 went over tau in a chunk too young to replan (the verifier's action ran instead)
    assert timeline_marks({**row, "score_name": "E_t", "replan_steps": [3]}) == (False, 0.2, [(3, 0.6)])
    # a row recorded before replan steps were kept: every score over tau, as before
    assert timeline_marks(row) == (False, 0.2, [(2, 0.5), (3, 0.6)])
    assert timeline_marks({k: v for k, v in row.items() if k != "score_threshold"}, tau=0.55)[2] == [(3, 0.6)]


def test_a_gated_chunk_younger_than_the_replan_gap_is_not_checked() -> None:
    env = StepEnv(length=30)
    planner = ScriptedPlanner()
    gate = ScriptedGate(high_at={2, 5, 6})
    stats = EdgeRuntime(env, planner, gate, EdgeConfig(policy="sv", tau=0.2, min_replan_gap=3)).run_episode(seed=0)
    # step 2 (index 2) is too young to gate; step 5 (index 5) replans; step 6 is index 1 of the new chunk: not gated
    assert planner.seen_steps == [0, 5] and stats.replans == 1
    assert [s for s, _, _ in gate.seen][:3] == [3, 4, 5] and 6 not in [s for s, _, _ in gate.seen]
    assert all(i >= 3 for _, i, _ in gate.seen)


def test_a_correcting_gate_moves_every_action_past_a_chunks_first_and_never_runs_past_the_chunk() -> None:
    env = StepEnv(length=100)
    planner = ScriptedPlanner()
    gate = ScriptedGate(high_at={1}, correct=True)
    config = EdgeConfig(policy="sv", tau=0.2, gate_miss=0.1, replan_backoff=16, gate_correct=True)
    stats = EdgeRuntime(env, planner, gate, config).run_episode(seed=0)
    executed = tags(env)
    assert planner.seen_steps == [0, 1, 65]  # the gated replan at step 1, then the second chunk runs out at 64
    assert all(i < 64 for _, i in executed)  # corrected or not, never an index past the chunk held
    firsts = [t for t, (_, i) in enumerate(executed) if i == 0]
    assert firsts == [0, 1, 65]
    for t, action in enumerate(env.executed):  # a chunk's first action as planned, every later one corrected
        assert action[1] == pytest.approx(0.0 if t in firsts else 0.5)
    # step 2 (age 1 after a quick replan at gap 1) is not checked (the gap doubled to 2) but still corrected
    assert 2 not in stats.verify_steps and 2 in [s for s, _, _ in gate.seen] and 3 in stats.verify_steps
    assert stats.corrections == 100 - len(firsts)


@pytest.mark.parametrize("correct_min, moved", [(0.0, True), (0.03, True), (0.04, False)])
def test_a_correction_smaller_than_correct_min_keeps_the_planned_action(correct_min: float, moved: bool) -> None:
    env = StepEnv(length=10)
    config = EdgeConfig(policy="sv", tau=0.2, gate_miss=0.1, gate_correct=True, correct_min=correct_min)
    stats = EdgeRuntime(env, ScriptedPlanner(), ScriptedGate(set(), correct=True), config).run_episode(seed=0)
    # the scripted correction moves one dimension by 0.5 of the normalised range [-1, 1]: E_t = 0.5 / 14 ~ 0.036
    assert [a[1] for a in env.executed[1:]] == pytest.approx([0.5 if moved else 0.0] * 9)
    assert stats.corrections == (9 if moved else 0)


def test_correction_needs_a_gate_with_a_correction_head() -> None:
    with pytest.raises(ValueError, match="correction head"):
        EdgeRuntime(StepEnv(length=3), ScriptedPlanner(), ScriptedGate(set()), EdgeConfig(gate_correct=True))
    with pytest.raises(ValueError):
        EdgeConfig(policy="open-loop", gate_correct=True)


@pytest.mark.parametrize(
    "config",
    [
        EdgeConfig(policy="sv", tau=0.2, relative_check=True),
        EdgeConfig(policy="verifier-action"),
        EdgeConfig(policy="sv", tau=0.25),  # no head calibrated for it
        EdgeConfig(policy="sv", tau=0.2, gate_miss=0.3),  # no threshold for that miss rate
    ],
)
def test_the_runtime_refuses_a_gate_where_it_cannot_decide(config: EdgeConfig) -> None:
    with pytest.raises(ValueError):
        EdgeRuntime(StepEnv(length=3), ScriptedPlanner(), ScriptedGate(set()), config)


def test_gate_methods_carry_tau_and_miss_rate_and_miss_belongs_to_the_gate() -> None:
    m = method_named("sv-gate-tau0.25-miss0.2")
    assert (m.verifier, m.edge.tau, m.edge.gate_miss, m.edge.policy) == ("gate", 0.25, 0.2, "sv")
    assert m.edge_config(5.0).gate_miss == 0.2
    assert method_named("sv-gate").edge.gate_miss == 0.1
    with pytest.raises(ValueError):
        method_named("sv-tau0.2-miss0.1")
    c = method_named("sv-gate-correct-tau0.25-miss0.2")
    assert (c.verifier, c.edge.tau, c.edge.gate_miss, c.edge.replan_backoff) == (
        "gate",
        0.25,
        0.2,
        m.edge.replan_backoff,
    )
    assert c.edge_config(5.0).gate_correct and not m.edge_config(5.0).gate_correct
    assert method_named("sv-gate-correct-gap4").edge_config(5.0).min_replan_gap == 4
    budget = method_named("sv-gate-correct-tau0.1-miss0.3-budget6r24").edge_config(5.0)
    assert (budget.tau, budget.gate_miss, budget.replan_budget, budget.budget_refill) == (0.1, 0.3, 6, 24)
    assert method_named("sv-gate-correct").edge_config(5.0).replan_budget == 0  # no budget unless named
    confirm = method_named("sv-gate-correct-tau0.1-budget2r48-confirm0.2").edge_config(5.0)
    assert (confirm.replan_budget, confirm.budget_refill, confirm.confirm_tau) == (2, 48, 0.2)
    for screened in ("-quick2", "-budget2r48a100", "-confirm0.2r", "-confirm0.1-raise0.05", "-rmin0.12"):
        with pytest.raises(ValueError, match="unknown method"):  # knobs measured and taken out
            method_named("sv-gate-correct-tau0.1" + screened)
    with pytest.raises(ValueError, match="unknown method"):
        method_named("base-k8-budget6r24")  # the budget limits deviation replans: sv only


@pytest.mark.parametrize(
    "point",
    [
        {},
        {"tau": 0.6, "gate_miss": 0.3, "replan_budget": 8, "budget_refill": 32},
        {"tau": 0.25, "replan_backoff": 32},
        {"tau": 0.2, "gate_miss": 0.05, "replan_budget": 4},
        {"tau": 0.1, "confirm_tau": 0.15},
        {"tau": 0.1, "confirm_tau": 0.1, "replan_budget": 4},
    ],
)
def test_an_operating_points_method_name_runs_exactly_that_point(point: dict[str, Any]) -> None:
    from svvla.client.gate import OperatingPoint

    op = OperatingPoint(**point)
    config = method_named(op.method()).edge_config(5.0)
    with pytest.raises(ValueError, match="replan_backoff"):  # refused when made, not when EDGE_DEFAULT is named
        OperatingPoint(**{**point, "replan_backoff": 0})
    assert config.gate_correct and {k: getattr(config, k) for k in op.edge_settings()} == op.edge_settings()


def test_a_gate_keeps_its_operating_point_only_where_it_has_that_head_and_calibration(tmp_path: Path) -> None:
    from svvla.client.gate import OperatingPoint

    gate = TorchGate(GateModel(TINY_GATE), {"0.2": {"0.1": 0.37, "0.3": 0.2}})
    with pytest.raises(ValueError, match="heads for tau"):
        gate.with_operating_point(OperatingPoint(tau=0.55))
    with pytest.raises(ValueError, match="no calibration"):
        gate.with_operating_point(OperatingPoint(tau=0.2, gate_miss=0.2))
    gate.with_operating_point(OperatingPoint(tau=0.2, gate_miss=0.3, replan_budget=8)).save(tmp_path / "g")
    assert TorchGate.load(tmp_path / "g").operating_point == OperatingPoint(tau=0.2, gate_miss=0.3, replan_budget=8)
    meta = json.loads((tmp_path / "g" / "gate.json").read_text())
    meta["operating_point"]["tau"] = 0.15  # a head the gate has, with no calibration: refused at load
    (tmp_path / "g" / "gate.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"no calibration for tau 0\.15"):
        TorchGate.load(tmp_path / "g")


def test_a_saved_gate_loads_with_its_calibration_and_scores_alike(tmp_path: Path) -> None:
    import torch

    torch.manual_seed(0)
    gate = TorchGate(GateModel(TINY_GATE), {"0.2": {"0.1": 0.37}})
    gate.save(tmp_path / "g")
    back = TorchGate.load(tmp_path / "g")
    obs = {"images": {"agentview": np.full((32, 32, 3), 77, np.uint8)}, "proprio": np.ones(8, np.float32)}
    chunk = np.linspace(-1, 1, 64 * 7, dtype=np.float32).reshape(64, 7)
    p1 = gate.replan_probability(obs, np.ones(3), chunk, 5, 0.2)
    assert 0.0 < p1 < 1.0
    assert back.replan_probability(obs, np.ones(3), chunk, 5, 0.2) == pytest.approx(p1, abs=1e-6)
    assert gate.replan_probability(obs, np.ones(3), chunk, 6, 0.2) != pytest.approx(p1, abs=1e-9)  # index matters
    assert back.threshold(0.2, 0.1) == 0.37
    with pytest.raises(ValueError):
        back.threshold(0.2, 0.05)
    with pytest.raises(ValueError):
        back.threshold(0.12, 0.1)


def test_rollouts_label_states_with_fresh_plans_and_train_a_calibrated_gate(tmp_path: Path) -> None:
    from svvla.client.deviation import normalize_action
    from svvla.protocol import Observation
    from svvla.server.oft import OFTPlanner
    from svvla.sim.env import TabletopEnv
    from svvla.train.gate import GateSamples, GateTrainConfig, load_rollouts, scores, train_gate
    from svvla.train.rollouts import RolloutConfig, collect_rollouts, downsample

    planner_dir = tmp_path / "planner"
    OFTPlanner.fresh(seed=3).save(planner_dir)
    for name, seed in (("train", 50_000), ("cal", 60_000)):
        cfg = RolloutConfig(
            tmp_path / name, planner_dir, "object", episodes=2, first_seed=seed, max_steps=10, shard_episodes=1
        )
        assert len(collect_rollouts(cfg, progress=lambda _: None)) == 2
    data = load_rollouts([tmp_path / "train"])
    assert set(np.unique(data["seed"])) == {50_000, 50_001} and data["image_wrist"].shape[1:] == (64, 64, 3)
    # a sample's label is the fresh plan's deviation from the stale chunk's action, recomputed here
    planner = OFTPlanner.load(planner_dir)
    low, high = np.asarray(planner.norm.action_low), np.asarray(planner.norm.action_high)
    env = TabletopEnv("object", max_steps=10)
    obs, _ = env.reset(seed=50_000)
    chunk = planner.plan([Observation(**obs)]).actions[0]
    obs, *_ = env.step(chunk[0])
    first = int(np.flatnonzero(data["seed"] == 50_000)[0])
    assert data["index"][first] == 1 and data["step"][first] == 1
    fresh = planner.plan([Observation(**obs)]).actions[0, 0]
    want = np.abs(normalize_action(fresh, low, high) - normalize_action(chunk[1], low, high)).sum() / 14
    assert data["deviation"][first] == pytest.approx(want, abs=1e-5)
    assert np.allclose(data["fresh"][first], normalize_action(fresh, low, high), atol=1e-6)  # the correction's target
    assert np.array_equal(data["image_wrist"][first], downsample(obs["images"]["wrist"], 64))
    # and the fresh plan's next 16 actions beside the scripted expert's clean course from the same state
    from svvla.sim.branch import expert_continuation
    from svvla.sim.expert import ExpertConfig, ScriptedExpert

    planned = planner.plan([Observation(**obs)]).actions[0]
    assert np.allclose(data["fresh_chunk"][first], normalize_action(planned[:16], low, high), atol=1e-6)
    env.reset(seed=50_000)
    expert = ScriptedExpert(env, ExpertConfig(), np.random.default_rng(50_000))
    expert.act()  # its phase follows every state, as in the rollout
    env.step(chunk[0])
    course = expert_continuation(env, expert, expert.act(), 16)
    assert np.allclose(data["expert_chunk"][first], normalize_action(course, low, high), atol=1e-5)
    assert not np.allclose(data["expert_chunk"][first], data["fresh_chunk"][first], atol=1e-2)  # an untrained planner
    env.close()

    gcfg = GateConfig(
        image_size=64, patch=16, dim=16, depth=1, heads=2, hidden=16, context_dim=data["context"].shape[1], correct=True
    )
    tcfg = GateTrainConfig(
        correct=True,
        data=[tmp_path / "train"],
        calibration=[tmp_path / "cal"],
        out=tmp_path / "run",
        gate=gcfg,
        steps=4,
        batch_size=8,
        eval_every=2,
        save_every=2,
        log_every=2,
        bf16=False,
        val_fraction=0.5,
    )
    gate = TorchGate.load(train_gate(tcfg, log=lambda _: None))
    cal = load_rollouts([tmp_path / "cal"])
    probs, dev, left, stale = scores(gate.model, GateSamples(cal, np.arange(len(cal["index"]))))
    # the correction head's deviation left from the fresh plan, as the gate's own estimate recomputes it
    assert gate.corrects and left is not None and left.shape == dev.shape
    assert stale is not None and np.allclose(stale, dev, atol=1e-5)  # E*_t recomputed from the stale a_t
    j = int(np.argmax(dev))
    sample = {"images": {c: cal[f"image_{c}"][j] for c in ("agentview", "wrist")}, "proprio": cal["proprio"][j]}
    _, est = gate.assess(sample, cal["context"][j], cal["chunk"][j], int(cal["index"][j]), 0.2)
    assert est is not None and np.abs(est - cal["fresh"][j]).sum() / 14 == pytest.approx(left[j], abs=1e-5)
    record = json.loads((tmp_path / "run" / "gate" / "gate.json").read_text())["training"]
    assert record["correction"]["mean_deviation_stale"] == pytest.approx(float(dev.mean()), abs=1e-4)
    # the gate is for the planner that drove its rollouts: the identity a server of it reports
    from svvla.protocol.identity import PlannerIdentity

    spec = planner.spec()
    assert gate.trained_for == PlannerIdentity.from_parts(spec.model, spec.checkpoint) and gate.trained_for.weights
    assert record["planner_identity"] == gate.trained_for.to_json()
    for i, tau in enumerate(gcfg.taus):
        needed = dev > tau
        for miss in (0.1, 0.3):
            p = gate.threshold(tau, miss)
            if needed.any():  # the conformal bound on its calibration data
                assert np.sum(probs[needed, i] <= p) / (needed.sum() + 1) <= miss
            else:
                assert p == 1.0

    # fine-tuned from it with replans labelled by what the correction leaves: calibrated on that label
    with pytest.raises(ValueError, match="needs --correct"):
        train_gate(tcfg.model_copy(update={"correct": False, "label": "corrected", "gate": None}), log=lambda _: None)
    tuned = TorchGate.load(
        train_gate(
            tcfg.model_copy(update={"label": "corrected", "init": tmp_path / "run" / "gate", "out": tmp_path / "run2"}),
            log=lambda _: None,
        )
    )
    probs2, dev2, left2, _ = scores(tuned.model, GateSamples(cal, np.arange(len(cal["index"]))))
    assert np.array_equal(dev2, dev) and left2 is not None
    for i, tau in enumerate(gcfg.taus):
        needed = left2 > tau
        p = tuned.threshold(tau, 0.1)
        if needed.any():
            assert np.sum(probs2[needed, i] <= p) / (needed.sum() + 1) <= 0.1
        else:
            assert p == 1.0

    # with a label window the thresholds are calibrated on the windowed E*_t of the calibration states
    from svvla.train.gate import windowed_deviation

    windowed = TorchGate.load(
        train_gate(tcfg.model_copy(update={"label_window": 3, "out": tmp_path / "run3"}), log=lambda _: None)
    )
    probs3, *_ = scores(windowed.model, GateSamples(cal, np.arange(len(cal["index"]))))
    smooth = windowed_deviation(cal, 3)
    assert not np.allclose(smooth, dev)
    for i, tau in enumerate(gcfg.taus):
        needed = smooth > tau
        if needed.any():
            assert np.sum(probs3[needed, i] <= windowed.threshold(tau, 0.1)) / (needed.sum() + 1) <= 0.1

    # labelled by what a replan buys, fine-tuned under new taus: calibrated on that label, heads renamed
    from svvla.train.gate import replan_benefit

    benefit = TorchGate.load(
        train_gate(
            tcfg.model_copy(
                update={
                    "label": "benefit",
                    "label_horizon": 4,
                    "taus": (0.05, 0.1, 0.2, 0.4, 0.8),
                    "gate": None,
                    "init": tmp_path / "run" / "gate",
                    "out": tmp_path / "run4",
                }
            ),
            log=lambda _: None,
        )
    )
    assert benefit.cfg.taus == (0.05, 0.1, 0.2, 0.4, 0.8)
    probs4, _, _, stale4 = scores(benefit.model, GateSamples(cal, np.arange(len(cal["index"]))))
    bought = replan_benefit(cal, 4)
    assert not np.allclose(bought, dev)
    # whatever the label, the correction's report compares the stale a_t's E*_t with what it leaves
    assert stale4 is not None and np.allclose(stale4, dev, atol=1e-5)
    record4 = json.loads((tmp_path / "run4" / "gate" / "gate.json").read_text())["training"]
    assert record4["correction"]["mean_deviation_stale"] == pytest.approx(float(dev.mean()), abs=1e-4)
    assert all("over_tau_after_correction" not in row for row in record4["report"].values())
    for i, tau in enumerate(benefit.cfg.taus):
        needed = bought > tau
        if needed.any():
            assert np.sum(probs4[needed, i] <= benefit.threshold(tau, 0.1)) / (needed.sum() + 1) <= 0.1
        else:
            assert benefit.threshold(tau, 0.1) == 1.0
    with pytest.raises(ValueError, match="record 16 actions ahead"):
        train_gate(tcfg.model_copy(update={"label": "benefit", "label_horizon": 17}), log=lambda _: None)

    # labelled over the arm alone, fine-tuned from the first gate: it says so (the edge measures its replans
    # alike) and is calibrated on the arm's E*_t of the calibration states
    from svvla.train.gate import arm_deviation

    arm = TorchGate.load(
        train_gate(
            tcfg.model_copy(
                update={"label": "arm", "gate": None, "init": tmp_path / "run" / "gate", "out": tmp_path / "run5"}
            ),
            log=lambda _: None,
        )
    )
    assert arm.cfg.measure == "arm" and gate.cfg.measure == "action"
    record5 = json.loads((tmp_path / "run5" / "gate" / "gate.json").read_text())["training"]
    assert all("over_tau_after_correction" not in row for row in record5["report"].values())  # (a 7-D deviation)
    probs5, *_ = scores(arm.model, GateSamples(cal, np.arange(len(cal["index"]))))
    arm_dev = arm_deviation(cal)
    assert not np.allclose(arm_dev, dev)
    for i, tau in enumerate(arm.cfg.taus):
        needed = arm_dev > tau
        if needed.any():
            assert np.sum(probs5[needed, i] <= arm.threshold(tau, 0.1)) / (needed.sum() + 1) <= 0.1
    with pytest.raises(ValueError, match="measures E\\*_t over the action"):  # an action gate's config, arm labels
        train_gate(tcfg.model_copy(update={"label": "arm", "out": tmp_path / "run6"}), log=lambda _: None)


def test_a_replans_benefit_is_how_much_farther_the_stale_path_strays_from_the_experts() -> None:
    from svvla.train.gate import replan_benefit

    still = np.zeros((1, 3, 7), np.float32)
    still[..., 6] = -1.0  # the expert stands still with the gripper open
    chunk = still.copy()
    chunk[0, 1, 0], chunk[0, 2, 0] = 0.5, 1.0  # the stale chunk at index 1: x moves 0.5, then 1.0 (its last, held)
    chunk[0, 2, 6] = 1.0  # and it closes the gripper at its last action
    fresh = still.copy()
    fresh[0, 0, 1] = 0.3  # the fresh plan moves y 0.3 once
    data = {"chunk": chunk, "index": np.array([1]), "fresh_chunk": fresh, "expert_chunk": still.copy()}
    # stale path over 3 actions: x at 0.5, 1.5, 2.5 -> mean over 3 steps x 3 dims (4.5 / 9); gripper closed
    # on 2 of 3 steps -> 2/3; fresh path: y at 0.3 on every step -> 0.9 / 9
    want = 4.5 / 9 + (1 + 1 + 0) / 3 - 0.9 / 9
    assert replan_benefit(data, 3)[0] == pytest.approx(want)
    assert replan_benefit(data, 1)[0] == pytest.approx(0.5 / 3 - 0.3 / 3)
    with pytest.raises(ValueError, match="expert's course"):
        replan_benefit({k: v for k, v in data.items() if k != "expert_chunk"}, 1)


def test_corrected_labels_come_from_what_the_correction_leaves_and_do_not_train_it() -> None:
    import torch
    from svvla.train.gate import targets

    taus = torch.tensor([0.1, 0.2])
    fresh = torch.zeros(3, 7)
    corrected = torch.stack([torch.zeros(7), torch.full((7,), 0.3), torch.full((7,), 0.5)]).requires_grad_()
    dev = torch.tensor([0.9, 0.9, 0.0])  # the stale action's deviation says otherwise
    labels, target = targets("corrected", dev, corrected, fresh, taus)
    assert target.tolist() == pytest.approx([0.0, 0.15, 0.25])
    assert labels.tolist() == [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]
    assert not target.requires_grad  # the correction head learns the fresh plan, not to please the labels
    stale, target = targets("stale", dev, corrected, fresh, taus)
    assert stale.tolist() == [[1.0, 1.0], [1.0, 1.0], [0.0, 0.0]] and target is dev
    with pytest.raises(ValueError, match="correction head"):
        targets("corrected", dev, None, None, taus)


def test_a_windowed_label_averages_only_the_states_where_the_same_chunk_ran_on() -> None:
    from svvla.train.gate import windowed_deviation

    data = {  # one chunk over steps 5-7, a replan, a new chunk at step 9, another episode
        "deviation": np.array([0.1, 0.3, 0.2, 0.9, 0.5]),
        "episode": np.array([1, 1, 1, 1, 2]),
        "step": np.array([5, 6, 7, 9, 0]),
        "index": np.array([1, 2, 3, 1, 1]),
    }
    assert windowed_deviation(data, 3).tolist() == pytest.approx([0.2, 0.25, 0.2, 0.9, 0.5])
    assert windowed_deviation(data, 1).tolist() == pytest.approx(data["deviation"].tolist())
    jump = {**data, "index": np.array([1, 2, 1, 1, 1])}  # step 7 is a new chunk's: not the same chunk's future
    assert windowed_deviation(jump, 3).tolist() == pytest.approx([0.2, 0.3, 0.2, 0.9, 0.5])


def _rows(method: str, successes: int, calls: float, n: int = 10) -> list[dict[str, Any]]:
    return [
        {
            "scene": "static",
            "suite": "object",
            "method": method,
            "seed": 20_000 + i,
            "success": i < successes,
            "steps": 60,
            "planner_calls": calls,
            "verifier_calls": 0.0 if method.startswith("base") else 59.0,
        }
        for i in range(n)
    ]


def test_the_frontier_figure_and_margin_come_from_a_small_results_file(tmp_path: Path) -> None:
    from svvla.evaluation.plots import _averages, frontier, frontier_margin, open_loop_frontier

    rows = (
        _rows("base-k1", 9, 60.0)
        + _rows("base-k8", 9, 8.0)
        + _rows("base-k16", 6, 4.0)
        + _rows("base-k64", 3, 1.5)
        + _rows("base-k3", 7, 20.0)  # beaten by base-k8 in both: not on the frontier
        + _rows("sv-self", 9, 3.0)
        + _rows("sv-self-tau0.3", 5, 2.0)
        + _rows("sv-gate", 8, 4.0)
    )
    avg = _averages(rows, (1.373, 0.081))
    line = open_loop_frontier(avg)
    assert line == [(1.5, 0.3), (4.0, 0.6), (8.0, 0.9)]  # base-k1 adds calls without success
    assert frontier_margin(line, 4.0, 0.8) == pytest.approx(0.2)
    assert frontier_margin(line, 6.0, 0.75) == pytest.approx(0.0)  # halfway between 0.6 and 0.9
    assert frontier_margin(line, 1.0, 0.2) == pytest.approx(-0.1)  # left of the line: its first point
    assert frontier_margin([], 1.0, 0.2) is None
    path = frontier(rows, tmp_path / "f.png", "test")
    assert path is not None and path.stat().st_size > 10_000
    assert frontier([r for r in rows if not r["method"].startswith("base")], tmp_path / "g.png", "t") is None


def test_backoff_doubles_the_gap_after_quick_replans_and_resets_when_a_chunk_outlives_it() -> None:
    # the gate wants a replan at every check up to step 20, then never again until step 40
    env = StepEnv(length=45)
    planner = ScriptedPlanner()
    gate = ScriptedGate(high_at=set(range(21)) | {40})
    config = EdgeConfig(policy="sv", tau=0.2, replan_backoff=8)
    stats = EdgeRuntime(env, planner, gate, config).run_episode(seed=0)
    # replans at ages 1, 2, 4, 8, 8 (steps 1, 3, 7, 15, 23 is past 20: 15 + 8 = 23 is not flagged), then the
    # chunk of step 15 lives on; at step 40 (age 25 > gap 8) a replan is made and resets the gap
    assert planner.seen_steps == [0, 1, 3, 7, 15, 40]
    assert stats.replans == 5
    checked = [s for s, _, _ in gate.seen]
    assert 2 not in checked and 4 not in checked and 8 not in checked  # too young for the gap at the time
    assert (
        EdgeRuntime(
            StepEnv(length=45),
            ScriptedPlanner(),
            ScriptedGate(high_at=set(range(21))),
            EdgeConfig(policy="sv", tau=0.2),
        )
        .run_episode(seed=0)
        .replans
        == 20
    )  # without it: every step
    assert method_named("sv-gate-miss0.2-backoff8").edge_config(5.0).replan_backoff == 8


def test_rollouts_refuse_seeds_outside_the_training_ranges_and_a_correction_without_a_gate(tmp_path: Path) -> None:
    from svvla.train.rollouts import RolloutConfig

    with pytest.raises(ValueError, match="training rollouts"):
        RolloutConfig(tmp_path, tmp_path, first_seed=10_000)
    with pytest.raises(ValueError, match="needs a gate"):
        RolloutConfig(tmp_path, tmp_path, gate_correct=True)
    assert RolloutConfig(tmp_path, tmp_path, gate=tmp_path, gate_correct=True).gate_correct


def test_a_gate_learns_from_one_planners_rollouts(tmp_path: Path) -> None:
    from svvla.train.rollouts import ROLLOUT_FILE, rollouts_planner

    for name, weights in (("a", "1" * 16), ("b", "1" * 16), ("c", "2" * 16)):
        (tmp_path / name).mkdir()
        meta = {"suite": "spatial", "planner_identity": {"model": "oft", "weights": weights}}
        (tmp_path / name / ROLLOUT_FILE).write_text(json.dumps(meta))
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / ROLLOUT_FILE).write_text(json.dumps({"suite": "spatial"}))
    assert rollouts_planner([tmp_path / "a", tmp_path / "b"]) == {"model": "oft", "weights": "1" * 16}
    assert rollouts_planner([tmp_path / "a", tmp_path / "old"]) is None  # a folder from before the record
    with pytest.raises(ValueError, match="different planners"):
        rollouts_planner([tmp_path / "a", tmp_path / "c"])


def test_a_gate_widened_to_larger_frames_computes_what_it_did_on_the_frames_averaged_down() -> None:
    import torch
    from svvla.train.gate import widened_patches

    torch.manual_seed(0)
    small = GateModel(TINY_GATE).eval()
    big_cfg = TINY_GATE.model_copy(update={"image_size": TINY_GATE.image_size * 2, "patch": TINY_GATE.patch * 2})
    big = GateModel(big_cfg).eval()
    big.load_state_dict(widened_patches(small.state_dict(), TINY_GATE, big_cfg))
    size = big_cfg.image_size
    images = {cam: torch.rand(3, 3, size, size) for cam in TINY_GATE.cameras}  # small averages these down itself
    context = torch.randn(3, TINY_GATE.context_dim)
    args = (torch.randn(3, 8), context, torch.rand(3, 28) * 2 - 1, torch.tensor([0, 5, 9]))
    with torch.no_grad():
        a, b = small(images, *args), big(images, *args)
    assert torch.allclose(a[0], b[0], atol=1e-4) and torch.allclose(a[1], b[1], atol=1e-4)
    detail = {cam: img.clone() for cam, img in images.items()}
    for img in detail.values():  # a change within each 2x2 block: invisible averaged down, seen by the wider patches
        img[..., 0::2, :] += 0.2
        img[..., 1::2, :] -= 0.2
    with torch.no_grad():
        assert torch.allclose(small(detail, *args)[0], a[0], atol=1e-4)
        big.encoders[TINY_GATE.cameras[0]].patch.weight.data[:, :, 0::2, :] *= 2  # once fine-tuned, the detail counts
        assert not torch.allclose(big(detail, *args)[0], a[0], atol=1e-3)


def test_widening_refuses_any_other_difference_in_architecture() -> None:
    import torch
    from svvla.train.gate import widened_patches

    state = GateModel(TINY_GATE).state_dict()
    changes = (
        {"dim": TINY_GATE.dim * 2},
        {"image_size": TINY_GATE.image_size * 2},
        {"correct": not TINY_GATE.correct},
        {"taus": TINY_GATE.taus[:-1]},  # a head fewer
    )
    for change in changes:
        with pytest.raises(ValueError, match="another gate architecture"):
            widened_patches(state, TINY_GATE, TINY_GATE.model_copy(update=change))
    renamed = TINY_GATE.model_copy(update={"taus": tuple(t / 2 for t in TINY_GATE.taus)})  # heads' labels only
    assert all(
        torch.equal(a, b)
        for a, b in zip(widened_patches(state, TINY_GATE, renamed).values(), state.values(), strict=True)
    )


class _ShiftPlanner(ScriptedPlanner):
    """Every chunk holds one action; `shift` moves its dimension 0 by that much from the last chunk's (0: each
    fresh plan agrees with the chunk it replaces, a replan that was not needed)."""

    def __init__(self, shift: float) -> None:
        super().__init__()
        self.shift = shift

    def plan(self, obs: Any, *, timeout: float | None = None) -> Any:
        plan = super().plan(obs, timeout=timeout)
        plan.actions[:] = 0.0
        plan.actions[:, 0] = self.shift * (self.calls % 2)  # alternates: each fresh a_0 is `shift` from the last
        return plan


@pytest.mark.parametrize(
    ("shift", "settings", "replans_at"),
    [
        # the age rule alone (the fresh plans make no difference): the replan at 10 drops a chunk older than the
        # gap (1), then quick ones at ages 1, 2, 4, 8
        (0.0, {}, [10, 11, 13, 17, 25]),
        # each fresh plan agrees with the chunk it replaces: the replan at 10 was a false alarm, so the gap doubles
        # to 2 although the chunk was old, and the ladder starts a rung higher
        (0.0, {"confirm_tau": 0.05}, [10, 12, 16, 24]),
        # each fresh plan confirms its replan (E*_t = 1 / 14 > 0.05): the age rule stands
        (1.0, {"confirm_tau": 0.05}, [10, 11, 13, 17, 25]),
    ],
)
def test_a_replans_own_plan_says_whether_it_was_needed_and_moves_the_backoff(
    shift: float, settings: dict[str, Any], replans_at: list[int]
) -> None:
    planner = _ShiftPlanner(shift)
    config = EdgeConfig(policy="sv", tau=0.2, replan_backoff=8, **settings)
    stats = EdgeRuntime(StepEnv(length=40), planner, ScriptedGate(high_at=set(range(10, 31))), config).run_episode(0)
    assert stats.replan_steps == replans_at and planner.seen_steps == [0, *replans_at]
    assert stats.replan_needs == pytest.approx([shift / 14] * len(replans_at))  # every replan's E*_t, recorded


class _GripperFlipPlanner(_ShiftPlanner):
    """`_ShiftPlanner` whose fresh plans also open and close the gripper in turn (each replaced a_t's gripper
    command is the opposite of the next plan's a_0): a difference an arm gate leaves to its correction head."""

    def plan(self, obs: Any, *, timeout: float | None = None) -> Any:
        plan = super().plan(obs, timeout=timeout)
        plan.actions[:, 6] = 1.0 if self.calls % 2 else -1.0
        return plan


@pytest.mark.parametrize(
    ("measure", "shift", "needs", "replans_at"),
    [
        # the whole action: each gripper flip alone is 2 / 14 over confirm_tau, so every replan is confirmed
        ("action", 0.0, 2 / 14, [10, 11, 13, 17, 25]),
        # the arm alone: the same replans agree with their chunks on the arm, false alarms that double the gap
        ("arm", 0.0, 0.0, [10, 12, 16, 24]),
        # the arm moving 0.9 on one of six dimensions (0.9 / 12 > 0.05) is confirmed however the gripper goes
        ("arm", 0.9, 0.9 / 12, [10, 11, 13, 17, 25]),
    ],
)
def test_an_arm_gates_replans_measure_their_own_need_without_the_gripper(
    measure: str, shift: float, needs: float, replans_at: list[int]
) -> None:
    planner = _GripperFlipPlanner(shift)
    config = EdgeConfig(policy="sv", tau=0.2, replan_backoff=8, confirm_tau=0.05)
    gate = ScriptedGate(high_at=set(range(10, 31)), measure=measure)
    stats = EdgeRuntime(StepEnv(length=40), planner, gate, config).run_episode(0)
    assert stats.replan_steps == replans_at
    assert stats.replan_needs == pytest.approx([needs] * len(replans_at))


def test_an_arm_label_leaves_the_gripper_out_of_each_states_need() -> None:
    from svvla.train.gate import arm_deviation

    chunk = np.zeros((2, 4, 7), np.float32)
    chunk[:, :, 6] = 1.0  # the stale chunks keep the gripper closed
    chunk[1, 2, :3] = (0.3, -0.3, 0.6)  # the second state's a_2 moves the arm
    fresh = np.zeros((2, 7), np.float32)
    fresh[:, 6] = -1.0  # both fresh plans open it
    data = {"chunk": chunk, "index": np.array([1, 2]), "fresh": fresh}
    assert arm_deviation(data).tolist() == pytest.approx([0.0, 1.2 / 12])  # the stale E*_t: 2/14 and 3.2/14


def test_confirming_replans_needs_a_backoff_and_names_its_method() -> None:
    with pytest.raises(ValueError, match="confirm_tau"):
        EdgeConfig(policy="sv", confirm_tau=0.1)  # nothing to move without a backoff
    config = method_named("sv-gate-correct-tau0.1-confirm0.05").edge_config(5.0)
    assert (config.confirm_tau, config.replan_backoff) == (0.05, 16)
