"""What does moving while a replan computes cost? Two oracles of real-time chunking, paused.

In real time a plan takes the planner's latency (the paper's 1.373 s: 27 steps at 20 Hz), and a robot that keeps
moving meanwhile runs on with the chunk it holds. The edge runs its method as usual (paused, through a real planner
server), with one of two changes (`--mode`); D 0 is the method itself:

- `late`: a deviation replan keeps the rejected chunk running (unchecked; corrected, with a correcting gate) for D
  more actions, and then gets a plan made from the observation of that moment at once, as if the planner had known
  where those D actions would leave the robot: the best late chunk there could be (what a planner that plans the
  rest of a chunk given the actions being executed could at best deliver). A chunk used up meanwhile holds the robot
  still until then. With `--estimate` the robot executes the correcting gate's estimate of a fresh plan's action at
  every waiting step instead (the verifier's correction alone, as the edge's policy).
- `early`: every plan after the first was asked D actions before it was needed, from the observation then, while
  the chunk held ran on unrejected, and starts at the index of the actions executed since: a trigger that foresaw
  each replan (and each chunk's end) by the latency, with the latency hidden.

Writes one results row per episode (with `delay` and `mode`) and prints success, planner calls and steps per D,
successes apart.

    python research/stale_actions.py --method sv-gate-correct-tau0.1-confirm0.2 --delays 0 13 27 \\
        --first-seed 21410 --episodes 20 --out runs/stale [--dynamic] [--estimate | --mode early]
"""

from __future__ import annotations

import argparse
import json
import time
from collections import deque
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np
from svvla.client import PlannerClient
from svvla.client.checkers import load_checker
from svvla.client.errors import PlannerException
from svvla.client.local_planner import LocalPlanner
from svvla.client.runtime import EdgeRuntime, Episode, _Request
from svvla.evaluation.methods import method_named
from svvla.sim.simulators import make_environment


class DelayedReplan(EdgeRuntime):
    """`EdgeRuntime` whose deviation replans take effect `delay` actions late, with a plan made then (it overrides
    the loop's own steps, so it follows them)."""

    def __init__(self, *args: Any, delay: int, estimate: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.delay = delay
        self.estimate = estimate  # while waiting, execute the gate's estimate of a fresh plan's action every step
        self._due: int | None = None  # the step the replan asked for takes effect

    def start_episode(self, seed: int) -> Episode:
        self._due = None
        return super().start_episode(seed)

    def _check(self, ep: Episode) -> tuple[np.ndarray | None, str | None]:
        if self._due is not None:  # the replan is "computing": run on, unchecked (corrected)
            checker = self._checker()
            fresh = checker.action(self._step(ep)) if checker.corrects else None
            if self.estimate and fresh is not None:
                ep.stats.corrections += 1
                return self.to_action(fresh), None
            return self._corrected(ep, fresh), None
        chunk, context, idx = ep.chunk, ep.context, ep.idx
        override, reason = super()._check(ep)
        if reason == "deviation" and self.delay > 0:  # keep the rejected chunk; the plan comes later
            ep.chunk, ep.context, ep.idx = chunk, context, idx
            self._due = ep.t + self.delay
            return override, None
        return override, reason

    def _ask(self, ep: Episode, reason: str | None) -> None:
        if self._due is not None:
            if ep.t < self._due:
                return  # (a chunk used up meanwhile: hold still until the plan comes)
            self._due, reason = None, "deviation"
        super()._ask(ep, reason)


class EarlyReplan(EdgeRuntime):
    """`EdgeRuntime` whose every plan after the first was asked `delay` actions earlier: from the observation then,
    while the chunk held ran on, and started at the index of the actions executed since (a prefetch, or a trigger
    that foresaw the replan by the planner's latency, with the plan's latency hidden)."""

    def __init__(self, *args: Any, delay: int, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.delay = delay
        self._history: deque[tuple[Any, int, int]] = deque(maxlen=delay + 1)  # (observation, step, moves)
        self._now: np.ndarray | None = None  # the action an early plan runs now, while it is received

    def start_episode(self, seed: int) -> Episode:
        self._history.clear()
        return super().start_episode(seed)

    def _ask(self, ep: Episode, reason: str | None) -> None:
        self._history.append((ep.obs, ep.t, ep.moves))
        asks = ep.pending is None and (ep.chunk is None or reason == "deviation")
        if not asks or not self.delay or ep.stats.planner_calls == 0 or len(self._history) <= self.delay:
            super()._ask(ep, reason)
            return
        obs, step, moves = self._history[0]  # what the robot saw `delay` steps ago
        future: Future = Future()
        try:
            plan = self.planner.plan(obs, timeout=self.config.plan_timeout)
            future.set_result(plan)
            # a deviation replan's own verdict (`confirm_tau`) compares the action the late chunk runs now, not
            # its first one (planned for `delay` steps ago), with the a_t it replaced
            self._now = plan.actions[min(ep.moves - moves, len(plan.actions) - 1)]
        except PlannerException as exc:
            future.set_exception(exc)
        ep.pending = _Request(future, step, moves, None, reason or "exhausted", time.perf_counter())
        self._receive(ep)  # starts at the index of the actions executed since that observation
        self._now = None

    def _confirm(self, ep: Episode, fresh_first: np.ndarray) -> None:
        super()._confirm(ep, fresh_first if self._now is None else self._now)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="sv-gate-correct-tau0.1-confirm0.2")
    ap.add_argument("--delays", type=int, nargs="+", default=[0, 13, 27])
    ap.add_argument("--suites", nargs="+", default=["spatial", "object", "goal"])
    ap.add_argument("--first-seed", type=int, default=21410)
    ap.add_argument("--episodes", type=int, default=20, help="per suite and delay")
    ap.add_argument("--dynamic", action="store_true")
    ap.add_argument(
        "--mode",
        choices=("late", "early"),
        default="late",
        help="late: the rejected chunk runs on D actions, then a plan of that moment; early: every plan after the "
        "first was asked D actions before it was needed, from the observation then",
    )
    ap.add_argument(
        "--estimate",
        action="store_true",
        help="while a replan waits, execute the correcting gate's estimate of a fresh plan's action at every step "
        "(the verifier's correction alone), not the chunk's action corrected only past the method's deadband",
    )
    ap.add_argument("--planner", type=Path, default=None, help="checkpoint folder (default: the shipped planner)")
    ap.add_argument("--gate", type=Path, default=None, help="checker folder (default: the method's shipped one)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    if args.estimate and args.mode == "early":
        ap.error("--estimate is what a late plan's wait executes: it belongs to --mode late")

    import torch

    torch.set_num_threads(1)
    method = method_named(args.method)
    edge = method.edge_config(plan_timeout=60.0)
    server = LocalPlanner(["--checkpoint", str(args.planner)] if args.planner else []).start()
    client = PlannerClient(connect=[server.endpoint], server_id=server.server_id, timeout=60.0)
    try:
        client.wait_for_server(timeout=120.0)
        info = client.info()
        checker, what = load_checker(args.gate, info.context_dim, method.verifier)
        print(f"planner {info.checkpoint}; checker {what}", flush=True)
        args.out.mkdir(parents=True, exist_ok=True)
        rows: list[dict[str, Any]] = []
        with open(args.out / "results.jsonl", "w") as f:
            for suite in args.suites:
                env = make_environment(suite, dynamic=args.dynamic)
                for delay in args.delays:
                    runtime = (
                        EarlyReplan(env, client, checker, edge, info, delay=delay)
                        if args.mode == "early"
                        else DelayedReplan(env, client, checker, edge, info, delay=delay, estimate=args.estimate)
                    )
                    for seed in range(args.first_seed, args.first_seed + args.episodes):
                        stats = runtime.run_episode(seed)
                        row = {"suite": suite, "delay": delay, "mode": args.mode, **stats.to_json(), "seed": seed}
                        rows.append(row)
                        f.write(json.dumps(row) + "\n")
                        f.flush()
                        outcome = "success" if stats.success else "failure"
                        print(
                            f"{suite} delay {delay} seed {seed}: {outcome}, {stats.steps} steps, "
                            f"{stats.planner_calls} calls",
                            flush=True,
                        )
                env.close()
    finally:
        client.close()
        server.stop()
    scene = "dynamic" if args.dynamic else "static"
    seeds = f"{args.first_seed}-{args.first_seed + args.episodes - 1}"
    print(f"{args.method}, {args.mode} plans, {scene} scenes, seeds {seeds} per suite")
    print("| delay | episodes | success | planner calls | of successes | steps | of successes |")
    print("|---|---|---|---|---|---|---|")
    for delay in args.delays:
        part = [r for r in rows if r["delay"] == delay]
        won = [r for r in part if r["success"]]
        calls = np.mean([r["planner_calls"] for r in part])
        steps = np.mean([r["steps"] for r in part])
        won_calls = f"{np.mean([r['planner_calls'] for r in won]):.2f}" if won else "—"
        won_steps = f"{np.mean([r['steps'] for r in won]):.1f}" if won else "—"
        rate = 100 * len(won) / len(part)
        print(f"| {delay} | {len(part)} | {rate:.1f}% | {calls:.2f} | {won_calls} | {steps:.1f} | {won_steps} |")


if __name__ == "__main__":
    main()
