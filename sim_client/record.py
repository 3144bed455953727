"""Record scripted-expert demonstrations in robomimic's HDF5 layout, with LIBERO's observation keys.

Why this format: LIBERO ships its demonstrations this way, and robomimic, LIBERO and OpenVLA-OFT's
LIBERO conversion scripts read it as is. Layout of the merged `demo.hdf5`::

    data/                        attrs: env_args (JSON), total (samples), svvla (collection config)
      demo_<i>/                  attrs: num_samples, seed, suite, task, instruction, success, driver,
                                 perturbation (JSON; `--dynamic` only: kind, step, object, to)
        actions   (N, 7) f4      the expert's clean action for each state (the label)
        executed  (N, 7) f4      what was executed: the label plus action noise
        rewards (N,) f4, dones (N,) u1, states (N, nq+nv) f8 (MuJoCo qpos|qvel, for replay)
        branch_steps (M,) i4,    policy-driven episodes with `branch_length`: every `branch_every`-th
        branch_actions (M, L, 7) state's whole-chunk label, the expert run on from it (`svvla.sim.branch`)
        obs/agentview_rgb (N,H,W,3) u1, obs/eye_in_hand_rgb, obs/ee_pos, obs/ee_ori, obs/gripper_states

Crash safety: each episode is written to `episodes/<seed>.hdf5` through a temporary file and an
atomic rename, so a crash never leaves half an episode; a rerun skips seeds already on disk
(resume). `demo.hdf5` is rebuilt from the episode files the same way at the end.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import h5py
import numpy as np
from svvla.sim.branch import expert_continuation
from svvla.sim.env import TabletopEnv
from svvla.sim.expert import MAX_GRASP_OFFSET, ExpertConfig, ScriptedExpert

OBS_KEYS = ("agentview_rgb", "eye_in_hand_rgb", "ee_pos", "ee_ori", "gripper_states")
DATASET_FILE = "demo.hdf5"  # a dataset folder's merged episodes
COLLECTION_FILE = "collection.json"  # the settings a dataset was collected with, beside its demo.hdf5


def dataset_file(path: Path) -> Path:
    """The HDF5 file a `--data` argument names: the file itself, or a dataset folder's `demo.hdf5`."""
    return path / DATASET_FILE if path.is_dir() else path


def collection_file(path: Path) -> Path:
    """The settings file `svvla data collect` wrote beside the dataset a `--data` argument names."""
    return dataset_file(path).parent / COLLECTION_FILE


def dataset_files(path: Path) -> list[Path]:
    """The HDF5 files a `--data` argument names: a file, a dataset folder's `demo.hdf5`, or else every
    `*.hdf5` of a folder in name order (LIBERO ships a suite as one file per task)."""
    if not path.is_dir() or (path / DATASET_FILE).exists():
        return [dataset_file(path)]
    files = sorted(path.glob("*.hdf5"))
    if not files:
        raise ValueError(f"{path}: no {DATASET_FILE} and no *.hdf5 files")
    return files


@dataclass(frozen=True)
class CollectConfig:
    """What to record: which suite (and task, or all of its tasks), which seeds, how much noise."""

    out: Path
    suite: str = "pick_place"
    task: str | None = None
    episodes: int = 50
    first_seed: int = 0
    noise: float = 0.05
    grasp_offset: float = 0.0  # off-centre descents up to this many metres (`ExpertConfig.grasp_offset`)
    image_size: int = 128
    # DAgger: a planner checkpoint drives the arm (replanning every `horizon` actions) while the
    # expert labels every state it visits; such episodes are kept whether or not they succeed
    policy: Path | None = None
    horizon: int = 8
    max_steps: int | None = None  # episode step limit (default: the suite's)
    dynamic: bool = False  # one seeded perturbation per episode (`svvla.sim.dynamic`); the expert recovers
    # with `policy`: every `branch_every`-th visited state also gets a whole-chunk label of
    # `branch_length` actions, the expert run on from it in a copy of the scene (0: none)
    branch_length: int = 0
    branch_every: int = 4

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.noise < 0 or self.first_seed < 0 or self.horizon < 1:
            raise ValueError("episodes must be >= 1, noise >= 0, first_seed >= 0, horizon >= 1")
        if self.branch_length < 0 or self.branch_every < 1:
            raise ValueError("branch_length must be >= 0 and branch_every >= 1")
        if self.branch_length and self.policy is None:
            raise ValueError("branch labels are for policy-driven episodes (--policy); demonstrations are whole chunks")
        if not 0.0 <= self.grasp_offset <= MAX_GRASP_OFFSET:
            raise ValueError(f"grasp_offset must lie in [0, {MAX_GRASP_OFFSET}] m (further off, the expert backs up)")


class LabelledEnv:
    """The environment with a recorder around it: every state stepped from is recorded with the scripted
    expert's clean action for it (the label), what was executed, the reward, and with `branch_length` every
    `branch_every`-th state's whole-chunk label (the expert run on from it). Whoever drives, the expert
    (`expert_driver`) or a planner through the edge's own loop (`svvla.train.rollouts.planner_driver`),
    steps it like the environment it wraps."""

    def __init__(
        self, env: TabletopEnv, noise: float, grasp_offset: float = 0.0, branch_length: int = 0, branch_every: int = 4
    ) -> None:
        self.env, self.noise, self.grasp_offset = env, noise, grasp_offset
        self.branch_length, self.branch_every = branch_length, branch_every
        self.observation_space, self.action_space = env.observation_space, env.action_space
        self.expert: ScriptedExpert | None = None
        self._label: np.ndarray | None = None

    def reset(self, *, seed: int, options: dict | None = None) -> tuple[dict, dict]:
        self.obs, self.info = self.env.reset(seed=seed)
        config = ExpertConfig(noise=self.noise, grasp_offset=self.grasp_offset)
        self.expert = ScriptedExpert(self.env, config, np.random.default_rng(seed + 1_000_003))
        self.seed, self.perturbation, self._label = seed, None, None
        self.rows: dict[str, list[np.ndarray]] = {
            k: [] for k in ("actions", "executed", "rewards", "dones", "states", *OBS_KEYS)
        }
        self.branches: tuple[list[int], list[np.ndarray]] = ([], [])
        return self.obs, self.info

    def label(self) -> np.ndarray:
        """The expert's action for the current state (asked once a state, so its phase follows the real
        state), and the state's branch when one is due."""
        if self._label is None:
            assert self.expert is not None
            self._label = self.expert.act()
            if self.branch_length and self.env.steps % self.branch_every == 0:
                self.branches[0].append(self.env.steps)
                self.branches[1].append(expert_continuation(self.env, self.expert, self._label, self.branch_length))
        return self._label

    def step(self, executed: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        label, obs, rows = self.label(), self.obs, self.rows
        rows["agentview_rgb"].append(obs["images"]["agentview"])
        rows["eye_in_hand_rgb"].append(obs["images"]["wrist"])
        rows["ee_pos"].append(obs["proprio"][:3])
        rows["ee_ori"].append(obs["proprio"][3:6])
        rows["gripper_states"].append(obs["proprio"][6:8])
        rows["states"].append(np.concatenate([self.env.data.qpos, self.env.data.qvel]))
        rows["actions"].append(label)
        rows["executed"].append(np.asarray(executed, np.float32))
        self.obs, reward, terminated, truncated, self.info = self.env.step(executed)
        self._label = None
        self.perturbation = self.info.get("perturbation", self.perturbation)
        rows["rewards"].append(np.float32(reward))
        rows["dones"].append(np.uint8(terminated))
        return self.obs, reward, terminated, truncated, self.info

    def episode(self, driven_by_policy: bool) -> tuple[dict[str, np.ndarray], dict]:
        """The episode just run, as arrays and attributes."""
        dtypes = {
            "rewards": np.float32,
            "dones": np.uint8,
            "states": np.float64,
            "agentview_rgb": np.uint8,
            "eye_in_hand_rgb": np.uint8,
        }
        arrays = {k: np.stack(v).astype(dtypes.get(k, np.float32)) for k, v in self.rows.items()}
        if self.branch_length:
            arrays["branch_steps"] = np.asarray(self.branches[0], np.int32)
            arrays["branch_actions"] = np.stack(self.branches[1]).astype(np.float32)
        info = self.info
        attrs = {
            "seed": self.seed,
            "suite": info["suite"],
            "task": info["task"],
            "instruction": info["instruction"],
            "success": bool(info["success"]),
            "num_samples": len(self.rows["actions"]),
            "driver": "policy" if driven_by_policy else "expert",
        }
        if self.perturbation is not None:  # dynamic scenes: what moved, when (replays need a moved fixture's place)
            attrs["perturbation"] = json.dumps(self.perturbation)
        return arrays, attrs


Driver = Callable[[LabelledEnv, int], None]
"""Runs one episode of the labelled environment from its reset with this seed (the expert, or a planner)."""


def expert_driver(env: LabelledEnv, seed: int) -> None:
    """The scripted expert drives: its label, plus its action noise, is executed."""
    env.reset(seed=seed)
    while True:
        assert env.expert is not None
        _, _, terminated, truncated, _ = env.step(env.expert.perturb(env.label()))
        if terminated or truncated:
            return


def record_episode(
    env: TabletopEnv,
    seed: int,
    noise: float,
    driver: Driver | None = None,
    grasp_offset: float = 0.0,
    branch_length: int = 0,
    branch_every: int = 4,
) -> tuple[dict[str, np.ndarray], dict]:
    """One episode as arrays (every state with the expert's label) and its attributes. The expert (plus
    `noise` and off-centre descents up to `grasp_offset`) drives, or `driver` does; with `branch_length`
    every `branch_every`-th state also gets the expert's continuation from it (`branch_steps`,
    `branch_actions`)."""
    labelled = LabelledEnv(env, noise, grasp_offset, branch_length, branch_every)
    (driver or expert_driver)(labelled, seed)
    return labelled.episode(driven_by_policy=driver is not None)


def _write_group(group: h5py.Group, arrays: dict[str, np.ndarray], attrs: dict) -> None:
    for key, value in attrs.items():
        group.attrs[key] = value
    obs = group.create_group("obs")
    for key, value in arrays.items():
        target = obs if key in OBS_KEYS else group
        chunks = (1, *value.shape[1:]) if value.ndim == 4 else None
        target.create_dataset(
            key,
            data=value,
            chunks=chunks,
            compression="gzip" if value.ndim == 4 else None,
            compression_opts=1 if value.ndim == 4 else None,
        )


def _atomic_h5(path: Path, write: Callable[[h5py.File], None]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with h5py.File(tmp, "w") as f:
            write(f)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def episode_path(out: Path, seed: int) -> Path:
    return out / "episodes" / f"{seed:07d}.hdf5"


def collect(config: CollectConfig, progress: Callable[[str], None] = print, driver: Driver | None = None) -> Path:
    """Record (or resume) `config.episodes` seeds, then rebuild `demo.hdf5`; returns its path."""
    out = Path(config.out)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    for stale in (out / "episodes").glob(".*.tmp"):  # left by a collector that was killed mid-write
        stale.unlink()
    meta_path = out / COLLECTION_FILE
    meta = {k: str(v) if isinstance(v, Path) else v for k, v in asdict(config).items()}
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        keys: tuple[str, ...] = ("suite", "task", "noise", "grasp_offset", "image_size", "policy", "horizon")
        keys += ("max_steps", "dynamic", "branch_length", "branch_every")
        defaults = {f.name: f.default for f in fields(CollectConfig)}  # a key older files lack held its default
        changed = {k for k in keys if old.get(k, defaults[k]) != meta[k]}
        if changed:
            raise ValueError(f"{out} was collected with other {', '.join(sorted(changed))}; use a new --out")
    meta_path.write_text(json.dumps(meta, indent=2))
    seeds = range(config.first_seed, config.first_seed + config.episodes)
    todo = [s for s in seeds if not episode_path(out, s).exists()]
    if len(todo) < len(seeds):
        progress(f"resuming: {len(seeds) - len(todo)} of {len(seeds)} episodes already recorded")
    env = TabletopEnv(
        config.suite, config.task, image_size=config.image_size, max_steps=config.max_steps, dynamic=config.dynamic
    )
    if (driver is None) != (config.policy is None):
        raise ValueError("a policy-driven collection needs a driver for the planner its config names")
    start = time.perf_counter()
    try:
        for i, seed in enumerate(todo, 1):
            arrays, attrs = record_episode(
                env, seed, config.noise, driver, config.grasp_offset, config.branch_length, config.branch_every
            )
            _atomic_h5(episode_path(out, seed), lambda f, a=arrays, t=attrs: _write_group(f, a, t))
            rate = (time.perf_counter() - start) / i
            progress(
                f"[{i}/{len(todo)}] seed {seed}: {'success' if attrs['success'] else 'FAILED'}, "
                f"{attrs['num_samples']} steps; about {rate * (len(todo) - i):.0f} s left"
            )
    finally:
        env.close()
    env_args = {"suite": config.suite, "task": config.task, "image_size": config.image_size, "dynamic": config.dynamic}
    return merge(out, seeds, env_args=env_args, progress=progress, keep_failed=driver is not None)


def merge(
    out: Path, seeds: range, env_args: dict, progress: Callable[[str], None] = print, keep_failed: bool = False
) -> Path:
    """Rebuild `demo.hdf5` from the episodes of `seeds` in seed order: the successful ones, or all
    of them with `keep_failed` (policy-driven episodes: every visited state has its expert label)."""
    target = out / DATASET_FILE
    kept, failed = [], []

    def write(f: h5py.File) -> None:
        data = f.create_group("data")
        total = 0
        for seed in seeds:
            with h5py.File(episode_path(out, seed), "r") as ep:
                if not ep.attrs["success"] and not keep_failed:
                    failed.append(seed)
                    continue
                ep.copy(ep["/"], data, name=f"demo_{len(kept)}")
                total += int(ep.attrs["num_samples"])
                kept.append(seed)
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps({"env_name": "svvla_tabletop", **env_args})
        data.attrs["svvla"] = json.dumps({"seeds": [seeds.start, seeds.stop], "failed_seeds": failed})

    _atomic_h5(target, write)
    progress(f"{target}: {len(kept)} demonstrations" + (f", {len(failed)} failed seeds left out" if failed else ""))
    return target
