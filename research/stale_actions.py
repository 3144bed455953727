"""What does moving on a rejected chunk cost? An oracle of real-time chunking after a deviation.

In real time a deviation replan takes the planner's latency (the paper's 1.373 s: 27 steps at 20 Hz). A robot
that keeps moving meanwhile runs on with the chunk the check has just rejected. This probe gives such a robot
the best late chunk there could be: the edge runs its method as usual (paused, through a real planner server),
but a deviation replan keeps the rejected chunk running (unchecked; corrected, with a correcting gate) for
`--delays` D more actions, and then gets a plan made from the observation of that moment at once, as if the
planner had known where those D actions would leave the robot (what a planner that plans the rest of a chunk
given the actions being executed could at best deliver). A chunk used up meanwhile holds the robot still until
then. D 0 is the method itself. With `--estimate` the robot executes the correcting gate's estimate of a fresh
plan's action at every waiting step instead (the verifier's correction alone, as the edge's policy). Writes one
results row per episode (with `delay`) and prints success, planner calls and steps per D, successes apart.

    python research/stale_actions.py --method sv-gate-correct-tau0.1-confirm0.2 --delays 0 13 27 \\
        --first-seed 21410 --episodes 20 --out runs/stale [--dynamic] [--estimate]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from svvla.client import PlannerClient
from svvla.client.checkers import load_checker
from svvla.client.local_planner import LocalPlanner
from svvla.client.runtime import EdgeRuntime, Episode
from svvla.evaluation.methods import method_named
from svvla.sim.simulators import make_environment


class DelayedReplan(EdgeRuntime):
    """`EdgeRuntime` whose deviation replans take effect `delay` actions late, with a plan made then."""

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
            fresh = self._gate_assess(ep)[1] if self.config.gate_correct else None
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="sv-gate-correct-tau0.1-confirm0.2")
    ap.add_argument("--delays", type=int, nargs="+", default=[0, 13, 27])
    ap.add_argument("--suites", nargs="+", default=["spatial", "object", "goal"])
    ap.add_argument("--first-seed", type=int, default=21410)
    ap.add_argument("--episodes", type=int, default=20, help="per suite and delay")
    ap.add_argument("--dynamic", action="store_true")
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
                    runtime = DelayedReplan(env, client, checker, edge, info, delay=delay, estimate=args.estimate)
                    for seed in range(args.first_seed, args.first_seed + args.episodes):
                        stats = runtime.run_episode(seed)
                        row = {"suite": suite, "delay": delay, **stats.to_json(), "seed": seed}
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
    print(f"{args.method}, {scene} scenes, seeds {args.first_seed}-{args.first_seed + args.episodes - 1} per suite")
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
