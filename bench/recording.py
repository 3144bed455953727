"""What recording for Rerun costs the control loop: step times with and without `--rerun`, side by side.

The real edge loop (`EdgeRuntime`) on the tabletop, the shipped planner served by its own process, the
shipped checker (the replan gate `svvla-edge` runs by default, or `--verifier`); episodes alternate
recording on and off over the same seeds, so both see the same scenes and the same machine load. A
step's time is the wall time from one control step to the next, everything included (planner calls,
the check, physics, rendering, and with recording on the frame's copy into the queue and the worker's
JPEG compression and logging competing for the cores and the GIL).

    python bench/recording.py [--episodes 10] [--rounds 3] [--max-steps 60] [--suite spatial] [--aa] [--json]

Each seed runs once with and once without, in alternating order, for a few rounds; the loop is
deterministic, so the two runs take the same steps and are paired step by step. Prints p50/p90 step time per arm, the
median paired difference (what recording adds per step, goal: under 1 ms), the ratio of the p50s,
and the time `frame()` itself takes on the control thread.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


class _TimedRecorder:
    """An `EpisodeRecorder` whose `frame()` calls are timed (what the control thread pays directly)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.frame_s: list[float] = []

    def begin(self, meta: dict[str, Any]) -> None:
        self.inner.begin(meta)

    def frame(self, f: Any) -> bool:
        t0 = time.perf_counter()
        kept = self.inner.frame(f)
        self.frame_s.append(time.perf_counter() - t0)
        return kept

    def event(self, event: dict[str, Any]) -> None:
        self.inner.event(event)

    def end(self, result: dict[str, Any], wait: bool = True, timeout: float = 30.0) -> None:
        self.inner.end(result, wait=wait, timeout=timeout)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10, help="seeds, each run with and without recording")
    ap.add_argument("--rounds", type=int, default=3, help="the whole ABBA schedule this many times")
    ap.add_argument("--max-steps", type=int, default=60)
    ap.add_argument("--suite", default="spatial")
    ap.add_argument("--first-seed", type=int, default=20_000)
    ap.add_argument("--verifier", type=Path, default=None, help="checker (default: the shipped gate)")
    ap.add_argument("--aa", action="store_true", help="record in neither arm: the measurement's own noise floor")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    import torch
    from svvla.client import PlannerClient
    from svvla.client.checkers import load_checker
    from svvla.client.local_planner import LocalPlanner
    from svvla.client.recording import EpisodeRecorder, require_rerun
    from svvla.client.runtime import EdgeRuntime
    from svvla.evaluation.methods import method_named
    from svvla.sim.env import POS_SCALE, TabletopEnv

    require_rerun()
    torch.set_num_threads(1)
    server = LocalPlanner(["--threads", "1"]).start()
    out = Path(tempfile.mkdtemp(prefix="svvla-bench-rerun-"))
    steps: dict[str, list[float]] = {"off": [], "on": []}
    try:
        with PlannerClient(connect=[server.endpoint], server_id=server.server_id, timeout=30.0) as client:
            client.wait_for_server(timeout=120.0)
            info = client.info()
            checker, what = load_checker(args.verifier, info.context_dim)
            method = method_named("sv-gate" if what.startswith("replan gate") else "sv")
            config = method.edge_config(plan_timeout=30.0)
            env = TabletopEnv(args.suite, max_steps=args.max_steps)
            per_arm = f"{args.episodes} episodes per arm of {args.max_steps} steps"
            print(f"{method.name}, checker: {what}; {per_arm}", flush=True)
            recorder = _TimedRecorder(EpisodeRecorder(path=out / "ep.rrd", position_scale=POS_SCALE))
            schedule = [(-1, "off", args.first_seed)]  # a warm-up episode, not counted
            for r in range(args.rounds):
                for k in range(args.episodes):  # each seed with and without, in alternating order (ABBA)
                    order = ("off", "on") if k % 2 == 0 else ("on", "off")
                    schedule += [(r, arm, args.first_seed + k) for arm in order]
            times: dict[tuple[int, str, int], np.ndarray] = {}
            for r, arm, seed in schedule:
                marks: list[float] = []
                observer = recorder if arm == "on" and not args.aa else None
                if observer is not None:
                    recorder.inner.record_next_to(out / f"{max(r, 0)}-{seed}.rrd")
                runtime = EdgeRuntime(env, client, checker, config, info, observer=observer)
                runtime.run_episode(seed, on_frame=lambda _obs, marks=marks: marks.append(time.perf_counter()))
                if r >= 0:
                    times[r, arm, seed] = np.diff(marks)
                    steps[arm] += list(times[r, arm, seed])
            recorder.inner.close()
            dropped, frame_s = recorder.inner.dropped, recorder.frame_s
            env.close()
    finally:
        server.stop()
    p = {arm: np.percentile(np.asarray(v) * 1e3, [50, 90]) for arm, v in steps.items()}
    # the same seed runs the same steps with and without (the loop is deterministic): pair them step by
    # step; each round's median paired difference, and the median of the rounds as the headline
    rounds = []
    for r in range(args.rounds):
        pairs = [
            times[r, "on", seed] - times[r, "off", seed]
            for seed in range(args.first_seed, args.first_seed + args.episodes)
            if len(times[r, "on", seed]) == len(times[r, "off", seed])
        ]
        if pairs:
            rounds.append(float(np.median(np.concatenate(pairs))) * 1e3)
    diffs = np.asarray(rounds) if rounds else np.asarray([p["on"][0] - p["off"][0]])
    result = {
        "steps_per_arm": {arm: len(v) for arm, v in steps.items()},
        "p50_ms": {arm: round(float(v[0]), 3) for arm, v in p.items()},
        "p90_ms": {arm: round(float(v[1]), 3) for arm, v in p.items()},
        "added_p50_ms": round(float(np.median(diffs)), 3),  # median over rounds of the paired medians
        "added_p50_ms_per_round": [round(x, 3) for x in rounds],
        "ratio_p50": round(float(p["on"][0] / p["off"][0]), 4),
        "frame_call_p50_ms": round(float(np.median(frame_s) * 1e3), 4) if frame_s else None,
        "frames_dropped": dropped,
        "rrd_bytes_per_step": round(sum(f.stat().st_size for f in out.glob("*.rrd")) / max(1, len(frame_s))),
    }
    if args.json:
        print(json.dumps(result))
        return 0
    for arm in ("off", "on"):
        n = result["steps_per_arm"][arm]
        print(f"recording {arm:>3}: {n} steps, step p50 {p[arm][0]:.2f} ms, p90 {p[arm][1]:.2f} ms")
    if args.aa:
        print("A/A run (no recording in either arm): what follows is the measurement's noise")
    else:
        print(f"frame() on the control thread: p50 {result['frame_call_p50_ms']:.3f} ms; frames dropped {dropped}")
        print(f"recording: {result['rrd_bytes_per_step'] / 1024:.1f} KiB per step on disk")
    added = result["added_p50_ms"]
    verdict = "meets" if added < 1.0 else "misses"
    per_round = ", ".join(f"{x:+.3f}" for x in rounds)
    print(f"added per step, median of paired steps, each round: {per_round} ms")
    print(
        f"added per step at p50 (median of {len(rounds)} rounds): {added:+.3f} ms ({verdict} the < 1 ms goal); "
        f"ratio on/off of the step p50s {result['ratio_p50']:.3f}x"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
