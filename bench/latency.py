"""Per-step costs on this machine, side by side in one run: verifier step, replan-gate step and planner
call, and the environment's control step (physics + both 128x128 renders).

    python bench/latency.py [--n 300]

Prints p50/p99 of each and the planner/verifier ratio; all on one torch thread, as the edge runs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable

import numpy as np


def timed(fn: Callable[[], object], n: int, warmup: int = 10) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1000.0)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch
    from svvla.client.gate import GateConfig, GateModel, TorchGate
    from svvla.client.verifier import TorchVerifier, VerifierConfig
    from svvla.protocol import Observation
    from svvla.server.oft import OFTPlanner
    from svvla.sim.env import TabletopEnv

    torch.set_num_threads(1)
    env = TabletopEnv()
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    planner = OFTPlanner.fresh(seed=0)
    cfg = VerifierConfig(context_dim=planner.spec().context_dim)
    verifier = TorchVerifier.fresh(cfg)
    torch.manual_seed(0)
    shipped = GateConfig(image_size=64, patch=8, context_dim=cfg.context_dim, correct=True)  # the shipped gate's
    gate = TorchGate(GateModel(shipped))
    observation = Observation(images=obs["images"], proprio=obs["proprio"], instruction=obs["instruction"])
    context = planner.plan([observation]).contexts[0]
    image = obs["images"]["agentview"]
    chunk = np.clip(planner.plan([observation]).actions[0], -1, 1)

    def env_step() -> None:
        env.step(rng.uniform(-0.3, 0.3, 7))

    in_loop: list[float] = []

    def control_step() -> None:  # what the edge does each step: step + render, then verify
        env_step()
        t0 = time.perf_counter()
        verifier.reference_action(obs["images"]["agentview"], context)
        in_loop.append((time.perf_counter() - t0) * 1000.0)

    results: dict[str, list[float]] = {}
    for _ in range(3):  # interleave in rounds so noise spreads over all of them
        results.setdefault("verifier_ms", []).extend(
            timed(lambda: verifier.reference_action(image, context), args.n // 3)
        )
        results.setdefault("gate_ms", []).extend(
            timed(lambda: gate.replan_probability(obs, context, chunk, 5, 0.2), args.n // 3)
        )
        results.setdefault("planner_ms", []).extend(timed(lambda: planner.plan([observation]), max(args.n // 30, 5)))
        results.setdefault("env_step_ms", []).extend(timed(env_step, args.n // 3))
        timed(control_step, args.n // 3, warmup=0)
    results["verifier_in_loop_ms"] = in_loop
    env.close()
    stats = {
        k: {"p50": round(float(np.percentile(v, 50)), 3), "p99": round(float(np.percentile(v, 99)), 3), "n": len(v)}
        for k, v in results.items()
    }
    ratio = stats["planner_ms"]["p50"] / stats["verifier_ms"]["p50"]
    gate_ratio = stats["gate_ms"]["p50"] / stats["verifier_ms"]["p50"]
    params = {
        "verifier": sum(p.numel() for p in verifier.model.parameters()),
        "gate": sum(p.numel() for p in gate.model.parameters()),
        "planner": sum(p.numel() for p in planner.model.parameters()),
    }
    if args.json:
        out = {**stats, "planner_over_verifier_p50": round(ratio, 2), "gate_over_verifier_p50": round(gate_ratio, 2)}
        print(json.dumps({**out, "parameters": params}))
        return 0
    for k, v in stats.items():
        print(f"{k:12s} p50 {v['p50']:8.3f} ms   p99 {v['p99']:8.3f} ms   (n={v['n']})")
    print(
        f"planner / verifier (p50): {ratio:.1f}x   gate / verifier (p50): {gate_ratio:.2f}x   parameters: "
        f"verifier {params['verifier']:,}, gate {params['gate']:,}, planner {params['planner']:,}"
    )
    print("verifier_ms: back to back (warm caches); verifier_in_loop_ms: right after an env step, as in the")
    print("control loop, where this VM's caches and clocks are cold again.")
    print("Goals: verifier <= 2 ms; gate (two cameras) <= 5 ms; env step <= 10 ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
