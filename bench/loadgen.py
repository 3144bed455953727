"""Load generator: many robots' real request pattern against a pool of planner servers.

Each simulated robot asks for a chunk at its replan rate (Poisson arrivals, `--rate-hz` per robot:
2.5 Hz is BASE with horizon 8 at 20 Hz control; the paper's SV-VLA replans every ~17 steps, about
1.2 Hz), with a real-sized observation (two 128x128 images, proprio, instruction) and the request's
deadline set to `--deadline-ms`. Robots are spread over `--procs` edge processes, one Zenoh session
each (a real fleet has one per robot; the server sees the same requests). The pool is `--servers`
real `svvla-planner-server` processes, optionally padded to `--pad-ms` per forward pass (the cost
shape of a large VLA on a GPU), reached directly (peer mode) or through a Zenoh router (`--router`).

    python bench/loadgen.py --robots 16 --rate-hz 2.5 --servers 2 --pad-ms 100 [--router] [--seconds 10]

Prints offered and served plans/s, latency p50/p99, the share answered within the deadline, and
every failure by type.
"""

from __future__ import annotations

import argparse
import collections
import json
import multiprocessing as mp
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
from svvla.client.local_planner import LocalPlanner, free_tcp_port


def robots_worker(
    endpoints: list[str],
    mode: str,
    robots: int,
    rate_hz: float,
    deadline_ms: float,
    seconds: float,
    seed: int,
    barrier: Any,
    results: Any,
) -> None:
    """`robots` robots sharing one session: each a thread sending Poisson-timed requests."""
    from svvla.client import PlannerClient
    from svvla.client.errors import PlannerException

    rng = np.random.default_rng(seed)
    obs = {
        "images": {c: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8) for c in ("agentview", "wrist")},
        "proprio": rng.standard_normal(8).astype(np.float32),
        "instruction": "put the red cube on the white plate",
    }
    latencies: list[float] = []
    failures: collections.Counter[str] = collections.Counter()
    lock = threading.Lock()
    timeout = deadline_ms / 1000.0
    with PlannerClient(connect=endpoints, mode=mode, timeout=timeout) as client:  # type: ignore[arg-type]
        client.wait_for_server(timeout=120.0)
        time.sleep(1.0)  # let the liveliness of the whole pool arrive
        client.plan(obs, timeout=30.0)
        barrier.wait(timeout=300.0)
        end = time.perf_counter() + seconds

        def robot(i: int) -> None:
            r = np.random.default_rng(seed * 1000 + i)
            next_at = time.perf_counter() + r.exponential(1.0 / rate_hz)
            while next_at < end:
                time.sleep(max(0.0, next_at - time.perf_counter()))
                t0 = time.perf_counter()
                try:
                    client.plan(obs)
                    with lock:
                        latencies.append((time.perf_counter() - t0) * 1000.0)
                except PlannerException as exc:
                    with lock:
                        failures[type(exc).__name__ + getattr(getattr(exc, "code", None), "value", "")] += 1
                # the robot asks again one inter-arrival after it asked, or at once if the answer came later
                next_at = max(next_at + r.exponential(1.0 / rate_hz), time.perf_counter())

        threads = [threading.Thread(target=robot, args=(i,)) for i in range(robots)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    results.put({"latencies": latencies, "failures": dict(failures)})


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, default=16)
    parser.add_argument("--rate-hz", type=float, default=2.5, help="chunk requests per second per robot")
    parser.add_argument("--servers", type=int, default=2, help="planner servers in the pool")
    parser.add_argument("--pad-ms", type=float, default=0.0, help="least forward-pass time per server")
    parser.add_argument("--max-batch", type=int, default=8)
    parser.add_argument("--deadline-ms", type=float, default=2000.0, help="request timeout (the robot's patience)")
    parser.add_argument("--procs", type=int, default=2, help="edge processes the robots are spread over")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--router", action="store_true", help="everyone in client mode through a Zenoh router")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    router = None
    servers: list[LocalPlanner] = []
    try:
        extra = ["--max-batch", str(args.max_batch), "--max-queue", "512", "--no-shm"]
        if args.pad_ms:
            extra += ["--min-latency-ms", str(args.pad_ms)]
        if args.router:
            endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
            router = subprocess.Popen(
                [sys.executable, "-m", "svvla.cli", "router", "--listen", endpoint, "--no-shm"],
                stdout=subprocess.DEVNULL,
            )
            for i in range(args.servers):
                srv = LocalPlanner([*extra, "--mode", "client", "--connect", endpoint], server_id=f"pool-{i}")
                srv.args.remove("--listen")
                srv.args.remove(srv.endpoint)
                servers.append(srv.start())
            connect, mode = [endpoint], "client"
        else:
            servers = [LocalPlanner(extra, server_id=f"pool-{i}").start() for i in range(args.servers)]
            connect, mode = [s.endpoint for s in servers], "peer"
        ctx = mp.get_context("spawn")
        results = ctx.Queue()
        per = [n for n in (args.robots // args.procs + (i < args.robots % args.procs) for i in range(args.procs)) if n]
        barrier = ctx.Barrier(len(per) + 1)
        procs = [
            ctx.Process(
                target=robots_worker,
                args=(connect, mode, n, args.rate_hz, args.deadline_ms, args.seconds, i + 1, barrier, results),
                daemon=True,
            )
            for i, n in enumerate(per)
        ]
        for p in procs:
            p.start()
        barrier.wait(timeout=300.0)
        parts = [results.get(timeout=args.seconds + 300.0) for _ in procs]
        for p in procs:
            p.join(timeout=30.0)
    finally:
        for s in servers:
            s.stop()
        if router is not None:
            router.terminate()
            router.wait()

    lat = np.concatenate([np.asarray(r["latencies"], dtype=float) for r in parts])
    failures: collections.Counter[str] = collections.Counter()
    for r in parts:
        failures.update(r["failures"])
    asked = len(lat) + sum(failures.values())
    out = {
        "robots": args.robots,
        "rate_hz": args.rate_hz,
        "servers": args.servers,
        "pad_ms": args.pad_ms,
        "router": args.router,
        "offered_per_s": args.robots * args.rate_hz,
        "asked_per_s": asked / args.seconds,
        "served_per_s": len(lat) / args.seconds,
        "p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
        "p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
        "within_deadline": len(lat) / asked if asked else 0.0,
        "failures": dict(failures),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{args.robots} robots x {args.rate_hz} Hz -> {args.servers} servers (pad {args.pad_ms:g} ms, "
            f"{'router' if args.router else 'peer'}): offered {out['offered_per_s']:.1f}/s, served "
            f"{out['served_per_s']:.1f}/s, p50 {out['p50_ms']:.1f} ms, p99 {out['p99_ms']:.1f} ms, "
            f"{out['within_deadline']:.1%} within {args.deadline_ms:g} ms; failures {dict(failures) or 'none'}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
