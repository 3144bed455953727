"""Dynamic batching under load: 1, 2, 4, 8 concurrent edges against one planner server, batching
off (`--max-batch 1`) and on (`--max-batch 8 --max-wait-ms 3`), side by side in one run.

Every edge is its own process with its own Zenoh session, asking back to back (closed loop) with a
real-sized observation (two 128x128 images + proprio + instruction). Two planner profiles:

- `oft`: the CPU-sized model on one torch thread. Its cost grows with the batch (the CPU is
  arithmetic-bound), so batching can only win what the per-pass overhead was.
- `oft+pad`: the same model with every forward pass lasting at least `--pad-ms` (the server really
  sleeps it out), the cost shape of a large VLA on a GPU, which is bound by weight reads and costs
  about the same at batch 8 as at batch 1.

    python bench/batching.py [--seconds 5] [--pad-ms 100] [--edges 1,2,4,8] [--max-wait-ms 3] [--json]

Closed-loop edges fall into a convoy when the server never waits (`--max-wait-ms 0`): each reply
sends its edge's next request just after the next pass has started, so two edges alternate in
batches of one and each waits a whole pass; a wait of a few ms lets them meet in one pass.

Prints plans/s and p50/p99 latency per row, then per profile the ratio batching-on / batching-off at
the largest edge count: throughput (goal >= 3x at 8 edges) and p99 (goal <= 1x).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from typing import Any

import numpy as np
from svvla.client.local_planner import LocalPlanner


def edge_worker(endpoint: str, seed: int, seconds: float, barrier: Any, results: Any) -> None:
    """One edge: connect, warm up, wait for the others, then plan back to back for `seconds`."""
    from svvla.client import PlannerClient
    from svvla.client.errors import PlannerException

    rng = np.random.default_rng(seed)
    obs = {
        "images": {c: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8) for c in ("agentview", "wrist")},
        "proprio": rng.standard_normal(8).astype(np.float32),
        "instruction": "put the red cube on the white plate",
    }
    latencies: list[float] = []
    batch_sizes: list[int] = []
    failures = 0
    with PlannerClient(connect=[endpoint], timeout=30.0) as client:
        client.wait_for_server(timeout=60.0)
        client.plan(obs)
        barrier.wait(timeout=120.0)
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            t0 = time.perf_counter()
            try:
                plan = client.plan(obs)
            except PlannerException:
                failures += 1
                continue
            latencies.append((time.perf_counter() - t0) * 1000.0)
            batch_sizes.append(plan.server_timing.batch_size)
    results.put({"latencies": latencies, "batch_sizes": batch_sizes, "failures": failures})


def run_load(endpoint: str, edges: int, seconds: float) -> dict[str, float]:
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(edges + 1)
    results = ctx.Queue()
    procs = [
        ctx.Process(target=edge_worker, args=(endpoint, i, seconds, barrier, results), daemon=True)
        for i in range(edges)
    ]
    for p in procs:
        p.start()
    barrier.wait(timeout=180.0)
    t0 = time.perf_counter()
    parts = [results.get(timeout=seconds + 120.0) for _ in procs]
    wall = time.perf_counter() - t0
    for p in procs:
        p.join(timeout=30.0)
    lat = np.concatenate([np.asarray(r["latencies"]) for r in parts])
    sizes = np.concatenate([np.asarray(r["batch_sizes"]) for r in parts])
    return {
        "edges": edges,
        "plans_per_s": len(lat) / max(wall, seconds),
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "mean_batch": float(sizes.mean()),
        "failures": sum(r["failures"] for r in parts),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=5.0, help="measured time per row")
    parser.add_argument("--pad-ms", type=float, default=100.0, help="least forward-pass time of the padded profile")
    parser.add_argument("--edges", default="1,2,4,8", help="comma-separated edge counts")
    parser.add_argument("--max-batch", type=int, default=8, help="batch size limit when batching is on")
    parser.add_argument(
        "--max-wait-ms", type=float, default=3.0, help="how long the server waits to fill a batch when batching is on"
    )
    parser.add_argument("--profiles", default="oft,oft+pad", help="comma-separated: oft, oft+pad")
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    args = parser.parse_args()
    edge_counts = [int(e) for e in args.edges.split(",")]
    rows: list[dict[str, Any]] = []
    for profile in args.profiles.split(","):
        pad = ["--min-latency-ms", str(args.pad_ms)] if profile == "oft+pad" else []
        for batching, max_batch, wait in (("off", 1, 0.0), ("on", args.max_batch, args.max_wait_ms)):
            extra = ["--max-batch", str(max_batch), "--max-wait-ms", str(wait), "--max-queue", "256", *pad]
            with LocalPlanner(extra, server_id=f"bench-{batching}") as server:
                for n in edge_counts:
                    row = {"profile": profile, "batching": batching, **run_load(server.endpoint, n, args.seconds)}
                    rows.append(row)
                    if not args.json:
                        print(
                            f"{profile:8s} batching {batching:3s} edges {n}: {row['plans_per_s']:7.1f} plans/s  "
                            f"p50 {row['p50_ms']:7.1f} ms  p99 {row['p99_ms']:7.1f} ms  "
                            f"mean batch {row['mean_batch']:.2f}  failures {row['failures']}",
                            flush=True,
                        )
    top = max(edge_counts)
    ratios = {}
    for profile in args.profiles.split(","):
        on = next(r for r in rows if r["profile"] == profile and r["batching"] == "on" and r["edges"] == top)
        off = next(r for r in rows if r["profile"] == profile and r["batching"] == "off" and r["edges"] == top)
        ratios[profile] = {
            "throughput_ratio": on["plans_per_s"] / off["plans_per_s"],
            "p99_ratio": on["p99_ms"] / off["p99_ms"],
        }
        if not args.json:
            r = ratios[profile]
            print(
                f"{profile}: {top} edges, batching on/off: throughput x{r['throughput_ratio']:.2f} (goal >= 3), "
                f"p99 x{r['p99_ratio']:.2f} (goal <= 1)"
            )
    if args.json:
        print(json.dumps({"rows": rows, "ratios": ratios}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
