"""Transport overhead of one plan vs a bare Zenoh get of the same bytes, measured side by side.

Overhead = client round trip - server queue - server inference, for two 128x128 images + proprio +
instruction, K = 64, F0 of the default size, against the real `svvla-planner-server` in its own
process. Baselines, in their own process, without the svvla protocol: a bare Zenoh queryable that
answers a pre-encoded reply of the same size from its callback, and one that first runs the same
model on a thread (a long compute between request and reply costs this shared VM cache and clock
warmth by itself; this row carries that cost without any svvla code). A last row runs the real
PlannerService around a planner that computes nothing: the service's own cost. Requests to all of
them alternate, so machine noise hits each alike. Shared memory is off (a real link) unless --shm.

    python bench/transport.py [--n 300] [--shm]
"""

from __future__ import annotations

import argparse
import json
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Sequence

import numpy as np
from svvla.client import PlannerClient
from svvla.client.local_planner import free_tcp_port
from svvla.protocol import Observation, Plan, PlanRequest, ServerTiming, encode
from svvla.protocol.session import SessionConfig
from svvla.server.oft import OFTPlanner
from svvla.server.planner import PlanBatch, Planner, PlannerSpec
from svvla.server.service import PlannerService, ServiceConfig


def observation() -> Observation:
    rng = np.random.default_rng(0)
    return Observation(
        images={c: rng.integers(0, 256, (128, 128, 3), dtype=np.uint8) for c in ("agentview", "wrist")},
        proprio=rng.standard_normal(8).astype(np.float32),
        instruction="put the red cube on the white plate",
    )


def serve_bare(endpoint: str, reply_bytes: int, shm: bool) -> None:
    """Child process, no svvla protocol: `bench/bare` replies `reply_bytes` from its callback;
    `bench/compute` first runs the same `oft` model on a thread (as a planner must), then replies,
    with its compute time as the reply's attachment."""
    import torch

    torch.set_num_threads(1)
    reply = encode(
        Plan(
            request_id="x",
            server_id="bare",
            model="oft",
            actions=np.zeros((64, 7), np.float32),
            context=np.zeros(max(1, (reply_bytes - 2100) // 4), np.float32),
            server_timing=ServerTiming(queue_ms=0, inference_ms=0),
        )
    )
    planner, obs = OFTPlanner.fresh(seed=0), observation()
    session = SessionConfig(listen=(endpoint,), shared_memory=None if shm else False).open()

    def answer(query) -> None:
        query.payload.to_bytes()
        query.reply(query.key_expr, reply)
        query.drop()

    pending: queue.SimpleQueue = queue.SimpleQueue()

    def compute() -> None:
        while True:
            query = pending.get()
            query.payload.to_bytes()
            t0 = time.perf_counter()
            planner.plan([obs])
            query.reply(query.key_expr, reply, attachment=f"{(time.perf_counter() - t0) * 1000.0:.6f}")
            query.drop()

    threading.Thread(target=compute, daemon=True).start()
    session.declare_queryable("bench/bare", answer)
    session.declare_queryable("bench/compute", pending.put_nowait)
    print("ready", len(reply), flush=True)
    sys.stdin.read()  # until the parent closes our stdin
    session.close()


class NullPlanner(Planner):
    """Same spec and reply sizes as the default `oft`, no compute: isolates the service's own overhead."""

    def __init__(self) -> None:
        self._spec = OFTPlanner.fresh(seed=0).spec()

    def spec(self) -> PlannerSpec:
        return self._spec

    def plan(self, observations: Sequence[Observation]) -> PlanBatch:
        n, s = len(observations), self._spec
        return PlanBatch(
            np.zeros((n, s.chunk_size, s.action_dim), np.float32), np.zeros((n, s.context_dim), np.float32)
        )


def serve_null(endpoint: str, shm: bool) -> None:
    """Child process: the real PlannerService around `NullPlanner`."""
    service = PlannerService(
        NullPlanner(),
        ServiceConfig(
            server_id="null", session=SessionConfig(listen=(endpoint,), shared_memory=None if shm else False)
        ),
    )
    service.start()
    print("ready", flush=True)
    sys.stdin.read()
    service.stop()


def p(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--shm", action="store_true", help="leave Zenoh shared memory on")
    parser.add_argument("--json", action="store_true", help="print one JSON line")
    parser.add_argument("--serve-null", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--serve-bare", nargs=2, metavar=("ENDPOINT", "BYTES"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve_null:
        serve_null(args.serve_null, args.shm)
        return 0
    if args.serve_bare:
        serve_bare(args.serve_bare[0], int(args.serve_bare[1]), args.shm)
        return 0
    shm_flag = [] if args.shm else ["--no-shm"]
    shm = None if args.shm else False
    ep_plan, ep_bare, ep_null = (f"tcp/127.0.0.1:{free_tcp_port()}" for _ in range(3))
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "svvla.server.cli",
            "--listen",
            ep_plan,
            "--server-id",
            "bench",
            "--threads",
            "1",
            "--log-level",
            "WARNING",
            *shm_flag,
        ],
        stdout=subprocess.DEVNULL,
    )
    obs = observation()
    request = encode(PlanRequest(request_id="x", observation=obs, timeout_ms=10000))
    try:
        client = PlannerClient(session=SessionConfig(connect=(ep_plan,), shared_memory=shm), timeout=10)
        client.wait_for_server(120)
        client.info()
        for _ in range(10):
            plan = client.plan(obs)
        reply_len = len(
            encode(
                Plan(
                    request_id=plan.request_id,
                    server_id="bench",
                    model="oft",
                    actions=plan.actions,
                    context=plan.context,
                    server_timing=plan.server_timing,
                )
            )
        )
        bare = subprocess.Popen(
            [
                sys.executable,
                __file__,
                "--serve-bare",
                ep_bare,
                str(reply_len),
                *(["--shm"] if args.shm else []),
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert bare.stdout is not None and bare.stdout.readline().startswith("ready")
        null = subprocess.Popen(
            [sys.executable, __file__, "--serve-null", ep_null, *(["--shm"] if args.shm else [])],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert null.stdout is not None and null.stdout.readline().startswith("ready")
        null_client = PlannerClient(session=SessionConfig(connect=(ep_null,), shared_memory=shm), timeout=10)
        null_client.wait_for_server(30)
        null_client.info()
        bare_session = SessionConfig(connect=(ep_bare,), shared_memory=shm).open()
        deadline = time.monotonic() + 10
        while not list(bare_session.get("bench/bare", payload=request, timeout=1)):
            assert time.monotonic() < deadline, "bare queryable never answered"
        overhead, base, slow, rtts, infer, nulls = [], [], [], [], [], []
        for i in range(args.n + 20):
            t0 = time.perf_counter()
            replies = list(bare_session.get("bench/bare", payload=request, timeout=5))
            dt = (time.perf_counter() - t0) * 1000
            replies[0].ok.payload.to_bytes()
            t0 = time.perf_counter()
            replies = list(bare_session.get("bench/compute", payload=request, timeout=5))
            dt_slow = (time.perf_counter() - t0) * 1000 - float(replies[0].ok.attachment.to_string())
            replies[0].ok.payload.to_bytes()
            got = client.plan(obs)
            null_plan = null_client.plan(obs)
            if i >= 20:  # warm-up rounds excluded
                nulls.append(null_plan.transport_ms)
                base.append(dt)
                slow.append(dt_slow)
                overhead.append(got.transport_ms)
                rtts.append(got.rtt_ms)
                infer.append(got.server_timing.inference_ms)
        bare_session.close()
        bare.stdin.close()  # type: ignore[union-attr]
        bare.wait(10)
        null_client.close()
        null.stdin.close()  # type: ignore[union-attr]
        null.wait(10)
        client.close()
    finally:
        server.terminate()
        server.wait(10)
    result = {
        "request_bytes": len(request),
        "reply_bytes": reply_len,
        "n": args.n,
        "shared_memory": args.shm,
        "plan_overhead_ms": {"p50": round(p(overhead, 50), 3), "p99": round(p(overhead, 99), 3)},
        "bare_get_ms": {"p50": round(p(base, 50), 3), "p99": round(p(base, 99), 3)},
        "ratio_p50": round(p(overhead, 50) / p(base, 50), 3),
        "ratio_p99": round(p(overhead, 99) / p(base, 99), 3),
        "bare_compute_get_minus_compute_ms": {"p50": round(p(slow, 50), 3), "p99": round(p(slow, 99), 3)},
        "ratio_to_bare_compute_p50": round(p(overhead, 50) / p(slow, 50), 3),
        "ratio_to_bare_compute_p99": round(p(overhead, 99) / p(slow, 99), 3),
        "null_planner_overhead_ms": {"p50": round(p(nulls, 50), 3), "p99": round(p(nulls, 99), 3)},
        "null_ratio_p50": round(p(nulls, 50) / p(base, 50), 3),
        "planner_inference_ms_p50": round(p(infer, 50), 3),
        "plan_rtt_ms_p50": round(p(rtts, 50), 3),
    }
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"request {len(request)} B, reply {reply_len} B, {args.n} rounds, shared memory {'on' if args.shm else 'off'}"
    )
    print(f"plan transport overhead  p50 {p(overhead, 50):7.3f} ms   p99 {p(overhead, 99):7.3f} ms")
    print(f"bare zenoh get           p50 {p(base, 50):7.3f} ms   p99 {p(base, 99):7.3f} ms")
    print(f"ratio (goal <= 1.5)      p50 {result['ratio_p50']:7.2f}      p99 {result['ratio_p99']:7.2f}")
    print(
        f"bare get + same compute   p50 {p(slow, 50):7.3f} ms   p99 {p(slow, 99):7.3f} ms   (round trip minus compute)"
    )
    print(
        f"ratio to bare + compute  p50 {result['ratio_to_bare_compute_p50']:7.2f}      "
        f"p99 {result['ratio_to_bare_compute_p99']:7.2f}"
    )
    print(
        f"planner inference p50 {result['planner_inference_ms_p50']} ms; "
        f"plan round trip p50 {result['plan_rtt_ms_p50']} ms"
    )
    print(
        f"service around a no-compute planner: overhead p50 {p(nulls, 50):7.3f} ms   p99 {p(nulls, 99):7.3f} ms"
        f"   ratio to bare p50 {result['null_ratio_p50']:.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
