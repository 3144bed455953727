"""`svvla data rollouts`: the planner's own rollouts, every state labelled with what a replan would change.

The planner drives (in-process, one pass per step); it executes its chunk until a fresh plan from the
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
    planner: Path
    suite: str = "spatial"
    episodes: int = 50
    first_seed: int = 50_000
    dynamic: bool = False
    image_size: int = 64
    shard_episodes: int = 10
    max_steps: int | None = None
    verifier: Path | None = None  # also record this (paper-style) verifier's E_t at every sample, to compare
    gate: Path | None = None  # a trained replan gate decides the replans instead (a DAgger round for the gate)
    gate_tau: float = 0.2
    gate_miss: float = 0.3
    gate_correct: bool = False  # with `gate`: execute its correction head's action between replans
    expert_horizon: int = 16  # record the fresh plan's and the expert's next this many actions (0: neither)

    def __post_init__(self) -> None:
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


def _episode(
    env, planner, verifier, gate, seed: int, tau_exec: float, size: int, rows: dict[str, list], horizon: int = 0
) -> tuple[bool, int]:
    """One rollout; appends its samples to `rows`; (success, steps). `gate`: (TorchGate, tau, threshold,
    correct) decides the replans instead of the fresh plan's deviation, and with `correct` its correction
    head's action is executed between them. `horizon` > 0 also records the fresh plan's and the scripted
    expert's next `horizon` actions."""
    from svvla.client.deviation import deviation, normalize_action
    from svvla.protocol import Observation
    from svvla.protocol.actions import unnormalize
    from svvla.sim.branch import expert_continuation
    from svvla.sim.expert import ExpertConfig, ScriptedExpert

    low, high = np.asarray(planner.norm.action_low, np.float64), np.asarray(planner.norm.action_high, np.float64)
    obs, _ = env.reset(seed=seed)
    expert = ScriptedExpert(env, ExpertConfig(), np.random.default_rng(seed)) if horizon else None
    chunk = context = None
    idx, t = 0, 0
    while True:
        label = expert.act() if expert is not None else None  # every step, so its phase follows the real state
        out = planner.plan([Observation(images=obs["images"], proprio=obs["proprio"], instruction=obs["instruction"])])
        fresh, fresh_ctx = out.actions[0], out.contexts[0]
        corrected = None
        if chunk is not None and idx < len(chunk):
            d = deviation(normalize_action(fresh[0], low, high), chunk[idx], low, high)  # sv-self's E_t
            for cam, img in obs["images"].items():
                rows[f"image_{cam}"].append(downsample(img, size))
            rows["proprio"].append(np.asarray(obs["proprio"], np.float32))
            rows["context"].append(context)
            rows["chunk"].append(normalize_action(chunk, low, high).astype(np.float32))
            rows["index"].append(idx)
            rows["deviation"].append(d)
            rows["fresh"].append(normalize_action(fresh[0], low, high).astype(np.float32))
            rows["seed"].append(seed)
            rows["step"].append(t)
            if expert is not None:
                rows["fresh_chunk"].append(normalize_action(fresh[:horizon], low, high).astype(np.float32))
                ahead = expert_continuation(env, expert, label, horizon)
                rows["expert_chunk"].append(normalize_action(ahead, low, high).astype(np.float32))
            if verifier is not None:
                ref = verifier.reference_action(obs["images"][verifier.camera], context)
                rows["verifier_deviation"].append(deviation(ref, chunk[idx], low, high))
            if gate is not None:
                model, tau, threshold, correct = gate
                p, estimate = model.assess(obs, context, rows["chunk"][-1], idx, tau)
                replan = p > threshold
                if correct and estimate is not None:
                    corrected = unnormalize(estimate, low, high)
            else:
                replan = d > tau_exec
            if replan:
                chunk = None
        if chunk is None or idx >= len(chunk):
            chunk, context, idx, corrected = fresh, fresh_ctx, 0, None
        obs, _, terminated, truncated, info = env.step(chunk[idx] if corrected is None else corrected)
        idx += 1
        t += 1
        if terminated or truncated:
            return bool(info.get("success", terminated)), t


def collect_rollouts(cfg: RolloutConfig, progress: Callable[[str], None] = print) -> list[Path]:
    """Record what is missing of `cfg` into `cfg.out`; the shard files."""
    import torch
    from svvla.protocol.identity import PlannerIdentity
    from svvla.server.oft import OFTPlanner
    from svvla.sim.env import TabletopEnv

    torch.set_num_threads(1)
    cfg.out.mkdir(parents=True, exist_ok=True)
    planner = OFTPlanner.load(cfg.planner)
    meta = {k: str(v) for k, v in asdict(cfg).items()}
    meta["planner_identity"] = PlannerIdentity.of(planner.spec()).to_json()
    (cfg.out / ROLLOUT_FILE).write_text(json.dumps(meta, indent=2))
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
        gate = (model, cfg.gate_tau, model.threshold(cfg.gate_tau, cfg.gate_miss), cfg.gate_correct)
    env = TabletopEnv(cfg.suite, max_steps=cfg.max_steps, dynamic=cfg.dynamic)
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
            wins = []
            for e in range(s0, min(s0 + cfg.shard_episodes, cfg.episodes)):
                seed, tau = cfg.first_seed + e, float(taus[e])
                ok, _steps = _episode(env, planner, verifier, gate, seed, tau, cfg.image_size, rows, cfg.expert_horizon)
                wins.append(ok)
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
                f"{len(arrays['index'])} samples in {path.name} ({sum(wins)}/{len(wins)} succeeded); "
                f"~{left / 60:.1f} min left"
            )
    finally:
        env.close()
    return shards
