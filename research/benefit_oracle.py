"""Would a trigger that knew what a replan buys pay? A bound, in-process: the planner drives and, at every
step, a fresh plan and the scripted expert's clean course are computed (neither counts as a call); the chunk
is replanned where a replan's benefit over the next H actions (`svvla.train.gate.replan_benefit`) exceeds
tau, or, with `--rule estar`, where the fresh plan's first action deviates by more than tau (`sv-self`'s rule).
No correction, no backoff. Prints success and planner calls per rule and tau, successes and failures apart.

    python research/benefit_oracle.py --planner checkpoints/planner --first-seed 20600 --episodes 20 \\
        --rule benefit --taus 0.3 0.6 1.0 [--dynamic]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from svvla.client.deviation import deviation, normalize_action
from svvla.protocol import Observation
from svvla.server.oft import OFTPlanner
from svvla.sim.branch import expert_continuation
from svvla.sim.env import TabletopEnv
from svvla.sim.expert import ExpertConfig, ScriptedExpert
from svvla.train.gate import replan_benefit


def episode(env: TabletopEnv, planner: OFTPlanner, seed: int, rule: str, tau: float, horizon: int) -> tuple[bool, int]:
    """(success, planner calls) of one episode under the oracle trigger."""
    low, high = np.asarray(planner.norm.action_low, np.float64), np.asarray(planner.norm.action_high, np.float64)
    obs, _ = env.reset(seed=seed)
    expert = ScriptedExpert(env, ExpertConfig(), np.random.default_rng(seed))
    chunk = chunk_norm = None
    idx = calls = 0
    while True:
        label = expert.act()  # every step, so its phase follows the real state
        fresh = planner.plan([Observation(**obs)]).actions[0]
        fresh_norm = normalize_action(fresh, low, high)
        if chunk is not None and chunk_norm is not None and idx < len(chunk):
            if rule == "estar":
                replan = deviation(fresh_norm[0], chunk[idx], low, high) > tau
            else:
                course = normalize_action(expert_continuation(env, expert, label, horizon), low, high)
                state = {
                    "chunk": chunk_norm[None],
                    "index": np.array([idx]),
                    "fresh_chunk": fresh_norm[None, :horizon],
                    "expert_chunk": course[None],
                }
                replan = replan_benefit(state, horizon)[0] > tau
            if replan:
                chunk = None
        if chunk is None or idx >= len(chunk):
            chunk, chunk_norm, idx = fresh, fresh_norm, 0
            calls += 1
        obs, _, terminated, truncated, info = env.step(chunk[idx])
        idx += 1
        if terminated or truncated:
            return bool(info.get("success", terminated)), calls


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planner", type=Path, required=True)
    parser.add_argument("--suites", default="spatial,object,goal")
    parser.add_argument("--first-seed", type=int, default=20600)
    parser.add_argument("--episodes", type=int, default=20, help="per suite")
    parser.add_argument("--dynamic", action="store_true")
    parser.add_argument("--rule", choices=("benefit", "estar"), default="benefit")
    parser.add_argument("--taus", type=float, nargs="+", default=[0.6])
    parser.add_argument("--horizon", type=int, default=8, help="with --rule benefit: actions ahead it compares")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    planner = OFTPlanner.load(args.planner)
    for tau in args.taus:
        wins: list[int] = []
        fails: list[int] = []
        start = time.perf_counter()
        for suite in args.suites.split(","):
            env = TabletopEnv(suite, dynamic=args.dynamic)
            try:
                for seed in range(args.first_seed, args.first_seed + args.episodes):
                    ok, calls = episode(env, planner, seed, args.rule, tau, args.horizon)
                    (wins if ok else fails).append(calls)
            finally:
                env.close()
        n = len(wins) + len(fails)
        print(
            f"{'dynamic' if args.dynamic else 'static'} {args.rule} tau {tau:g}: {len(wins)}/{n} succeeded "
            f"({len(wins) / n:.1%}), {np.mean(wins + fails):.2f} calls per episode, "
            f"{np.mean(wins) if wins else float('nan'):.2f} in successes, "
            f"{np.mean(fails) if fails else float('nan'):.2f} in failures ({time.perf_counter() - start:.0f} s)",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
