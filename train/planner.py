"""`svvla train planner`: OpenVLA-OFT's recipe for the `oft` planner on recorded demonstrations.

K-action chunks, L1 regression on actions normalised to [-1, 1] by the training data's q01/q99,
AdamW with warm-up and cosine decay, bf16 autocast on CPU. Validation loss on held-out whole
demonstrations; periodic checkpoints written atomically; rerunning the same command resumes.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from pydantic import Field
from svvla.server.oft import Normalization, OFTConfig, OFTModel, OFTPlanner, tokenize
from svvla.train.data import (
    Demo,
    SampleSet,
    action_bounds,
    chunk_targets,
    content_hash,
    load_demos,
    normalize,
    split_by_demo,
)
from svvla.train.loop import LoopConfig, export_atomic, run_args, run_loop, training_record


class PlannerTrainConfig(LoopConfig):
    """Everything that decides a planner training run (stored beside its checkpoint)."""

    data: list[Path]
    out: Path
    model: OFTConfig = Field(default_factory=OFTConfig)
    val_fraction: float = Field(default=0.1, ge=0, lt=1)
    threads: int | None = None
    augment_shift: int = Field(default=0, ge=0)  # random shift of training images by up to this many pixels


class Batches(SampleSet):
    """Random (demo, step) windows turned into model inputs and normalised chunk targets."""

    def __init__(self, demos: list[Demo], cfg: OFTConfig, norm: Normalization, shift: int = 0) -> None:
        self.demos, self.cfg, self.shift = demos, cfg, shift
        self.rows = np.array([(d, t) for d, demo in enumerate(demos) for t in range(len(demo.actions))])
        self.low, self.high = np.asarray(norm.action_low, np.float32), np.asarray(norm.action_high, np.float32)
        self.pmean, self.pstd = np.asarray(norm.proprio_mean, np.float32), np.asarray(norm.proprio_std, np.float32)
        self.words = [tokenize(d.instruction, cfg.vocab_size, cfg.max_words) for d in demos]

    def sample(self, rng: np.random.Generator, batch_size: int):
        """A random batch; training images are shifted with the same generator (so a resume is exact)."""
        return self.make(self.rows[rng.integers(0, len(self.rows), batch_size)], rng)

    def make(
        self, rows: np.ndarray, rng: np.random.Generator | None = None
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor]:
        demos = [self.demos[d] for d, _ in rows]
        images = {
            cam: torch.from_numpy(np.stack([demo.images[cam][t] for demo, (_, t) in zip(demos, rows, strict=True)]))
            .permute(0, 3, 1, 2)
            .float()
            .div_(255.0)
            for cam in self.cfg.cameras
        }
        if self.shift and rng is not None:
            images = {cam: random_shift(img, self.shift, rng) for cam, img in images.items()}
        words = torch.tensor([self.words[d] for d, _ in rows], dtype=torch.long)
        proprio = torch.from_numpy(
            (np.stack([demo.proprio[t] for demo, (_, t) in zip(demos, rows, strict=True)]) - self.pmean) / self.pstd
        )
        targets = np.stack(
            [
                normalize(chunk_targets(demo, t, self.cfg.chunk_size), self.low, self.high)
                for demo, (_, t) in zip(demos, rows, strict=True)
            ]
        )
        return images, words, proprio.float(), torch.from_numpy(targets)


def random_shift(images: torch.Tensor, shift: int, rng: np.random.Generator) -> torch.Tensor:
    """Each image moved by up to `shift` pixels each way, edges replicated (DrQ's augmentation): the
    policy must read where things are relative to each other, not memorise pixel positions."""
    b, _, h, w = images.shape
    padded = torch.nn.functional.pad(images, (shift,) * 4, mode="replicate")
    dx, dy = rng.integers(0, 2 * shift + 1, (2, b))
    return torch.stack([padded[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(b)])


def _l1(model: torch.nn.Module, batch) -> torch.Tensor:
    images, words, proprio, targets = batch
    actions, _ = model(images, words, proprio)
    return (actions.float() - targets).abs().mean()


def evaluate(model: torch.nn.Module, batches: Batches) -> float:
    """Mean L1 over `batches.fixed()` (the caller sets eval mode and autocast)."""
    losses = [(_l1(model, batches.make(rows)).item(), len(rows)) for rows in batches.fixed(512)]
    return sum(loss * n for loss, n in losses) / sum(n for _, n in losses)


def train_planner(cfg: PlannerTrainConfig, command: str = "", log: Callable[[str], None] = print) -> Path:
    """Train (or resume) and export `cfg.out/planner`; returns that checkpoint folder."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    cfg.out.mkdir(parents=True, exist_ok=True)
    demos = load_demos(cfg.data)
    train, val = split_by_demo(demos, cfg.val_fraction, cfg.seed)
    low, high = action_bounds(train)
    proprio = np.concatenate([d.proprio for d in train])
    norm = Normalization(
        action_low=tuple(map(float, low)),
        action_high=tuple(map(float, high)),
        proprio_mean=tuple(map(float, proprio.mean(0))),
        proprio_std=tuple(map(float, np.maximum(proprio.std(0), 1e-3))),
    )
    train_b = Batches(train, cfg.model, norm, shift=cfg.augment_shift)
    val_b = Batches(val, cfg.model, norm) if val else None
    torch.manual_seed(cfg.seed)
    model = OFTModel(cfg.model)
    n_params = sum(p.numel() for p in model.parameters())
    log(
        f"planner {n_params / 1e6:.2f} M parameters; {len(train)} train / {len(val)} val demonstrations, "
        f"{len(train_b.rows)} train windows; {cfg.steps} steps of batch {cfg.batch_size}"
    )
    target = cfg.out / "planner"

    def export(history: list[dict], step: int) -> None:
        vals = [h["val_l1"] for h in history if "val_l1" in h]
        record = training_record(
            cfg,
            command,
            step,
            history,
            data=[str(p) for p in cfg.data],
            data_sha256=data_sha256,
            demonstrations=len(demos),
            train_demonstrations=len(train),
            val_demonstrations=len(val),
            final_val_l1=vals[-1] if vals else None,
        )
        extra = {"training": record}
        export_atomic(target, lambda folder: OFTPlanner(model, norm, trained=True).save(folder, extra=extra))

    data_sha256 = content_hash(cfg.data)
    history = run_loop(
        model,
        cfg.out,
        cfg,
        identity={"trainer": "planner"},
        sample=lambda rng: train_b.sample(rng, cfg.batch_size),
        loss_fn=_l1,
        evaluate=(lambda m: {"val_l1": evaluate(m, val_b)}) if val_b is not None else None,
        log=log,
        on_checkpoint=lambda step, history: export(history, step),
    )
    export(history, cfg.steps)
    vals = [h["val_l1"] for h in history if "val_l1" in h]
    log(f"planner checkpoint written to {target}" + (f" (val L1 {vals[-1]:.4f})" if vals else ""))
    return target


def main_args(args, argv: list[str]) -> int:
    """Entry from `svvla train planner`."""
    try:
        model = OFTConfig.model_validate_json(args.model_config.read_text()) if args.model_config else OFTConfig()
        cfg = PlannerTrainConfig(model=model, augment_shift=args.augment_shift, **run_args(args))
        train_planner(cfg, command=" ".join(["svvla", *argv]), log=lambda s: print(s, flush=True))
    except (ValueError, OSError) as exc:
        print(f"svvla train planner: {exc}", file=sys.stderr)
        return 2
    return 0
