"""Edge runtime logic with scripted planner, verifier and environment (small subclasses of the real interfaces)."""

from __future__ import annotations

import numpy as np
import pytest
from svvla.client.runtime import EdgeConfig, EdgeRuntime

from tests.fakes import ScriptedPlanner, ScriptedVerifier, StepEnv, code, tags


def test_a_chunk_younger_than_the_replan_gap_executes_the_verifier_action_instead_of_replanning() -> None:
    env = StepEnv(length=20)
    planner = ScriptedPlanner()
    verifier = ScriptedVerifier(deviate_at={2, 3, 9, 14})
    rt = EdgeRuntime(env, planner, verifier, EdgeConfig(policy="sv", tau=0.3, min_replan_gap=5))
    stats = rt.run_episode(seed=0)
    # steps 2 and 3 are indices 2, 3 of chunk 1 (younger than 5): the verifier's action, chunk 1 goes on;
    # step 9 (index 9) replans; step 14 is index 5 of chunk 2, old enough: replan again
    assert planner.seen_steps == [0, 9, 14]
    assert stats.replans == 2 and stats.fallbacks == 2 and stats.planner_calls == 3
    for step in (2, 3):
        assert np.allclose(env.executed[step][:6], 0.9) and env.executed[step][6] == 0.0
    kept = [tag for step, tag in enumerate(tags(env)) if step not in (2, 3)]
    expected = [(1, i) for i in (0, 1, 4, 5, 6, 7, 8)] + [(2, i) for i in range(5)] + [(3, i) for i in range(6)]
    assert kept == expected
    assert [e["step"] for e in rt.events if e["kind"] == "verifier_fallback"] == [2, 3]


class PlanSeeingVerifier(ScriptedVerifier):
    """ScriptedVerifier that declares it needs the planned action, and records what it is given."""

    uses_plan = True

    def __init__(self) -> None:
        super().__init__(deviate_at=set())
        self.planned: list[np.ndarray | None] = []

    def reference_action(self, image: np.ndarray, context: np.ndarray, planned: np.ndarray | None = None) -> np.ndarray:
        self.planned.append(planned)
        return super().reference_action(image, context, planned)


@pytest.mark.parametrize("uses_plan", [True, False])
def test_the_planned_action_reaches_only_a_verifier_that_uses_it(uses_plan: bool) -> None:
    env = StepEnv(length=10)
    verifier = PlanSeeingVerifier()
    verifier.uses_plan = uses_plan
    EdgeRuntime(env, ScriptedPlanner(), verifier, EdgeConfig(policy="sv", tau=0.3)).run_episode(seed=0)
    assert verifier.steps == list(range(1, 10))  # every step after the planning one, one chunk
    if uses_plan:  # normalised by the planner's bounds, which are [-1, 1] here: the action itself
        np.testing.assert_allclose([p[0] for p in verifier.planned], [code(1, i) for i in range(1, 10)], atol=1e-6)
        assert all(p[6] == 1.0 for p in verifier.planned)
    else:
        assert verifier.planned == [None] * 9


class GripperVerifier(ScriptedVerifier):
    """ScriptedVerifier whose reference gripper is -1 on even steps and +1 on odd ones."""

    def reference_action(self, image: np.ndarray, context: np.ndarray, planned: np.ndarray | None = None) -> np.ndarray:
        ref = super().reference_action(image, context, planned)
        ref[6] = 1.0 if int(image[0, 0, 0]) % 2 else -1.0
        return ref


@pytest.mark.parametrize("policy", ["open-loop", "sv"])
def test_verifier_gripper_commands_every_executed_action_and_leaves_e_t_to_the_arm(policy: str) -> None:
    env = StepEnv(length=12)
    planner = ScriptedPlanner()
    verifier = GripperVerifier(deviate_at={6})
    config = EdgeConfig(
        policy=policy, tau=0.3, execute_horizon=8 if policy == "open-loop" else None, verifier_gripper=True
    )
    stats = EdgeRuntime(env, planner, verifier, config).run_episode(seed=0)
    assert [a[6] for a in env.executed] == [1.0 if t % 2 else -1.0 for t in range(12)]
    if policy == "sv":
        # one call per step (check and gripper share it), and one more for the new chunk's F0 at the replan
        assert verifier.steps == [*range(7), *range(6, 12)] and stats.verifier_calls == 13
        # the plan's gripper (+1 on call 1) disagrees with the verifier's on half the steps, but only
        # the arm counts: the one replan is the arm's deviation at step 6
        assert stats.replans == 1 and planner.seen_steps == [0, 6]
        assert max(stats.deviations) > 0.3 and sorted(stats.deviations)[-2] < 0.05  # a gripper miss alone: 1/7
    else:
        assert verifier.steps == list(range(12)) and stats.verifier_calls == 12
        assert planner.seen_steps == [0, 8] and stats.replans == 0


def test_gripper_check_replans_on_a_gripper_disagreement_and_ignores_the_arm() -> None:
    env = StepEnv(length=6)
    planner = ScriptedPlanner()  # gripper +1 on odd calls, -1 on even ones
    verifier = GripperVerifier(deviate_at={1})  # an arm deviation at step 1, far beyond tau
    config = EdgeConfig(policy="sv", tau=0.3, gripper_check=True)
    stats = EdgeRuntime(env, planner, verifier, config).run_episode(seed=0)
    # step 1: grippers agree (+1, +1), the arm does not: accepted; from step 2 on the verifier's gripper
    # flips every step and each new chunk's gripper is the other one's: every check replans
    assert planner.seen_steps == [0, 2, 3, 4, 5] and stats.replans == 4
    assert stats.deviations == [0.0, 1.0, 1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="pick one"):
        EdgeConfig(gripper_check=True, verifier_gripper=True)


class BiasedVerifier(ScriptedVerifier):
    """ScriptedVerifier that also disagrees with every plan by 0.5 on dimensions 1-5, whatever the state."""

    def reference_action(self, image: np.ndarray, context: np.ndarray, planned: np.ndarray | None = None) -> np.ndarray:
        ref = super().reference_action(image, context, planned)
        ref[1:6] += 0.5
        return ref


@pytest.mark.parametrize("relative", [False, True])
def test_relative_check_subtracts_the_disagreement_a_fresh_chunk_starts_with(relative: bool) -> None:
    env = StepEnv(length=12)
    planner = ScriptedPlanner()
    verifier = BiasedVerifier(deviate_at=set(range(6, 12)))  # the scene changes at step 6 and stays changed
    config = EdgeConfig(policy="sv", tau=0.2, relative_check=relative)
    stats = EdgeRuntime(env, planner, verifier, config).run_episode(seed=0)
    if not relative:  # E_t = (5 x 0.5 + 1 (gripper)) / 14 = 0.25 > tau on every check: a plan every step
        assert planner.seen_steps == list(range(12)) and stats.verifier_calls == 11
    else:
        # only the change since the chunk's first action counts: the change at step 6 replans once, and
        # the chunk planned after it starts from the changed scene
        assert planner.seen_steps == [0, 6] and stats.replans == 1
        assert stats.verifier_calls == 11 + 2  # one more call per chunk, at its first action
        assert max(d for t, d in zip(stats.verify_steps, stats.deviations, strict=True) if t != 6) < 0.01
    with pytest.raises(ValueError, match="needs policy 'sv'"):
        EdgeConfig(policy="open-loop", relative_check=True)


def test_sv_accepts_then_replans_and_executes_the_new_chunk_first_action() -> None:
    env = StepEnv(length=20)
    planner = ScriptedPlanner()
    verifier = ScriptedVerifier(deviate_at={5, 9})
    # gripper of calls 1,3 is +1 and of 2 is -1: the verifier's reference gripper is 0, so E stays below tau
    rt = EdgeRuntime(env, planner, verifier, EdgeConfig(policy="sv", tau=0.3))
    stats = rt.run_episode(seed=0)
    expected = [(1, i) for i in range(5)] + [(2, i) for i in range(4)] + [(3, i) for i in range(11)]
    assert tags(env) == expected
    assert planner.seen_steps == [0, 5, 9]  # replans use the observation at the deviating step
    assert verifier.steps == list(range(1, 20))  # every step after the first, deviating ones included
    assert stats.planner_calls == 3 and stats.replans == 2 and stats.verifier_calls == 19
    assert verifier.contexts == [1.0] * 5 + [2.0] * 4 + [3.0] * 10  # F0 of the chunk being checked
    kinds = [(e["kind"], e["step"]) for e in rt.events if e["kind"] != "step_accepted"]
    assert kinds == [
        ("chunk_received", 0),
        ("deviation_replan", 5),
        ("chunk_received", 5),
        ("deviation_replan", 9),
        ("chunk_received", 9),
        ("episode_end", 20),
    ]
    accepted = [e for e in rt.events if e["kind"] == "step_accepted"]
    assert [e["step"] for e in accepted] == [1, 2, 3, 4, 6, 7, 8, *list(range(10, 20))]
    assert all(e["deviation"] <= 0.3 for e in accepted)
    assert stats.planner_ms == pytest.approx(3 * 2.5) and stats.transport_ms == pytest.approx(3 * 0.5)


def test_the_replan_budget_defers_deviation_replans_but_never_the_end_of_a_chunk() -> None:
    # every check deviates: without a budget, a replan at every step after the first
    unlimited = ScriptedPlanner()
    EdgeRuntime(
        StepEnv(length=30), unlimited, ScriptedVerifier(set(range(30))), EdgeConfig(policy="sv", tau=0.3)
    ).run_episode(0)
    assert unlimited.seen_steps == list(range(30))
    # a burst of 2, one more replan earned every 10 steps, chunks of 8: replans at 1 and 2 spend the burst
    # (the credit is 20 - 10 + 1 - 10 = 1 step at step 2); chunk 3 runs on to its end (a plan at 10, the
    # budget untouched), the credit reaches 10 at step 11; chunk 5 ends at 19, the credit is 10 again at 21
    env, planner = StepEnv(length=30), ScriptedPlanner()
    config = EdgeConfig(policy="sv", tau=0.3, chunk=8, replan_budget=2, budget_refill=10)
    rt = EdgeRuntime(env, planner, ScriptedVerifier(set(range(30))), config)
    stats = rt.run_episode(0)
    assert planner.seen_steps == [0, 1, 2, 10, 11, 19, 21, 29]
    assert stats.replans == 4 and stats.planner_calls == 8
    assert tags(env)[2:11] == [(3, i) for i in range(8)] + [(4, 0)]  # the deferred chunk ran on, in order
    deferred = [e["step"] for e in rt.events if e["kind"] == "replan_deferred"]
    assert deferred == [*range(3, 10), *range(12, 19), 20, *range(22, 29)] and stats.deferred == len(deferred)
    assert all(idx < 8 for _, idx in tags(env))  # never an action past the end of the chunk held


def test_sv_replans_when_the_chunk_runs_out_without_asking_the_verifier() -> None:
    env = StepEnv(length=10)
    planner = ScriptedPlanner()
    verifier = ScriptedVerifier(deviate_at=set())
    stats = EdgeRuntime(env, planner, verifier, EdgeConfig(policy="sv", tau=0.3, chunk=4)).run_episode(0)
    assert tags(env) == [(1, 0), (1, 1), (1, 2), (1, 3), (2, 0), (2, 1), (2, 2), (2, 3), (3, 0), (3, 1)]
    assert verifier.steps == [1, 2, 3, 5, 6, 7, 9]
    assert stats.planner_calls == 3 and stats.replans == 0


def test_sv_with_an_execution_horizon_replans_after_it_or_earlier_on_a_deviation() -> None:
    env = StepEnv(length=20)
    planner = ScriptedPlanner()
    verifier = ScriptedVerifier(deviate_at={11})
    rt = EdgeRuntime(env, planner, verifier, EdgeConfig(policy="sv", tau=0.3, execute_horizon=4))
    stats = rt.run_episode(seed=0)
    # chunks of 4 from steps 0, 4, 8; the deviation at 11 cuts the third one at 3 actions; then 11, 15, 19
    expected = [(1, i) for i in range(4)] + [(2, i) for i in range(4)] + [(3, i) for i in range(3)]
    expected += [(4, i) for i in range(4)] + [(5, i) for i in range(4)] + [(6, 0)]
    assert tags(env) == expected
    assert planner.seen_steps == [0, 4, 8, 11, 15, 19]
    assert stats.replans == 1  # running out of the horizon is no deviation
    assert verifier.steps == [t for t in range(20) if t not in (0, 4, 8, 15, 19)]  # not a fresh chunk's first action
    reasons = [e["reason"] for e in rt.events if e["kind"] == "chunk_received"]
    assert reasons == ["start", "exhausted", "exhausted", "deviation", "exhausted", "exhausted"]


@pytest.mark.parametrize(("horizon", "length", "calls"), [(8, 130, 17), (64, 130, 3), (8, 64, 8), (64, 64, 1)])
def test_open_loop_calls_the_planner_once_per_horizon(horizon: int, length: int, calls: int) -> None:
    env = StepEnv(length=length)
    planner = ScriptedPlanner()
    stats = EdgeRuntime(env, planner, None, EdgeConfig(policy="open-loop", execute_horizon=horizon)).run_episode(0)
    assert stats.planner_calls == calls and stats.verifier_calls == 0
    assert planner.seen_steps == list(range(0, length, horizon))
    assert tags(env) == [(t // horizon + 1, t % horizon) for t in range(length)]


def test_planner_fault_holds_still_keeping_the_gripper_then_resumes() -> None:
    env = StepEnv(length=12)
    planner = ScriptedPlanner(fail_calls=(2, 3))  # the replan at step 4 fails twice
    verifier = ScriptedVerifier(deviate_at={4})
    stats = EdgeRuntime(env, planner, verifier, EdgeConfig(policy="sv", tau=0.3)).run_episode(0)
    executed = env.executed
    assert tags(env)[:4] == [(1, 0), (1, 1), (1, 2), (1, 3)]
    for hold in executed[4:6]:  # two hold steps: no motion, gripper as the last executed action (+1)
        np.testing.assert_array_equal(hold, [0, 0, 0, 0, 0, 0, 1.0])
    assert tags(env)[6:] == [(2, i) for i in range(6)]
    assert planner.seen_steps == [0, 6]
    assert stats.hold_steps == 2 and stats.faults == 2 and stats.planner_calls == 2


def test_gives_up_after_too_many_faults_without_running_stale_actions() -> None:
    env = StepEnv(length=50)
    planner = ScriptedPlanner(fail_calls=tuple(range(2, 100)))
    stats = EdgeRuntime(
        env, planner, None, EdgeConfig(policy="open-loop", execute_horizon=8, max_consecutive_faults=5)
    ).run_episode(0)
    assert tags(env)[:8] == [(1, i) for i in range(8)]
    assert all(a[0] == 0 for a in env.executed[8:])  # nothing past the chunk's end was executed
    assert stats.aborted and stats.faults == 5
    assert stats.hold_steps == 4 and len(env.executed) == 8 + 4  # the fifth fault ends it instead of a hold


def test_config_is_validated() -> None:
    with pytest.raises(ValueError):
        EdgeConfig(tau=1.5)
    with pytest.raises(ValueError):
        EdgeConfig(execute_horizon=100)
    with pytest.raises(ValueError, match="needs a verifier"):
        EdgeRuntime(StepEnv(3), ScriptedPlanner(), None, EdgeConfig(policy="sv"))


def test_verifier_action_ablation_executes_the_verifiers_actions_and_replans_only_at_chunk_end() -> None:
    env = StepEnv(length=70)
    planner = ScriptedPlanner()
    verifier = ScriptedVerifier(deviate_at={5, 9})  # deviations do not matter here: nothing replans on them
    rt = EdgeRuntime(env, planner, verifier, EdgeConfig(policy="verifier-action"))
    stats = rt.run_episode(seed=0)
    assert planner.seen_steps == [0, 64] and stats.replans == 0
    assert tags(env)[0] == (1, 0) and tags(env)[64] == (2, 0)  # each chunk's first action is the planned one
    for t, action in enumerate(env.executed):
        if t in (0, 64):
            continue
        # bounds are [-1, 1], so the verifier's normalised reference is executed as is
        expected = np.full(7, 0.9 if t in (5, 9) else 0.0)
        expected[6] = 0.0
        np.testing.assert_allclose(action, expected, atol=1e-6, err_msg=f"step {t}")
    assert stats.verifier_calls == 68
    with pytest.raises(ValueError, match="needs a verifier"):
        EdgeRuntime(env, planner, None, EdgeConfig(policy="verifier-action"))


def test_verify_every_checks_only_every_nth_action_of_a_chunk() -> None:
    env = StepEnv(length=20)
    planner = ScriptedPlanner()
    verifier = ScriptedVerifier(deviate_at={5, 8})  # step 5 is index 5 (unchecked), step 8 is index 8 (checked)
    stats = EdgeRuntime(env, planner, verifier, EdgeConfig(policy="sv", tau=0.3, verify_every=4)).run_episode(0)
    assert verifier.steps == [4, 8, 12, 16]  # indices 4, 8 of chunk 1, then 4, 8 of chunk 2 (from step 8)
    assert tags(env) == [(1, i) for i in range(8)] + [(2, i) for i in range(12)]
    assert stats.verifier_calls == 4 and stats.replans == 1 and planner.seen_steps == [0, 8]
    with pytest.raises(ValueError, match="verify_every"):
        EdgeConfig(verify_every=0)
