"""`svvla train planner`: OpenVLA-OFT's recipe for the `oft` planner on recorded demonstrations.

K-action chunks, L1 regression on actions normalised to [-1, 1] by the training data's q01/q99,
AdamW with warm-up and cosine decay, bf16 autocast on CPU. Validation loss on held-out whole
demonstrations; periodic checkpoints written atomically; rerunning the same command resumes.

Two additions to the recipe, both for a small model trained from scratch on short episodes: the
first `head_steps` actions of a chunk (what BASE-k8 executes, and what every method executes
first) weigh `head_weight` times more in the loss, and an auxiliary L1 term regresses the
instructed object's and target's offsets from the gripper (`svvla.train.privileged`).

The planner's own closed-loop episodes (`own_data`: `svvla data collect --policy P --horizon 1`, a fresh
plan every step) supervise whole chunks with the actions they executed: a chunk learns what the planner
itself goes on to do from that state, which is what a fresh plan later compares it with (chunk life). Only
successful episodes count; in a dynamic scene a state before the perturbation is supervised only up to it.

DAgger episodes (`svvla data collect --policy`) supervise only the first `head_steps` actions of a
chunk: further along, the expert's labels belong to the states the policy went on to visit, not to
the path the expert itself would have taken, so they do not form a chunk the expert would execute.
Their branched states (`--branch-length`) are the exception: there the expert was run on from the
state itself, and its continuation supervises the chunk as far as it reaches.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import Field
from svvla.server.oft import Normalization, OFTConfig, OFTModel, OFTPlanner, tokenize
from svvla.sim.record import collection_file
from svvla.train.chunk_life import chunk_life
from svvla.train.data import (
    Demo,
    SampleSet,
    action_bounds,
    chunk_targets,
    content_hash,
    load_demos,
    normalize,
    observation,
    split_by_demo,
)
from svvla.train.loop import LoopConfig, export_atomic, run_args, run_loop, training_record
from svvla.train.privileged import OFFSET_DIM, goal_offsets

CHUNK_LIFE_DEMOS = 100  # held-out demonstrations the final chunk-life measurement uses (one pass per state)


class PlannerTrainConfig(LoopConfig):
    """Everything that decides a planner training run (stored beside its checkpoint)."""

    data: list[Path]
    out: Path
    own_data: list[Path] = Field(default_factory=list)  # the planner's own closed-loop episodes (`own_demos`)
    model: OFTConfig = Field(default_factory=OFTConfig)
    val_fraction: float = Field(default=0.1, ge=0, lt=1)
    threads: int | None = None
    augment_shift: int = Field(default=4, ge=0)  # random shift of training images by up to this many pixels
    head_steps: int = Field(default=8, ge=0)  # the first actions of a chunk that weigh more
    head_weight: float = Field(default=3.0, ge=1.0)
    aux_weight: float = Field(default=0.5, ge=0.0)  # auxiliary offset loss (needs model.aux_dim and states)
    path_weight: float = Field(default=0.0, ge=0.0)  # L1 of the position path the chunk's deltas add up to
    # L1 between a chunk's actions 1.. and the chunk planned at the next state's actions 0.. (both trained): a
    # planner whose next plan agrees with its chunk has chunks a trigger keeps for longer
    consistency_weight: float = Field(default=0.0, ge=0.0)
    # which states of DAgger episodes are trained on: all (a plain label supervises a chunk's head), or only
    # the branched ones (`svvla data collect --branch-length`), whose whole chunk is the expert's own
    dagger_rows: str = Field(default="all", pattern="^(all|branched)$")
    init: Path | None = None  # start from this exported planner (its architecture and normalisation)
    grow_depth: int = Field(default=0, ge=0)  # with init: this many more transformer layers (`load_grown`)


PlannerBatch = tuple[
    dict[str, torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor
]
"""What `Batches.make` gives: images, words, proprio, targets, offsets, supervised mask, live mask."""


class Batches(SampleSet):
    """Random (demo, step) windows turned into model inputs and normalised chunk targets."""

    def __init__(
        self,
        demos: list[Demo],
        cfg: OFTConfig,
        norm: Normalization,
        shift: int = 0,
        offsets: list[np.ndarray] | None = None,
        head_steps: int = 8,
        dagger_rows: str = "all",
    ) -> None:
        self.demos, self.cfg, self.shift, self.offsets = demos, cfg, shift, offsets

        def kept(demo: Demo, t: int) -> bool:
            return dagger_rows == "all" or demo.driver != "policy" or bool(demo.branches and t in demo.branches)

        self.rows = np.array(
            [(d, t) for d, demo in enumerate(demos) for t in range(len(demo.actions)) if kept(demo, t)]
        )
        self.low, self.high = np.asarray(norm.action_low, np.float32), np.asarray(norm.action_high, np.float32)
        self.pmean, self.pstd = np.asarray(norm.proprio_mean, np.float32), np.asarray(norm.proprio_std, np.float32)
        self.words = [tokenize(d.instruction, cfg.vocab_size, cfg.max_words) for d in demos]
        self.label_steps = head_steps if head_steps > 0 else cfg.chunk_size  # for DAgger episodes

    def sample(self, rng: np.random.Generator, batch_size: int):
        """A random batch; training images are shifted with the same generator (so a resume is exact)."""
        return self.make(self.rows[rng.integers(0, len(self.rows), batch_size)], rng)

    def sample_with_next(self, rng: np.random.Generator, batch_size: int) -> tuple[PlannerBatch, PlannerBatch]:
        """A random batch and the batch of each row's next state in its demonstration (the last state's own
        where there is none: the live mask of the first batch leaves it out)."""
        return self.with_next(self.rows[rng.integers(0, len(self.rows), batch_size)], rng)

    def with_next(self, rows: np.ndarray, rng: np.random.Generator | None = None) -> tuple[PlannerBatch, PlannerBatch]:
        """The batch of `rows` and the batch of each row's next state (`sample_with_next`)."""
        following = np.array([(d, min(t + 1, len(self.demos[d].actions) - 1)) for d, t in rows])
        return self.make(rows, rng), self.make(following, rng)

    def make(self, rows: np.ndarray, rng: np.random.Generator | None = None) -> PlannerBatch:
        """(images, words, proprio, normalised chunk targets, auxiliary offsets or None, the (B, K)
        mask of supervised chunk steps, the (B, K) mask of steps before the demonstration's end)."""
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
        k = self.cfg.chunk_size
        targets = np.stack([chunk_targets(demo, t, k) for demo, (_, t) in zip(demos, rows, strict=True)])
        offsets = (
            torch.from_numpy(np.stack([self.offsets[d][t] for d, t in rows])) if self.offsets is not None else None
        )
        mask = torch.ones(len(rows), k)
        for i, (demo, (_, t)) in enumerate(zip(demos, rows, strict=True)):
            branch = demo.branches.get(int(t)) if demo.branches else None
            if branch is not None:  # the expert's own continuation from this state, as far as it was run
                n = min(len(branch), k)
                targets[i, :n] = branch[:n]
                mask[i, n:] = 0.0
            elif demo.driver == "policy":
                mask[i, self.label_steps :] = 0.0
            elif demo.driver == OWN and demo.perturbation and t < int(demo.perturbation["step"]):
                mask[i, int(demo.perturbation["step"]) - t :] = 0.0  # what it did after an unforeseeable event
        targets = normalize(targets, self.low, self.high)
        ends = torch.tensor([len(demo.actions) - t for demo, (_, t) in zip(demos, rows, strict=True)])
        live = (torch.arange(self.cfg.chunk_size)[None, :] < ends[:, None]).float()
        return images, words, proprio.float(), torch.from_numpy(targets), offsets, mask, live


def random_shift(images: torch.Tensor, shift: int, rng: np.random.Generator) -> torch.Tensor:
    """Each image moved by up to `shift` pixels each way, edges replicated (DrQ's augmentation): the
    policy must read where things are relative to each other, not memorise pixel positions."""
    b, _, h, w = images.shape
    padded = torch.nn.functional.pad(images, (shift,) * 4, mode="replicate")
    dx, dy = rng.integers(0, 2 * shift + 1, (2, b))
    return torch.stack([padded[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(b)])


OWN = "own"
"""`Demo.driver` of the planner's own closed-loop episodes (`own_demos`): whole chunks of what it executed."""


def own_demos(paths: list[Path]) -> list[Demo]:
    """The successful episodes of these `svvla data collect --policy P --horizon 1` folders, their labels
    replaced by the actions that ran (each the planner's fresh plan's first action at that state)."""
    demos: list[Demo] = []
    for path in paths:
        meta_file = collection_file(Path(path))
        meta = json.loads(meta_file.read_text()) if meta_file.is_file() else {}
        if meta.get("policy") is None or meta.get("horizon") != 1:
            raise ValueError(
                f"--own-data {path}: not a closed-loop policy collection (svvla data collect --policy P --horizon 1)"
            )
        demos += [replace(d, actions=d.ran, driver=OWN) for d in load_demos([path]) if d.success]
    if paths and not demos:
        raise ValueError(f"--own-data {', '.join(map(str, paths))}: no successful episode")
    return demos


def chunk_weights(k: int, head_steps: int, head_weight: float) -> torch.Tensor:
    """Per-step loss weights over a chunk, mean 1: the first `head_steps` weigh `head_weight` times
    the rest."""
    w = torch.ones(k)
    w[: min(head_steps, k)] = head_weight
    return w / w.mean()


PATH_DIMS = 3
"""The action dimensions whose path is compared: the position deltas (the gripper is a command, and the
small rotation deltas, widened by their narrow normalisation bounds, would outweigh them)."""


def path_error(pred: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per chunk step, the L1 gap between the position the planned deltas add up to and the one the
    demonstration's add up to (normalised units, mean over x, y, z) (B, K). Executed open loop,
    per-action errors accumulate into this drift; steps outside `mask` add nothing."""
    diff = (pred[..., :PATH_DIMS] - targets[..., :PATH_DIMS]) * mask[..., None]
    return diff.cumsum(1).abs().mean(-1)


def planner_loss(
    model: torch.nn.Module,
    batch,
    weights: torch.Tensor,
    aux_weight: float,
    head_steps: int = 8,
    path_weight: float = 0.0,
    following: PlannerBatch | None = None,
    consistency_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Weighted chunk L1 (+ `aux_weight` x offset L1, + `path_weight` x integrated-path L1, + with the
    batch of the next states `consistency_weight` x the L1 between each chunk's actions 1.. and the next
    state's chunk's 0..); also the plain terms (the whole chunk's L1, its first `head_steps` actions' L1,
    the path's, the offsets', the consistency's), for logging."""
    images, words, proprio, targets, offsets, mask, live = batch
    use_aux = aux_weight > 0 and offsets is not None
    out = model(images, words, proprio, with_aux=use_aux)
    pred = out[0].float()
    err = (pred - targets).abs().mean(-1)  # (B, K)
    head = max(head_steps, 1)
    walked = mask * live  # the path is the demonstration's only up to its end (past it, its last action repeats)
    path = path_error(pred, targets, walked)
    terms = {
        "l1": (err * mask).sum() / mask.sum(),
        "l1_head": (err * mask)[:, :head].sum() / mask[:, :head].sum().clamp(min=1.0),
        "path_l1": (path * walked).sum() / walked.sum().clamp(min=1.0),
    }
    loss = (err * weights * mask).sum() / (weights * mask).sum()
    if path_weight > 0:
        loss = loss + path_weight * terms["path_l1"]
    if use_aux:
        terms["aux_l1"] = (out[2].float() - offsets).abs().mean()
        loss = loss + aux_weight * terms["aux_l1"]
    if following is not None and consistency_weight > 0:
        images2, words2, proprio2 = following[:3]
        upcoming = model(images2, words2, proprio2, with_aux=False)[0].float()
        gap = (pred[:, 1:] - upcoming[:, :-1]).abs().mean(-1)  # (B, K-1)
        both = live[:, 1:]  # the next state exists, and the action compared lies before the demonstration's end
        terms["consistency_l1"] = (gap * both).sum() / both.sum().clamp(min=1.0)
        loss = loss + consistency_weight * terms["consistency_l1"]
    return loss, terms


def evaluate(
    model: torch.nn.Module,
    batches: Batches,
    weights: torch.Tensor,
    aux_weight: float,
    head_steps: int = 8,
    path_weight: float = 0.0,
) -> dict[str, float]:
    """Held-out plain chunk L1 (`val_l1`), L1 of the head of the chunk, of the position path
    (`val_path_l1`) and of the auxiliary offsets, over `batches.fixed()` (the caller sets eval mode and
    autocast)."""
    sums: dict[str, float] = {}
    total = 0
    for rows in batches.fixed(512):
        _, terms = planner_loss(model, batches.make(rows), weights, aux_weight, head_steps, path_weight)
        for name, value in terms.items():
            sums[name] = sums.get(name, 0.0) + value.item() * len(rows)
        total += len(rows)
    return {f"val_{name}": value / total for name, value in sums.items()}


def train_planner(cfg: PlannerTrainConfig, command: str = "", log: Callable[[str], None] = print) -> Path:
    """Train (or resume) and export `cfg.out/planner`; returns that checkpoint folder."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    cfg.out.mkdir(parents=True, exist_ok=True)
    demos = load_demos(cfg.data) + own_demos(cfg.own_data)
    train, val = split_by_demo(demos, cfg.val_fraction, cfg.seed)
    init = OFTPlanner.load(cfg.init) if cfg.init is not None else None
    if cfg.grow_depth and init is None:
        raise ValueError("--grow-depth needs --init (the planner to grow)")
    if init is not None:  # fine-tuning (e.g. on DAgger data) keeps the space the model was trained in
        if deeper(init.cfg, cfg.grow_depth) != cfg.model:
            raise ValueError(f"--init {cfg.init} (grown by {cfg.grow_depth} layers) has another architecture")
        norm = init.norm
    else:
        low, high = action_bounds(train)
        proprio = np.concatenate([d.proprio for d in train])
        norm = Normalization(
            action_low=tuple(map(float, low)),
            action_high=tuple(map(float, high)),
            proprio_mean=tuple(map(float, proprio.mean(0))),
            proprio_std=tuple(map(float, np.maximum(proprio.std(0), 1e-3))),
        )
    aux = cfg.aux_weight > 0 and cfg.model.aux_dim > 0
    if aux:
        if cfg.model.aux_dim != OFFSET_DIM:
            raise ValueError(
                f"the auxiliary loss regresses {OFFSET_DIM} offsets; the model has aux_dim {cfg.model.aux_dim}"
            )
        log("recovering object and target positions from the recorded states (auxiliary targets)")
    train_b = Batches(
        train,
        cfg.model,
        norm,
        cfg.augment_shift,
        replayed_offsets(train) if aux else None,
        head_steps=cfg.head_steps,
        dagger_rows=cfg.dagger_rows,
    )
    val_b: Batches | None = None
    if val:
        val_offsets = replayed_offsets(val) if aux else None
        val_b = Batches(val, cfg.model, norm, 0, val_offsets, head_steps=cfg.head_steps, dagger_rows=cfg.dagger_rows)
    weights = chunk_weights(cfg.model.chunk_size, cfg.head_steps, cfg.head_weight)
    aux_weight = cfg.aux_weight if aux else 0.0
    torch.manual_seed(cfg.seed)
    model = OFTModel(cfg.model)
    init_record = None
    if init is not None:
        load_grown(model, init.model)
        log(f"weights initialised from {cfg.init}" + (f", {cfg.grow_depth} layers added" if cfg.grow_depth else ""))
        # the lineage travels with the weights: how the starting point was trained (minus its curve)
        init_record = json.loads((cfg.init / "config.json").read_text()).get("training")
        if init_record is not None:
            init_record = {k: v for k, v in init_record.items() if k != "history"}
    n_params = sum(p.numel() for p in model.parameters())
    log(
        f"planner {n_params / 1e6:.2f} M parameters; {len(train)} train / {len(val)} val demonstrations "
        f"({sum(d.driver == 'policy' for d in demos)} of them DAgger episodes, "
        f"{sum(d.driver == OWN for d in demos)} its own closed loop), "
        f"{len(train_b.rows)} train windows; {cfg.steps} steps of batch {cfg.batch_size}"
    )
    target = cfg.out / "planner"

    def export(history: list[dict], step: int, **fields: Any) -> None:
        vals = [h["val_l1"] for h in history if "val_l1" in h]
        record = training_record(
            cfg,
            command,
            step,
            history,
            data=[str(p) for p in cfg.data],
            own_data=[str(p) for p in cfg.own_data],
            data_sha256=data_sha256,
            demonstrations=len(demos),
            train_demonstrations=len(train),
            val_demonstrations=len(val),
            final_val_l1=vals[-1] if vals else None,
            init=str(cfg.init) if cfg.init is not None else None,
            init_training=init_record,
            **fields,
        )
        extra = {"training": record}
        export_atomic(target, lambda folder: OFTPlanner(model, norm, trained=True).save(folder, extra=extra))

    data_sha256 = content_hash([*cfg.data, *cfg.own_data])
    history = run_loop(
        model,
        cfg.out,
        cfg,
        identity={"trainer": "planner"},
        sample=(lambda rng: train_b.sample_with_next(rng, cfg.batch_size))
        if cfg.consistency_weight > 0
        else (lambda rng: (train_b.sample(rng, cfg.batch_size), None)),
        loss_fn=lambda m, pair: planner_loss(
            m, pair[0], weights, aux_weight, cfg.head_steps, cfg.path_weight, pair[1], cfg.consistency_weight
        )[0],
        evaluate=(lambda m: evaluate(m, val_b, weights, aux_weight, cfg.head_steps, cfg.path_weight))
        if val_b is not None
        else None,
        log=log,
        on_checkpoint=lambda step, history: export(history, step),
        command=command,
    )
    life = None
    if val:  # how long its chunks stay what a fresh plan would do: what a verifier can save (chunk_life.py)
        planner = OFTPlanner(model, norm, trained=True)
        episodes = [[observation(d, t) for t in range(len(d.actions))] for d in val[:CHUNK_LIFE_DEMOS]]
        low, high = np.asarray(norm.action_low), np.asarray(norm.action_high)
        life = chunk_life(lambda obs: planner.plan(obs).actions, episodes, low, high)
        log(
            f"chunk life on {len(episodes)} held-out demonstrations: {life['chunk_life_mean']:.1f} actions on average "
            f"({life['chunk_life_censored']:.0%} censored); alive at 8 / 16 / 24 actions: "
            f"{life['alive_at_8']:.0%} / {life['alive_at_16']:.0%} / {life['alive_at_24']:.0%}; "
            f"one-step deviation {life['one_step_deviation']:.3f}"
        )
    export(history, cfg.steps, chunk_life=life)
    vals = [h["val_l1"] for h in history if "val_l1" in h]
    log(f"planner checkpoint written to {target}" + (f" (val L1 {vals[-1]:.4f})" if vals else ""))
    return target


def deeper(cfg: OFTConfig, extra: int) -> OFTConfig:
    """`cfg` with `extra` more transformer layers."""
    return cfg.model_copy(update={"depth": cfg.depth + extra})


def load_grown(model: OFTModel, source: OFTModel) -> None:
    """Copy `source` into `model`, which may have more transformer layers. They go in just below the top
    layer and start as the identity (attention and MLP output projections zeroed), so the grown planner
    computes exactly the actions and the F0 (second-to-top layer) that `source` does; training then adds
    capacity without first undoing a random initialisation, and a verifier of `source` still applies."""
    extra = model.cfg.depth - source.cfg.depth
    if extra < 0 or deeper(source.cfg, extra) != model.cfg:
        raise ValueError("the model must be the source architecture with zero or more extra layers")
    top = source.cfg.depth - 1
    state = {}
    for key, value in source.state_dict().items():
        if key.startswith(f"layers.{top}."):
            key = f"layers.{top + extra}." + key[len(f"layers.{top}.") :]
        state[key] = value
    missing, unexpected = model.load_state_dict(state, strict=False)
    new = {f"layers.{i}." for i in range(top, top + extra)}
    if unexpected or any(not any(k.startswith(prefix) for prefix in new) for k in missing):
        raise ValueError(f"weights do not fit: missing {missing}, unexpected {unexpected}")
    with torch.no_grad():
        for layer in list(model.layers)[top : top + extra]:
            for proj in (layer.self_attn.out_proj, layer.linear2):
                proj.weight.zero_()
                proj.bias.zero_()


def replayed_offsets(demos: list[Demo]) -> list[np.ndarray]:
    """Auxiliary targets of every demonstration (one replay environment per suite)."""
    from svvla.sim.env import TabletopEnv

    envs: dict[str, TabletopEnv] = {}
    out = []
    for demo in demos:
        if demo.states is None or not demo.suite:
            raise ValueError("the auxiliary loss needs recorded states and suite names; pass --aux-weight 0")
        if demo.suite not in envs:
            envs[demo.suite] = TabletopEnv(demo.suite, render_images=False)
        out.append(goal_offsets(demo.suite, demo.task, demo.seed, demo.states, envs[demo.suite], demo.perturbation))
    for env in envs.values():
        env.close()
    return out


def main_args(args, argv: list[str]) -> int:
    """Entry from `svvla train planner`."""
    try:
        if args.model_config:
            model = OFTConfig.model_validate_json(args.model_config.read_text())
        elif args.init:  # fine-tuning keeps the starting planner's architecture (grown on request)
            model = deeper(OFTPlanner.config_of(args.init), args.grow_depth)
        else:
            model = OFTConfig()
        cfg = PlannerTrainConfig(
            model=model,
            augment_shift=args.augment_shift,
            head_steps=args.head_steps,
            head_weight=args.head_weight,
            path_weight=args.path_weight,
            consistency_weight=args.consistency_weight,
            dagger_rows=args.dagger_rows,
            own_data=args.own_data,
            aux_weight=args.aux_weight,
            init=args.init,
            grow_depth=args.grow_depth,
            **run_args(args),
        )
        train_planner(cfg, command=" ".join(["svvla", *argv]), log=lambda s: print(s, flush=True))
    except (ValueError, OSError) as exc:
        print(f"svvla train planner: {exc}", file=sys.stderr)
        return 2
    return 0
