"""Demonstrations in memory for training: robomimic/LIBERO HDF5 in, chunk windows out."""

from __future__ import annotations

import hashlib
import json
import zlib
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from svvla.protocol import Observation
from svvla.protocol.actions import normalize as actions_normalize
from svvla.sim.record import dataset_files


@dataclass
class Demo:
    """One demonstration: images by camera, proprio, labels (clean expert actions), instruction."""

    images: dict[str, np.ndarray | Frames]  # camera -> (N, H, W, 3) uint8, indexed by step
    proprio: np.ndarray  # (N, 8) float32
    actions: np.ndarray  # (N, 7) float32
    instruction: str
    seed: int
    suite: str = ""
    task: str = ""
    states: np.ndarray | None = None  # (N, nq + nv) MuJoCo states, for privileged targets
    driver: str = "expert"  # "policy": a DAgger episode (the policy acted, the expert only labelled)
    success: bool = True  # whether the episode solved its task (policy-driven datasets keep failures)
    executed: np.ndarray | None = None  # (N, 7) what ran: the label plus noise, or the policy's own action
    perturbation: dict | None = None  # dynamic scenes: the event (kind, step, object, to) the recording saw
    # policy-driven episodes recorded with branches: step -> (L, 7) the expert's own chunk from that state
    branches: dict[int, np.ndarray] | None = None

    @property
    def ran(self) -> np.ndarray:
        """The actions that ran: `executed` where the file records it, else the labels."""
        return self.executed if self.executed is not None else self.actions


CAMERA_KEYS = {"agentview": "agentview_rgb", "wrist": "eye_in_hand_rgb"}


class Frames:
    """One camera's frames kept as the file's own gzip chunks (one per frame) and inflated on index:
    about a tenth of the memory of decoded uint8 arrays, which is what lets a training set of
    thousands of demonstrations fit in RAM, for a few per cent of a training step
    (`research/frame_memory.py` measures both)."""

    def __init__(self, blobs: list[bytes], shape: tuple[int, ...], upright: bool = False) -> None:
        self.blobs, self.frame_shape, self.upright = blobs, shape, upright

    @classmethod
    def read(cls, ds: h5py.Dataset, upright: bool = False) -> np.ndarray | Frames:
        """The dataset's frames, compressed when it is stored as plain gzip chunks of one frame each
        (what `svvla data collect` writes), else decoded in full; `upright`: each frame turned by 180
        degrees (LIBERO's cameras render upside down)."""

        def decoded() -> np.ndarray:
            return np.ascontiguousarray(ds[:][:, ::-1, ::-1]) if upright else ds[:]

        one_frame = ds.chunks == (1, *ds.shape[1:])
        if ds.compression != "gzip" or not one_frame or ds.shuffle or ds.fletcher32 or ds.dtype != np.uint8:
            return decoded()
        blobs = []
        for t in range(ds.shape[0]):
            mask, blob = ds.id.read_direct_chunk((t,) + (0,) * (ds.ndim - 1))
            if mask:  # a filter was skipped for this chunk: its bytes are not plain deflate
                return decoded()
            blobs.append(blob)
        return cls(blobs, tuple(ds.shape[1:]), upright)

    def __len__(self) -> int:
        return len(self.blobs)

    def __getitem__(self, t: int) -> np.ndarray:
        frame = np.frombuffer(bytearray(zlib.decompress(self.blobs[t])), np.uint8).reshape(self.frame_shape)
        return np.ascontiguousarray(frame[::-1, ::-1]) if self.upright else frame

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self.blobs), *self.frame_shape)


def observation(demo: Demo, t: int) -> Observation:
    """The planner's observation of a demonstration's state t."""
    return Observation(
        images={cam: img[t] for cam, img in demo.images.items()}, proprio=demo.proprio[t], instruction=demo.instruction
    )


def _libero_instruction(data: h5py.Group) -> str:
    """The task's instruction from a LIBERO file's `problem_info` (its words, without the quotes)."""
    words = json.loads(data.attrs["problem_info"])["language_instruction"]
    return ("".join(words) if isinstance(words, list) else str(words)).strip('"').strip()


def load_demos(paths: list[Path]) -> list[Demo]:
    """Every demo of every file (a `demo.hdf5`, a folder holding one, or a folder of LIBERO's per-task
    files), in file and demo order. LIBERO's own files name their instruction in `problem_info` and
    hold its upside-down camera frames, turned upright here as `--sim libero` turns its observations."""
    demos = []
    for path in paths:
        for file in dataset_files(path):
            with h5py.File(file, "r") as f:
                demos.extend(_file_demos(f, file))
    if not demos:
        raise ValueError(f"no demonstrations in {', '.join(map(str, paths))}")
    return demos


def _file_demos(f: h5py.File, file: Path) -> list[Demo]:
    demos = []
    data = f["data"]
    libero = "problem_info" in data.attrs and "svvla" not in data.attrs
    for name in sorted(data, key=lambda n: int(n.split("_")[1])):
        g = data[name]
        obs = g["obs"]
        images = {cam: Frames.read(obs[key], upright=libero) for cam, key in CAMERA_KEYS.items()}
        demos.append(
            Demo(
                images=images,
                proprio=np.concatenate([obs["ee_pos"][:], obs["ee_ori"][:], obs["gripper_states"][:]], 1),
                actions=g["actions"][:].astype(np.float32),
                instruction=str(g.attrs["instruction"]) if "instruction" in g.attrs else _libero_instruction(data),
                seed=int(g.attrs.get("seed", int(name.split("_")[1]))),
                suite=str(g.attrs.get("suite", "")),
                task=str(g.attrs.get("task", file.stem if libero else "")),
                states=g["states"][:] if "states" in g and not libero else None,  # (robosuite's layout, not ours)
                driver=str(g.attrs.get("driver", "expert")),
                success=bool(g.attrs.get("success", True)),
                executed=g["executed"][:].astype(np.float32) if "executed" in g else None,
                perturbation=json.loads(g.attrs["perturbation"]) if "perturbation" in g.attrs else None,
                branches=_branches(g),
            )
        )
    return demos


def _branches(g: h5py.Group) -> dict[int, np.ndarray] | None:
    """A recorded episode's whole-chunk labels by step (`svvla.sim.branch`), or None."""
    if "branch_steps" not in g:
        return None
    actions = g["branch_actions"][:].astype(np.float32)
    return {int(t): actions[i] for i, t in enumerate(g["branch_steps"][:])}


def content_hash(paths: list[Path]) -> str:
    """sha256 over the data files' bytes: names the exact data a checkpoint was trained on."""
    h = hashlib.sha256()
    for file in (file for path in paths for file in dataset_files(path)):
        with open(file, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def action_bounds(demos: list[Demo], min_span: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """OFT's q01/q99 bounds per dimension, widened to `min_span` where a dimension barely moves: a
    dimension that only carries small corrections (here the roll and pitch of a gripper that only
    yaws, q01/q99 about +-0.03) would otherwise have its noise magnified ~30x into the loss."""
    actions = np.concatenate([d.actions for d in demos])
    low, high = np.quantile(actions, 0.01, axis=0), np.quantile(actions, 0.99, axis=0)
    pad = np.maximum(min_span - (high - low), 0.0) / 2
    return (low - pad).astype(np.float32), (high + pad).astype(np.float32)


def normalize(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Training targets in the planner's normalised space, float32 (`svvla.protocol.actions`)."""
    return actions_normalize(actions, low, high).astype(np.float32)


def chunk_targets(demo: Demo, t: int, k: int) -> np.ndarray:
    """Actions t .. t+k-1, the last one repeated past the episode's end (the robot holds at the goal)."""
    idx = np.minimum(np.arange(t, t + k), len(demo.actions) - 1)
    return demo.actions[idx]


def split_by_demo(demos: list[Demo], val_fraction: float, seed: int) -> tuple[list[Demo], list[Demo]]:
    """Hold out whole demonstrations (never neighbouring frames of a training one)."""
    order = np.random.default_rng(seed).permutation(len(demos))
    if len(demos) < 2 or val_fraction == 0:
        return list(demos), []
    n_val = min(max(round(len(demos) * val_fraction), 1), len(demos) - 1)
    val = [demos[i] for i in sorted(order[:n_val])]
    train = [demos[i] for i in sorted(order[n_val:])]
    return train, val


class SampleSet:
    """Training rows (one per sample) and how to turn a set of rows into a batch; subclasses give `make`."""

    rows: np.ndarray

    def make(self, rows: np.ndarray):
        raise NotImplementedError

    def sample(self, rng: np.random.Generator, batch_size: int):
        """A random batch (with replacement)."""
        return self.make(self.rows[rng.integers(0, len(self.rows), batch_size)])

    def fixed(self, limit: int, batch_size: int = 64) -> list[np.ndarray]:
        """A deterministic evaluation set: `limit` evenly spaced rows, in batches."""
        rows = self.rows[np.linspace(0, len(self.rows) - 1, min(limit, len(self.rows))).astype(int)]
        return [rows[i : i + batch_size] for i in range(0, len(rows), batch_size)]
