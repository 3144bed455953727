"""Run suites x methods x seeds against a real planner server (its own process, Zenoh on loopback).

Each finished episode is appended to `results.jsonl` at once (flushed and synced), so an
interrupted run loses nothing and a rerun of the same command skips what is already there.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from svvla.evaluation.methods import Method, method_named, resolve
from svvla.evaluation.tables import by_scene, load_results, markdown, scene_of
from svvla.protocol.identity import PlannerIdentity

HELD_OUT_SEED = 10_000  # demonstrations are recorded from seed 0 up; evaluation starts far above


@dataclass
class EvalConfig:
    out: Path
    suites: list[str] = field(default_factory=lambda: ["spatial", "object", "goal"])
    methods: list[str] = field(default_factory=lambda: ["base-k8", "base-k64", "sv"])
    episodes: int = 50
    first_seed: int = HELD_OUT_SEED
    planner: Path | None = None  # None: the shipped checkpoint (or an untrained model)
    # the planner under test, when it is not svvla's own: a server already running (`planner_connect`, endpoints;
    # `server_id` pins one), or a plugin served locally (`planner_model` NAME with `planner_options` KEY=VALUE)
    planner_connect: list[str] = field(default_factory=list)
    planner_model: str = "oft"
    planner_options: list[str] = field(default_factory=list)
    server_id: str | None = None
    planner_wait: float = 30.0  # seconds to wait for a --planner-connect server to answer
    ar_planner: Path | None = None  # the autoregressive planner of `ar`/`spec-decoding`; None: the shipped one
    verifiers: dict[str, Path | None] = field(default_factory=dict)  # variant -> folder; None: shipped/fresh
    plan_timeout: float = 10.0
    max_steps: int | None = None
    video: bool = True  # rerun one episode with frames: its timeline PNG, video and Rerun recording
    rerun_all: bool = False  # a Rerun recording of every episode run, in `out/rerun/` (needs svvla[viz])
    command: str | None = None  # appended to `out/commands.txt` (what produced the results, for the manifest)
    dynamic: bool = False  # one seeded perturbation per episode (svvla.sim.dynamic)
    realtime: bool = False  # the simulator steps at 20 Hz of wall time while the planner computes
    planner_latency_ms: float = 0.0  # the server takes at least this long per pass (paper: 1373)
    settings: dict[str, Any] = field(default_factory=dict)  # EdgeConfig overrides for every method (`--set`)
    any_planner: bool = False  # run checkers trained for another planner than the one served (refused by default)

    def __post_init__(self) -> None:
        if self.planner_connect and (self.planner is not None or self.planner_options):
            raise ValueError("--planner-connect evaluates a planner already served: no --planner or --option")
        if self.planner_connect and self.planner_latency_ms:
            raise ValueError("--planner-latency-ms pads a local server's passes; a served planner has its own")
        if self.planner_model == "ar" and any(m in ("ar", "spec-decoding") for m in self.methods):
            raise ValueError("the ar methods start their own ar planner: evaluate --model ar with the other methods")
        bad = [o for o in self.planner_options if "=" not in o]
        if bad:
            raise ValueError(f"--option wants KEY=VALUE, not {bad[0]!r}")

    @property
    def scene(self) -> str:
        """The label rows and tables are grouped by: static/dynamic, and -realtime at a latency."""
        label = "dynamic" if self.dynamic else "static"
        if self.realtime:
            label += f"-realtime-{self.planner_latency_ms:g}ms"
        return label


class _Bench:
    """The planner servers (own processes, one per planner and decoding a method needs, started when
    first needed) and the environments and checkers episodes need; each episode is an `EdgeSession` over
    them (`client/edge_session.py`: the checks and refusals `svvla-edge` makes, made here alike)."""

    def __init__(self, cfg: EvalConfig, progress: Callable[[str], None]) -> None:
        import torch

        torch.set_num_threads(1)  # the edge verifier shares the cores with the simulator and the server
        self.cfg, self.progress = cfg, progress
        self.served: dict[tuple[str, tuple[tuple[str, str], ...]], Any] = {}
        self.verifiers: dict[str, Any] = {}
        self.checker_what: dict[str, str] = {"self": "sv-self: a fresh plan per check"}
        self.envs: dict[str, Any] = {}
        self.self_verifiers: dict[str, Any] = {}
        self.recorder: Any = None  # the Rerun recorder, started with the first episode recorded

    def planner_for(self, method: Method) -> Any:
        """The link to the planner (and decoding) `method` runs on, its server started on first use."""
        key = (method.planner, method.decoding)
        if key not in self.served:
            self.served[key] = self._start(method)
        return self.served[key]

    def _start(self, method: Method) -> Any:
        """The planner `method` runs on: the autoregressive planner of the speculative-decoding methods (a
        local server with their decoding options), else the planner under test (a served one, or a local
        server of the checkpoint or plugin asked for)."""
        from svvla.client.edge_session import PlannerLink, PlannerSource
        from svvla.protocol.session import SessionConfig

        cfg = self.cfg
        latency = ["--min-latency-ms", str(cfg.planner_latency_ms)] if cfg.planner_latency_ms > 0 else []
        server_id = f"local-{os.getpid()}-{len(self.served)}"
        if method.planner == "ar":
            options = [arg for key, value in method.decoding for arg in ("--option", f"{key}={value}")]
            source = PlannerSource(model="ar", checkpoint=cfg.ar_planner, extra_args=(*options, *latency))
        elif cfg.planner_connect:
            session = SessionConfig(connect=tuple(cfg.planner_connect))
            source = PlannerSource(
                session=session, model=cfg.planner_model, server_id=cfg.server_id, wait=cfg.planner_wait
            )
        else:
            options = [arg for option in cfg.planner_options for arg in ("--option", option)]
            source = PlannerSource(model=cfg.planner_model, checkpoint=cfg.planner, extra_args=(*options, *latency))
        if source.session is None:
            source = replace(source, server_id=server_id, probe_default=False)
        link = PlannerLink.open(replace(source, timeout=cfg.plan_timeout))
        decoding = ", " + ", ".join(f"{k}={v}" for k, v in method.decoding) if method.decoding else ""
        where = f" at {', '.join(cfg.planner_connect)}" if source.session is not None else ""
        self.progress(f"planner {link.info.server_id}{where} ({link.info.model}{decoding}): {link.describe()}")
        return link

    def _checker(self, method: Method, suite: str, link: Any) -> Any:
        """The checker `method` needs (None: none), loaded once per variant and checked against the planner."""
        from svvla.client.edge_session import open_checker

        if method.verifier is None:
            return None
        if method.verifier == "self":  # the bound of evaluation/oracles.py, one per environment
            return self._self_verifier(suite, link)
        if method.verifier not in self.verifiers:
            path = self.cfg.verifiers.get(method.verifier)
            model, what = open_checker(path, link.info, method.verifier, allow_any=self.cfg.any_planner)
            self.progress(f"checker for {method.verifier}: {what}")
            self.verifiers[method.verifier] = model
            self.checker_what[method.verifier] = what
        return self.verifiers[method.verifier]

    def episode(
        self,
        suite: str,
        method: Method,
        seed: int,
        on_frame: Callable | None = None,
        record: Path | None = None,
    ) -> dict[str, Any]:
        """One episode through the real server; its results row. `record`: its Rerun recording goes here."""
        from svvla.client.edge_session import EdgeRefused, EdgeSession, SceneSpec, open_environment

        cfg = self.cfg
        link = self.planner_for(method)
        if suite not in self.envs:
            self.envs[suite] = open_environment(
                SceneSpec(suite, max_steps=cfg.max_steps, dynamic=cfg.dynamic), link.info
            )
        recorder = None
        if record is not None:
            recorder = self._recorder()
            recorder.record_next_to(record)
        try:
            session = EdgeSession.open(
                link,
                self.envs[suite],
                checker=self._checker(method, suite, link),
                config=method.edge_config(cfg.plan_timeout),  # (fitted to the planner's chunks)
                realtime=method.pacing if cfg.realtime else None,
                observer=recorder,
            )
        except EdgeRefused as exc:
            raise EdgeRefused(f"method {method.name!r}: {exc}") from None
        stats = session.runtime.run_episode(seed, on_frame=on_frame)
        info = link.info
        row = {"scene": cfg.scene, "suite": suite, "method": method.name, **stats.to_json(), "seed": seed}
        identity = PlannerIdentity.of(info).to_json()
        planner = {"model": info.model, "server_id": info.server_id, "checkpoint": info.checkpoint, **identity}
        checker = self.checker_what.get(method.verifier) if method.verifier else None
        # what it ran with: tables read it, not the name
        return {**row, "config": asdict(session.config), "checker": checker, "planner": planner}

    def _recorder(self) -> Any:
        """The one Rerun recorder (its worker process) every recorded episode of this run shares."""
        if self.recorder is None:
            from svvla.client.recording import EpisodeRecorder
            from svvla.sim.env import POS_SCALE

            self.recorder = EpisodeRecorder(path=self.cfg.out / "rerun.rrd", position_scale=POS_SCALE)
        return self.recorder

    def _self_verifier(self, suite: str, served: Any) -> Any:
        """A fresh plan per check from this suite's environment (`sv-self`)."""
        from svvla.evaluation.oracles import PlannerVerifier

        if suite not in self.self_verifiers:
            low, high = served.info.action_low, served.info.action_high
            self.self_verifiers[suite] = PlannerVerifier(self.envs[suite], served.client, low, high)
        return self.self_verifiers[suite]

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
        for env in self.envs.values():
            env.close()
        for link in self.served.values():
            link.close()


def _can_record() -> bool:
    try:
        from svvla.client.recording import require_rerun

        require_rerun()
    except RuntimeError:
        return False
    return True


def run_eval(cfg: EvalConfig, progress: Callable[[str], None] = print) -> Path:
    """Run what is missing from `cfg.out/results.jsonl`, then write `tables.md`, the plots and one
    episode's timeline, video and Rerun recording; returns the tables path."""
    from svvla.client.recording import VIZ_HINT
    from svvla.evaluation.methods import with_settings

    if cfg.rerun_all and not _can_record():
        raise ValueError(f"--rerun-all: {VIZ_HINT}")

    methods: list[Method] = [with_settings(m, cfg.settings) for m in resolve(cfg.methods, realtime=cfg.realtime)]
    cfg.out.mkdir(parents=True, exist_ok=True)
    if cfg.command:
        with open(cfg.out / "commands.txt", "a") as f:
            f.write(cfg.command + "\n")
    results_path = cfg.out / "results.jsonl"
    rows = load_results(results_path)
    done = {(scene_of(r), r["suite"], r["method"], r["seed"]) for r in rows}
    seeds = range(cfg.first_seed, cfg.first_seed + cfg.episodes)
    todo = [
        (s, m, seed) for s in cfg.suites for m in methods for seed in seeds if (cfg.scene, s, m.name, seed) not in done
    ]
    total = len(cfg.suites) * len(methods) * len(seeds)
    if done:
        progress(f"resuming: {total - len(todo)} of {total} episodes already in {results_path}")
    bench = _Bench(cfg, progress) if todo or cfg.video else None
    try:
        if todo:
            assert bench is not None
            wins: dict[tuple[str, str], list[int]] = {}
            start = time.perf_counter()
            with open(results_path, "a") as f:
                for i, (suite, method, seed) in enumerate(todo, 1):
                    record = None
                    if cfg.rerun_all:
                        record = cfg.out / "rerun" / f"{cfg.scene}-{method.name}-{suite}-{seed}.rrd"
                    row = bench.episode(suite, method, seed, record=record)
                    f.write(json.dumps(row) + "\n")
                    f.flush()
                    os.fsync(f.fileno())
                    rows.append(row)
                    w = wins.setdefault((suite, method.name), [0, 0])
                    w[0] += int(row["success"])
                    w[1] += 1
                    left = (time.perf_counter() - start) / i * (len(todo) - i)
                    progress(
                        f"[{i}/{len(todo)}] {cfg.scene} {suite} {method.name} seed {seed}: "
                        f"{'success' if row['success'] else 'fail'} in {row['steps']} steps; "
                        f"{suite}/{method.name} so far {w[0]}/{w[1]}; ~{left / 60:.1f} min left"
                    )
            if cfg.rerun_all:
                progress(f"wrote {len(todo)} Rerun recordings in {cfg.out / 'rerun'} (open one with `svvla view FILE`)")
        tables = cfg.out / "tables.md"
        tables.write_text(markdown(rows))
        progress(f"wrote {tables} ({len(rows)} episodes)")
        for path in write_plots(rows, cfg.out):
            progress(f"wrote {path}")
        if bench is not None and cfg.video:
            for path in _episode_figure(bench, rows, methods):
                progress(f"wrote {path}")
    finally:
        if bench is not None:
            bench.close()
    return tables


def write_plots(rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """Success vs speed-up, success vs planner calls (with the open-loop frontier) and the tau sweep,
    one of each per scene label."""
    from svvla.evaluation.plots import frontier, success_vs_speedup, tau_sweep

    paths = []
    for scene, part in by_scene(rows).items():
        paths.append(success_vs_speedup(part, out / f"success_vs_speedup-{scene}.png", f"{scene} scenes"))
        calls = frontier(part, out / f"frontier-{scene}.png", f"success against planner calls, {scene} scenes")
        if calls is not None:
            paths.append(calls)
        sweep = tau_sweep(part, out / f"tau_sweep-{scene}.png", f"τ sweep, {scene} scenes")
        if sweep is not None:
            paths.append(sweep)
    return paths


def _episode_figure(bench: _Bench, rows: list[dict[str, Any]], methods: list[Method]) -> list[Path]:
    """Rerun one episode of this scene with frames recorded: the sv episode with the most replans (else
    the first episode run); its timeline PNG, its agentview video and (with svvla[viz]) its Rerun
    recording come from that same rerun."""
    from svvla.evaluation.plots import timeline

    cfg = bench.cfg
    names = {m.name for m in methods}
    mine = [r for r in by_scene(rows).get(cfg.scene, []) if r["method"] in names]
    if not mine:
        return []
    verified = [r for r in mine if method_named(r["method"]).edge.policy == "sv"]
    pick = max(verified, key=lambda r: (r["replans"], -r["seed"])) if verified else mine[0]
    frames: list[Any] = []
    stem = f"episode-{cfg.scene}-{pick['method']}-{pick['suite']}-{pick['seed']}"
    record = cfg.out / f"{stem}.rrd" if _can_record() else None
    method = method_named(pick["method"])
    row = bench.episode(pick["suite"], method, pick["seed"], on_frame=lambda o: frames.append(o), record=record)
    paths = [timeline(row, cfg.out / f"{stem}.png")]
    if record is not None:
        paths.append(record)
    video = _write_video([o["images"]["agentview"] for o in frames], stem, cfg.out)
    if video is not None:
        paths.append(video)
    return paths


def _write_video(frames: list[Any], stem: str, out: Path) -> Path | None:
    """MP4 when imageio-ffmpeg is installed, else an animated GIF; None without imageio."""
    from svvla.client.video import best_suffix, open_writer

    suffix = best_suffix()
    if suffix is None:
        return None
    path = out / f"{stem}{suffix}"
    writer = open_writer(path)
    try:
        for frame in frames:
            writer.append_data(frame)
    finally:
        writer.close()
    return path
