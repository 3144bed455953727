"""Run suites x methods x seeds against a real planner server (its own process, Zenoh on loopback).

Each finished episode is appended to `results.jsonl` at once (flushed and synced), so an
interrupted run loses nothing and a rerun of the same command skips what is already there.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from svvla.evaluation.methods import Method, resolve
from svvla.evaluation.tables import load_results, markdown

HELD_OUT_SEED = 10_000  # demonstrations are recorded from seed 0 up; evaluation starts far above


@dataclass
class EvalConfig:
    out: Path
    suites: list[str] = field(default_factory=lambda: ["spatial", "object", "goal"])
    methods: list[str] = field(default_factory=lambda: ["base-k8", "base-k64", "sv"])
    episodes: int = 50
    first_seed: int = HELD_OUT_SEED
    planner: Path | None = None  # None: the shipped checkpoint (or an untrained model)
    verifiers: dict[str, Path | None] = field(default_factory=dict)  # variant -> folder; None: shipped/fresh
    plan_timeout: float = 10.0
    max_steps: int | None = None
    dynamic: bool = False  # one seeded perturbation per episode (svvla.sim.dynamic)
    realtime: bool = False  # the simulator steps at 20 Hz of wall time while the planner computes
    planner_latency_ms: float = 0.0  # the server takes at least this long per pass (paper: 1373)

    @property
    def scene(self) -> str:
        """The label rows and tables are grouped by: static/dynamic, and -realtime at a latency."""
        label = "dynamic" if self.dynamic else "static"
        if self.realtime:
            label += f"-realtime-{self.planner_latency_ms:g}ms"
        return label


def _verifier(variant: str, path: Path | None, context_dim: int):
    from svvla.client.verifier import TorchVerifier, VerifierConfig
    from svvla.server.defaults import default_verifier_checkpoint

    if path is None and variant == "full":
        path = default_verifier_checkpoint()
    if path is None:
        if variant != "full":
            raise ValueError(f"method needs a verifier trained {variant} (--verifier-{variant} FOLDER)")
        return TorchVerifier.fresh(VerifierConfig(context_dim=context_dim))
    verifier = TorchVerifier.load(path)
    verifier.check_context(context_dim)
    want = {"full": (True, True), "no-context": (True, False), "no-image": (False, True)}[variant]
    if (verifier.cfg.use_image, verifier.cfg.use_context) != want:
        raise ValueError(f"{path} is not a {variant} verifier")
    return verifier


def run_eval(cfg: EvalConfig, progress: Callable[[str], None] = print) -> Path:
    """Run what is missing from `cfg.out/results.jsonl`, then write `tables.md`; returns the tables path."""
    from svvla.client import PlannerClient
    from svvla.client.local_planner import LocalPlanner
    from svvla.client.realtime import RealtimeConfig, RealtimeRuntime
    from svvla.client.runtime import EdgeRuntime
    from svvla.sim.env import TabletopEnv

    methods: list[Method] = resolve(cfg.methods, realtime=cfg.realtime)
    cfg.out.mkdir(parents=True, exist_ok=True)
    results_path = cfg.out / "results.jsonl"
    rows = load_results(results_path)
    done = {(r.get("scene", "static"), r["suite"], r["method"], r["seed"]) for r in rows}
    seeds = range(cfg.first_seed, cfg.first_seed + cfg.episodes)
    todo = [
        (s, m, seed) for s in cfg.suites for m in methods for seed in seeds if (cfg.scene, s, m.name, seed) not in done
    ]
    total = len(cfg.suites) * len(methods) * len(seeds)
    if done:
        progress(f"resuming: {total - len(todo)} of {total} episodes already in {results_path}")
    if todo:
        extra = ["--checkpoint", str(cfg.planner)] if cfg.planner else []
        if cfg.planner_latency_ms > 0:
            extra += ["--min-latency-ms", str(cfg.planner_latency_ms)]
        with LocalPlanner(extra) as server:
            client = PlannerClient(connect=[server.endpoint], server_id=server.server_id, timeout=cfg.plan_timeout)
            try:
                client.wait_for_server(timeout=120.0)
                info = client.info()
                progress(
                    f"planner {info.server_id}: {'trained ' + str(info.checkpoint) if info.trained else 'UNTRAINED'}"
                )
                verifiers: dict[str, Any] = {}
                envs: dict[str, Any] = {}
                wins: dict[tuple[str, str], list[int]] = {}
                start = time.perf_counter()
                with open(results_path, "a") as f:
                    for i, (suite, method, seed) in enumerate(todo, 1):
                        if suite not in envs:
                            envs[suite] = TabletopEnv(suite, max_steps=cfg.max_steps, dynamic=cfg.dynamic)
                        verifier = None
                        if method.verifier is not None:
                            if method.verifier not in verifiers:
                                path = cfg.verifiers.get(method.verifier)
                                verifiers[method.verifier] = _verifier(method.verifier, path, info.context_dim)
                            verifier = verifiers[method.verifier]
                        edge = method.edge_config(cfg.plan_timeout)
                        if cfg.realtime:
                            runtime: EdgeRuntime = RealtimeRuntime(
                                envs[suite],
                                client,
                                verifier,
                                edge,
                                info,
                                realtime=RealtimeConfig(prefetch=method.prefetch),
                            )
                        else:
                            runtime = EdgeRuntime(envs[suite], client, verifier, edge, info)
                        stats = runtime.run_episode(seed)
                        row = {"scene": cfg.scene, "suite": suite, "method": method.name, **stats.to_json()}
                        row["seed"] = seed
                        f.write(json.dumps(row) + "\n")
                        f.flush()
                        os.fsync(f.fileno())
                        rows.append(row)
                        w = wins.setdefault((suite, method.name), [0, 0])
                        w[0] += int(stats.success)
                        w[1] += 1
                        left = (time.perf_counter() - start) / i * (len(todo) - i)
                        progress(
                            f"[{i}/{len(todo)}] {cfg.scene} {suite} {method.name} seed {seed}: "
                            f"{'success' if stats.success else 'fail'} in {stats.steps} steps; "
                            f"{suite}/{method.name} so far {w[0]}/{w[1]}; ~{left / 60:.1f} min left"
                        )
                for env in envs.values():
                    env.close()
            finally:
                client.close()
    tables = cfg.out / "tables.md"
    tables.write_text(markdown(rows))
    progress(f"wrote {tables} ({len(rows)} episodes)")
    return tables
