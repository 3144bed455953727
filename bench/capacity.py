"""Capacity model: robots per planner server, and what a fleet of robots needs, from named inputs.

Measured here, by this command: the `oft` forward pass at batch 1 and at `--batch` (one torch
thread), and the encoded sizes of a real plan request and reply. Taken from the paper (Tables 2-3):
a 7B VLA call of 1.373 s and each method's executed steps per planner call. Assumed, and labelled
so: how much a GPU's batch-`B` pass costs relative to batch 1 (`--gpu-batch-factor`, default 1.0
and 2.0; measure it on the GPU with `bench/batching.py`).

Model (checked against `bench/loadgen.py`, see docs/capacity.md): a robot at control rate f that
executes s steps per chunk asks lambda = f / s chunks per second; a server whose batch-B pass takes
L(B) serves at most mu = B / L(B) plans per second; at utilisation rho the planner serves
N = rho * mu / lambda robots. A request waits up to one pass in progress plus its own, about
2 L(B) near saturation; with asynchronous prefetch the robot does not stall if that is under s / f.

    python bench/capacity.py [--robots 1000] [--sites 10] [--rho 0.8] [--batch 8]
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np

PAPER_PLAN_S = 1.373  # per macro-planner call, paper Table 2
CONTROL_HZ = 20.0  # LIBERO's control rate, and this project's simulator's
# executed steps per planner call: BASE horizons by definition; SV-VLA from the paper
METHODS = {
    "base-k8": 8.0,
    "sv (paper, all suites: 116 steps / 6.7 calls)": 14.5 * 8 / 6.7,
    "sv (paper Table 3, spatial)": 37.2,
    "base-k64": 64.0,
}


def measure_oft(batch: int, repeats: int = 10) -> tuple[float, float, int, int]:
    """(L(1) s, L(batch) s, request bytes, reply bytes) for the CPU-sized `oft` on one thread."""
    import torch
    from svvla.protocol import Observation, Plan, PlanRequest, ServerTiming, encode
    from svvla.server.oft import OFTPlanner

    torch.set_num_threads(1)
    planner = OFTPlanner.fresh(None, seed=0)
    rng = np.random.default_rng(0)
    obs = Observation(
        images={c: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8) for c in ("agentview", "wrist")},
        proprio=rng.standard_normal(8).astype(np.float32),
        instruction="put the red cube on the white plate",
    )

    def timed(n: int) -> float:
        planner.plan([obs] * n)
        t0 = time.perf_counter()
        for _ in range(repeats):
            out = planner.plan([obs] * n)
        return (time.perf_counter() - t0) / repeats, out

    l1, out = timed(1)
    lb, _ = timed(batch)
    request = encode(PlanRequest(request_id="r" * 16, observation=obs, timeout_ms=2000.0))
    reply = encode(
        Plan(
            request_id="r" * 16,
            server_id="s" * 16,
            model="oft",
            actions=out.actions[0],
            context=out.contexts[0],
            server_timing=ServerTiming(queue_ms=1.0, inference_ms=1.0, batch_size=batch),
        )
    )
    return l1, lb, len(request), len(reply)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, default=1000, help="fleet size")
    parser.add_argument("--sites", type=int, default=10, help="sites the fleet is spread over")
    parser.add_argument("--rho", type=float, default=0.8, help="planner utilisation to plan for")
    parser.add_argument("--batch", type=int, default=8, help="server max batch")
    parser.add_argument("--gpu-batch-factor", type=float, nargs="+", default=[1.0, 2.0], help="assumed L(B)/L(1)")
    args = parser.parse_args()

    l1, lb, req_bytes, rep_bytes = measure_oft(args.batch)
    profiles = [(f"oft on this CPU (measured: L(1) {l1 * 1e3:.1f} ms, L({args.batch}) {lb * 1e3:.1f} ms)", lb)]
    for c in args.gpu_batch_factor:
        label = f"7B VLA on a GPU (paper L(1) 1.373 s; assumed L({args.batch}) = {c:g} x L(1))"
        profiles.append((label, c * PAPER_PLAN_S))

    print(f"inputs: control {CONTROL_HZ:g} Hz, batch {args.batch}, utilisation {args.rho:g}, "
          f"request {req_bytes / 1e3:.1f} kB, reply {rep_bytes / 1e3:.1f} kB (encoded, measured)\n")  # fmt: skip
    print("| planner | method | steps/call | chunks/s per robot | plans/s per server | robots per server "
          f"| servers for {args.robots} | wait ~2L(B) vs chunk time |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for name, pass_s in profiles:
        mu = args.batch / pass_s
        for method, steps in METHODS.items():
            lam = CONTROL_HZ / steps
            per_server = args.rho * mu / lam
            servers = math.ceil(args.robots / per_server)
            chunk_s = steps / CONTROL_HZ
            verdict = "no stall" if 2 * pass_s <= chunk_s else "stalls"
            print(
                f"| {name} | {method} | {steps:.1f} | {lam:.2f} | {mu:.1f} | {per_server:.1f} | {servers} "
                f"| {2 * pass_s:.2f} s vs {chunk_s:.2f} s: {verdict} |"
            )
    per_site = args.robots / args.sites
    print(f"\nlinks, {args.robots} robots over {args.sites} sites ({per_site:.0f} robots per site), per method:")
    for method, steps in METHODS.items():
        lam = CONTROL_HZ / steps
        up = per_site * lam * req_bytes * 8 / 1e6
        down = per_site * lam * rep_bytes * 8 / 1e6
        print(f"- {method}: {per_site * lam:.0f} requests/s per site, {up:.0f} Mbit/s up, {down:.1f} Mbit/s down")
    return 0


if __name__ == "__main__":
    sys.exit(main())
