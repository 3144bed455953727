"""`svvla data rollouts`: the planner's own rollouts, every state labelled with what a replan would change.

The planner drives (in-process, one pass per step), through the edge's own loop (`EdgeRuntime.run_episode`,
with `RolloutLabeller` as its checker and labelling hook); it executes its chunk until a fresh plan from the
current observation disagrees with the planned a_t by more than an execution threshold drawn per
episode (so the states cover chunks of every age that the gate will meet), and replans there:
`sv-self`'s rule. With `gate`, a trained replan gate decides the replans instead (the fresh plans
still label every state): the states a gate's own decisions lead to, for its next round of training.
Every state past a chunk's first action is a sample: the observation (both
cameras, downsampled to `image_size`, and proprio), the stale chunk's F0 and normalised actions, its
index, the label E*_t = ||fresh a_0 - a_t||_1 / (2 * action_dim) in the planner's normalised space, and
the fresh a_0 itself (normalised: the target of the gate's correction head). With `expert_horizon` H
each sample also keeps the fresh plan's first H actions and the scripted expert's clean continuation from
the state (`svvla.sim.branch`, H actions, simulated without rendering and undone), normalised alike: what
a replan would buy over the next H actions (`svvla train gate --label benefit`).

Samples go to `shard-<first seed>.npz` files of `shard_episodes` episodes each, written through a
temporary file and a rename: an interrupted run keeps its finished shards and a rerun skips them.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from svvla.client.checks import Assessment, GateCheck, Step
from svvla.client.config import EdgeConfig
from svvla.client.edge_session import EdgeSession, PlannerLink
from svvla.client.plan_source import PlanSource, ReceivedPlan
from svvla.protocol import ServerInfo, ServerTiming

EXEC_TAUS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.4)
ROLLOUT_FILE = "rollouts.json"


def rollouts_planner(folders: list[Path]) -> dict[str, Any] | None:
    """The planner identity (`PlannerIdentity.to_json`) every one of these rollout folders records; None
    when any predates the record; an error when they name different planners (a gate learns one)."""
    found = []
    for folder in folders:
        meta_file = Path(folder) / ROLLOUT_FILE
        meta = json.loads(meta_file.read_text()) if meta_file.is_file() else {}
        if "planner_identity" not in meta:
            return None
        found.append(meta["planner_identity"])
    if any(f != found[0] for f in found):
        raise ValueError(f"these rollouts come from different planners: {sorted({str(f) for f in found})}")
    return found[0] if found else None


@dataclass(frozen=True)
class RolloutConfig:
    out: Path
    planner: Path | None = None  # an exported oft planner, run in this process (or `planner_connect`)
    suite: str = "spatial"
    episodes: int = 50
    first_seed: int = 50_000
    dynamic: bool = False
    image_size: int = 64
    shard_episodes: int = 1  # episodes a shard file holds: an interrupted run loses at most the one in flight
    max_steps: int | None = None
    verifier: Path | None = None  # also record this (paper-style) verifier's E_t at every sample, to compare
    gate: Path | None = None  # a trained replan gate decides the replans instead (a DAgger round for the gate)
    gate_tau: float = 0.2
    gate_miss: float = 0.3
    gate_correct: bool = False  # with `gate`: execute its correction head's action between replans
    expert_horizon: int = 16  # record the fresh plan's and the expert's next this many actions (0: neither)
    planner_connect: tuple[str, ...] = ()  # instead of `planner`: the planner a server serves (its endpoints)
    planner_model: str = "oft"  # with planner_connect: the model the server serves
    server_id: str | None = None  # with planner_connect: this server of a pool (default: the first that answers)
    planner_wait: float = 15.0  # with planner_connect: seconds to wait for it to answer

    def __post_init__(self) -> None:
        if (self.planner is None) == (not self.planner_connect):
            raise ValueError("give the planner that drives: --planner FOLDER or --planner-connect ENDPOINT")
        if self.gate_correct and self.gate is None:
            raise ValueError("gate_correct needs a gate (--gate)")
        if self.expert_horizon < 0:
            raise ValueError("expert_horizon must be >= 0")
        if self.episodes < 1 or self.shard_episodes < 1 or self.first_seed < 0:
            raise ValueError("episodes and shard_episodes must be >= 1, first_seed >= 0")
        last = self.first_seed + self.episodes - 1
        if not (last < 10_000 or (self.first_seed >= 50_000 and last < 90_000)):
            raise ValueError(
                "training rollouts use seeds 0-9999 or 50000-89999 (10000-49999 are for held-out and selection runs)"
            )


def downsample(image: np.ndarray, size: int) -> np.ndarray:
    """An (H, W, 3) uint8 frame averaged down to (size, size, 3) (H a multiple of size)."""
    h = image.shape[0]
    if h == size:
        return image
    if h % size:
        raise ValueError(f"cannot downsample {h} px to {size} px")
    f = h // size
    return image.reshape(size, f, size, f, 3).mean((1, 3)).round().astype(np.uint8)


def planner_driver(source: Path | PlanSource, horizon: int) -> Any:
    """A planner as a demonstration collector's driver (`svvla data collect --policy P --horizon H`, DAgger):
    the edge's own loop runs it open loop, `horizon` actions a chunk, on the labelled environment
    (`svvla.sim.record.LabelledEnv`), which records the expert's label of every state visited. `source`: an
    exported `oft` planner (run in this process), or any plan source."""
    if isinstance(source, Path):
        from svvla.server.oft import OFTPlanner

        source = InProcessPlanner(OFTPlanner.load(source))
    plans, info = source, source.info()
    config = EdgeConfig(policy="open-loop", execute_horizon=horizon)  # (the session fits it to the planner's chunks)

    def drive(env: Any, seed: int) -> None:
        EdgeSession.open(PlannerLink(plans, info), env, config=config).runtime.run_episode(seed)

    return drive


class InProcessPlanner(PlanSource):
    """A planner model in this process as the runtime's plan source (one pass per request)."""

    def __init__(self, planner: Any) -> None:
        self.planner = planner
        self._info = planner.spec().server_info("in-process")
        self.passes = 0

    def info(self) -> ServerInfo:
        return self._info

    def plan(self, obs: Any, *, timeout: float | None = None) -> ReceivedPlan:
        from svvla.protocol import Observation

        self.passes += 1
        out = self.planner.plan(
            [Observation(images=obs["images"], proprio=obs["proprio"], instruction=obs["instruction"])]
        )
        return ReceivedPlan(
            request_id=f"in-process-{self.passes}",
            server_id="in-process",
            actions=out.actions[0],
            context=out.contexts[0],
            server_timing=ServerTiming(queue_ms=0.0, inference_ms=0.0),
            rtt_ms=0.0,
        )


class FreshPlans(PlanSource):
    """The plan source rollouts run on: a fresh plan per checked state is both the state's label and, when
    the state is replanned, the plan the runtime asks for next, so it is made once (`fresh` remembers the
    last one, by the observation it was made from)."""

    def __init__(self, inner: PlanSource) -> None:
        self.inner = inner
        self.passes = 0  # planner requests made (one per state of an episode but its first action's)
        self._last: tuple[Any, ReceivedPlan] | None = None

    def info(self) -> ServerInfo:
        return self.inner.info()

    def fresh(self, obs: Any) -> ReceivedPlan:
        if self._last is None or self._last[0] is not obs:
            self.passes += 1
            self._last = (obs, self.inner.plan(obs))
        return self._last[1]

    def plan(self, obs: Any, *, timeout: float | None = None) -> ReceivedPlan:
        return self.fresh(obs)


class RolloutLabeller:
    """The rollouts' checker (`client/checks.py`'s interface) and labelling hook on `EdgeRuntime.run_episode`.

    At every checked state it makes a fresh plan from the current observation and records the sample (the
    observation, the stale chunk, its index, E*_t and the fresh a_0; the expert's and the fresh plan's next
    actions, the paper verifier's E_t); the replan decision is sv-self's (E*_t against the episode's
    execution threshold) or, with `gate`, the gate's (whose corrections the runtime then executes). Call
    `begin(seed, tau_exec)` before each episode and pass `on_frame` to `run_episode`: the expert acts at
    every step, so its phase follows the real state."""

    stands_in = False
    replan_skip = None

    def __init__(
        self,
        env: Any,
        plans: FreshPlans,
        rows: dict[str, list],
        image_size: int,
        horizon: int = 0,
        verifier: Any = None,
        gate: Any = None,
    ) -> None:
        info = plans.info()
        self.low, self.high = np.asarray(info.action_low, np.float64), np.asarray(info.action_high, np.float64)
        self.env, self.plans, self.rows, self.size, self.horizon = env, plans, rows, image_size, horizon
        self.verifier, self.gate = verifier, gate
        self.corrects = gate is not None and gate.corrects
        self.score_name = "E*_t" if gate is None else gate.score_name
        self.threshold = 0.0
        self.calls, self.ms = 0, 0.0
        self._expert: Any = None
        self._label: Any = None
        self._seed = 0

    def begin(self, seed: int, tau_exec: float) -> None:
        self._seed, self._expert, self._label = seed, None, None
        self.threshold = tau_exec if self.gate is None else self.gate.threshold

    def on_frame(self, obs: Any) -> None:
        """Every step, before anything is decided: the expert's action for the state (its phase moves)."""
        if not self.horizon:
            return
        from svvla.sim.expert import ExpertConfig, ScriptedExpert

        if self._expert is None:  # the first step of an episode (the environment has just been reset)
            self._expert = ScriptedExpert(self.env, ExpertConfig(), np.random.default_rng(self._seed))
        self._label = self._expert.act()

    def start_episode(self) -> None:
        self.calls, self.ms = 0, 0.0
        if self.gate is not None:
            self.gate.start_episode()

    def start_chunk(self, step: Step) -> None:
        return None

    def shown(self, t: int) -> np.ndarray | None:
        return None

    def action(self, step: Step) -> np.ndarray | None:
        return self.assess(step).action

    def assess(self, step: Step) -> Assessment:
        from svvla.client.deviation import deviation, normalize_action
        from svvla.sim.branch import expert_continuation

        low, high, rows, obs = self.low, self.high, self.rows, step.obs
        fresh = self.plans.fresh(obs).actions
        d = deviation(normalize_action(fresh[0], low, high), step.planned, low, high)  # sv-self's E_t
        for cam, img in obs["images"].items():
            rows[f"image_{cam}"].append(downsample(img, self.size))
        rows["proprio"].append(np.asarray(obs["proprio"], np.float32))
        rows["context"].append(step.context)
        rows["chunk"].append(normalize_action(step.chunk, low, high).astype(np.float32))
        rows["index"].append(step.idx)
        rows["deviation"].append(d)
        rows["fresh"].append(normalize_action(fresh[0], low, high).astype(np.float32))
        rows["seed"].append(self._seed)
        rows["step"].append(step.t)
        if self.horizon:
            rows["fresh_chunk"].append(normalize_action(fresh[: self.horizon], low, high).astype(np.float32))
            ahead = expert_continuation(self.env, self._expert, self._label, self.horizon)
            rows["expert_chunk"].append(normalize_action(ahead, low, high).astype(np.float32))
        if self.verifier is not None:
            ref = self.verifier.reference_action(obs["images"][self.verifier.camera], step.context)
            rows["verifier_deviation"].append(deviation(ref, step.planned, low, high))
        if self.gate is not None:
            return self.gate.assess(step)
        return Assessment(d, self.threshold, None)


def _bounds(plans: PlanSource) -> tuple[np.ndarray, np.ndarray]:
    info = plans.info()
    return np.asarray(info.action_low, np.float64), np.asarray(info.action_high, np.float64)


def collect_rollouts(cfg: RolloutConfig, progress: Callable[[str], None] = print) -> list[Path]:
    """Record what is missing of `cfg` into `cfg.out`; the shard files."""
    import torch
    from svvla.server.oft import OFTPlanner

    torch.set_num_threads(1)
    link = None
    if cfg.planner is not None:
        source: PlanSource = InProcessPlanner(OFTPlanner.load(cfg.planner))
        where = str(cfg.planner)
    else:
        from svvla.client.edge_session import PlannerLink, PlannerSource
        from svvla.protocol.session import SessionConfig

        session = SessionConfig(connect=tuple(cfg.planner_connect))
        source_of = PlannerSource(
            session=session, model=cfg.planner_model, server_id=cfg.server_id, wait=cfg.planner_wait
        )
        link = PlannerLink.open(source_of)
        link.client.server_id = link.info.server_id  # pinned: every label and chunk from the same weights
        source, where = link.client, f"served by {link.info.server_id} at {', '.join(cfg.planner_connect)}"
    try:
        return _collect(cfg, source, where, progress)
    finally:
        if link is not None:
            link.close()


def _collect(cfg: RolloutConfig, source: PlanSource, where: str, progress: Callable[[str], None]) -> list[Path]:
    from svvla.protocol.identity import PlannerIdentity
    from svvla.sim.env import TabletopEnv

    identity = PlannerIdentity.of(source.info()).to_json()
    meta_file = cfg.out / ROLLOUT_FILE
    if meta_file.is_file():
        old = json.loads(meta_file.read_text())
        shards = int(old.get("shard_episodes", 10))  # (folders written before the default was 1 held 10)
        if shards != cfg.shard_episodes:
            raise ValueError(
                f"{cfg.out} was collected in shards of {shards} episodes; resume it with --shard-episodes {shards}"
            )
        before = old.get("planner_identity")
        if before is not None and before != identity:
            raise ValueError(
                f"{cfg.out} holds rollouts of planner {before}; this one is {identity}: a gate learns one planner, "
                "use a new --out"
            )
    cfg.out.mkdir(parents=True, exist_ok=True)
    meta = {k: str(v) for k, v in asdict(cfg).items()}
    meta.update(planner=where, planner_identity=identity)
    meta_file.write_text(json.dumps(meta, indent=2))
    verifier = None
    if cfg.verifier is not None:
        from svvla.client.verifier import TorchVerifier

        verifier = TorchVerifier.load(cfg.verifier)
        if verifier.uses_plan:
            raise ValueError("--verifier: give a verifier that does not need the planned action")
    gate = None
    if cfg.gate is not None:
        from svvla.client.gate import TorchGate

        model = TorchGate.load(cfg.gate)
        if cfg.gate_correct and not model.corrects:
            raise ValueError(f"{cfg.gate} has no correction head (svvla train gate --correct)")
        gate = model
    env = TabletopEnv(cfg.suite, max_steps=cfg.max_steps, dynamic=cfg.dynamic)
    plans = FreshPlans(source)
    # the rollout rule: check every action past a chunk's first, no backoff, no gap; a gate's corrections as-is
    correct = gate is not None and cfg.gate_correct
    edge = EdgeConfig(policy="sv", tau=cfg.gate_tau, gate_miss=cfg.gate_miss, gate_correct=correct)
    rng = np.random.default_rng(cfg.first_seed)
    taus = rng.choice(EXEC_TAUS, size=cfg.episodes)  # drawn up front: a resumed run draws the same
    shards, start, ran = [], time.perf_counter(), 0
    try:
        for s0 in range(0, cfg.episodes, cfg.shard_episodes):
            path = cfg.out / f"shard-{cfg.first_seed + s0}.npz"
            shards.append(path)
            if path.exists():
                continue
            rows: dict[str, list] = {
                k: [] for k in ("proprio", "context", "chunk", "index", "deviation", "fresh", "seed", "step")
            }
            rows.update({f"image_{cam}": [] for cam in ("agentview", "wrist")})
            if verifier is not None:
                rows["verifier_deviation"] = []
            if cfg.expert_horizon:
                rows["fresh_chunk"], rows["expert_chunk"] = [], []
            gate_check = GateCheck(gate, edge, *_bounds(plans)) if gate is not None else None
            labeller = RolloutLabeller(env, plans, rows, cfg.image_size, cfg.expert_horizon, verifier, gate_check)
            runtime = EdgeSession.open(PlannerLink(plans, plans.info()), env, checker=labeller, config=edge).runtime
            wins = []
            for e in range(s0, min(s0 + cfg.shard_episodes, cfg.episodes)):
                seed, tau = cfg.first_seed + e, float(taus[e])
                labeller.begin(seed, tau)
                wins.append(runtime.run_episode(seed, on_frame=labeller.on_frame).success)
            arrays = {k: np.asarray(v) for k, v in rows.items()}
            arrays["success"] = np.asarray(wins)
            tmp = path.with_suffix(".tmp.npz")
            np.savez_compressed(tmp, **arrays)
            os.replace(tmp, path)
            done = min(s0 + cfg.shard_episodes, cfg.episodes)
            ran += len(wins)
            left = (time.perf_counter() - start) / ran * (cfg.episodes - done)
            progress(
                f"{cfg.suite}{' dynamic' if cfg.dynamic else ''}: {done}/{cfg.episodes} episodes, "
                f"{len(arrays['index'])} samples in {path.name} ({sum(wins)}/{len(wins)} succeeded), "
                f"{plans.passes / ran:.0f} planner passes an episode; ~{left / 60:.1f} min left"
            )
    finally:
        env.close()
    return shards
