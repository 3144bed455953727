"""`svvla train verifier`: the paper's verifier training (Sec. 3.3) against a frozen planner.

For windows starting at t0 (every `window_stride` steps of every demonstration) the planner runs
once on the observation at t0; its F0 (and its chunk, for the "trust the plan" baseline) are cached.
The verifier then learns (I_{t0+t}, F0(t0)) -> the demonstrated action at t0+t, t = 1 .. K-1, with
L1 on actions normalised by the planner's own bounds (the space the deviation rule compares in).
The image encoder is trained jointly from scratch: no ImageNet weights can be had here, and the
planner's frames are the only images the verifier will ever see.

`reference="planner"` swaps the target for the frozen planner's own first action at t0+t (what a
replan there would execute), so E_t measures how far the stale plan is from a fresh one: the
question the replan decision asks, with the planner's own error taken out of it.

A plan-aware verifier (`--plan`, `VerifierConfig.use_plan`) also gets the cached planned action at
t0+t and learns the correction it needs toward the same target.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field
from svvla.client.errors import PlannerException
from svvla.client.verifier import VIT_TINY, TorchVerifier, VerifierConfig, VerifierModel, load_timm_vit
from svvla.protocol.identity import PlannerIdentity
from svvla.server.oft import OFTPlanner
from svvla.server.planner import Planner
from svvla.train.data import Demo, SampleSet, content_hash, load_demos, normalize, observation, split_by_demo
from svvla.train.loop import LoopConfig, export_atomic, run_args, run_loop, training_record
from svvla.train.served import ServedPlanner

T_BUCKETS = ((1, 8), (8, 16), (16, 32), (32, 64))


class VerifierTrainConfig(LoopConfig):
    """Everything that decides a verifier training run."""

    data: list[Path]
    out: Path
    planner: Path | None = None  # an exported planner, loaded here
    planner_connect: list[str] = Field(default_factory=list)  # or a planner service's endpoints (ServedPlanner)
    planner_model: str = "oft"  # the model name the service serves (with planner_connect)
    verifier: VerifierConfig | None = None  # default: the standard verifier sized to the planner's F0
    window_stride: int = Field(default=4, ge=1)
    val_fraction: float = Field(default=0.1, ge=0, lt=1)
    threads: int | None = None
    encoder_weights: Path | None = None  # timm-format ViT weights to start the encoder from
    freeze_encoder: bool = False  # the paper's frozen ViT-Tiny (needs encoder_weights)
    lr: float = 8e-4  # paper Sec. 4.2
    batch_size: int = 64
    reference: Literal["expert", "planner"] = "expert"  # the target: the demonstrated action (paper) or a fresh plan's


def fresh_actions(demos: list[Demo], planner: Planner, batch: int = 32) -> list[np.ndarray]:
    """The planner's first action at every state of every demonstration: what a replan there would do."""
    obs = [(d, t) for d, demo in enumerate(demos) for t in range(len(demo.actions))]
    first = []
    for i in range(0, len(obs), batch):
        first.append(planner.plan([observation(demos[d], t) for d, t in obs[i : i + batch]]).actions[:, 0])
    empty = np.zeros((0, planner.spec().action_dim), np.float32)
    flat = np.concatenate(first).astype(np.float32) if first else empty
    return np.split(flat, np.cumsum([len(demo.actions) for demo in demos])[:-1])


CACHE_BLOCK = 256  # windows per cached shard of planner outputs


class Windows(SampleSet):
    """Cached planner outputs per window and the (window, t) samples drawn from them."""

    def __init__(
        self,
        demos: list[Demo],
        planner: Planner,
        camera: str,
        stride: int,
        reference: Literal["expert", "planner"] = "expert",
        cache: Path | None = None,
        log: Callable[[str], None] | None = None,
    ) -> None:
        """`cache`: a folder keeping the planner's outputs in shards of `CACHE_BLOCK` windows, so an
        interrupted run computes only what is missing (it belongs to one run folder: one planner, data
        and stride)."""
        self.demos, self.camera = demos, camera
        # the action each state's target is: the demonstration's label, or a fresh plan's first action
        self.targets = [d.actions for d in demos] if reference == "expert" else fresh_actions(demos, planner)
        spec = planner.spec()
        k = spec.chunk_size
        self.starts = [(d, t0) for d, demo in enumerate(demos) for t0 in range(0, len(demo.actions) - 1, stride)]
        self.low = np.asarray(spec.action_low, np.float32)
        self.high = np.asarray(spec.action_high, np.float32)
        contexts, plans = [], []
        for b, i in enumerate(range(0, len(self.starts), CACHE_BLOCK)):
            shard = cache / f"shard-{b:05d}.npz" if cache is not None else None
            if shard is not None and shard.exists():
                with np.load(shard) as f:
                    contexts.append(f["contexts"])
                    plans.append(f["plans"])
                continue
            block_c, block_p = [], []
            for j in range(i, min(i + CACHE_BLOCK, len(self.starts)), 32):
                obs = [observation(demos[d], t0) for d, t0 in self.starts[j : min(j + 32, i + CACHE_BLOCK)]]
                out = planner.plan(obs)
                block_c.append(out.contexts.astype(np.float32))
                block_p.append(normalize(out.actions, self.low, self.high).astype(np.float32))
            contexts.append(np.concatenate(block_c))
            plans.append(np.concatenate(block_p))
            if shard is not None:
                shard.parent.mkdir(parents=True, exist_ok=True)
                tmp = shard.with_suffix(".tmp.npz")
                np.savez(tmp, contexts=contexts[-1], plans=plans[-1])
                os.replace(tmp, shard)
            if log is not None:
                log(f"planner outputs: {min(i + CACHE_BLOCK, len(self.starts))}/{len(self.starts)} windows")
        self.contexts = np.concatenate(contexts).astype(np.float32)
        self.plans = np.concatenate(plans)  # (W, K, A), normalised
        self.rows = np.array(
            [(w, t) for w, (d, t0) in enumerate(self.starts) for t in range(1, k) if t0 + t < len(demos[d].actions)]
        )

    def make(self, rows: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, np.ndarray, np.ndarray]:
        frames, targets = [], []
        for w, t in rows:
            d, t0 = self.starts[w]
            frames.append(self.demos[d].images[self.camera][t0 + t])
            targets.append(self.targets[d][t0 + t])
        images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float().div_(255.0)
        target = normalize(np.stack(targets), self.low, self.high)
        planned = self.plans[rows[:, 0], rows[:, 1]]
        return images, torch.from_numpy(self.contexts[rows[:, 0]]), torch.from_numpy(target), planned, rows[:, 1]


def _predict(model: VerifierModel, batch) -> torch.Tensor:
    images, context, _, planned, _ = batch
    return model(*model.inputs(images, context, torch.from_numpy(planned))).float()


def _l1(model: VerifierModel, batch) -> torch.Tensor:
    return (_predict(model, batch) - batch[2]).abs().mean()


def evaluate(model: VerifierModel, windows: Windows) -> dict[str, float]:
    """Verifier L1 and the planned action's own L1 to the demonstration, overall and by t bucket."""
    err_v, err_p, ts = [], [], []
    for rows in windows.fixed(2048):
        batch = windows.make(rows)
        _, _, target, planned, t = batch
        pred = _predict(model, batch)
        err_v.append((pred - target).abs().mean(1).numpy())
        err_p.append(np.abs(planned - target.numpy()).mean(1))
        ts.append(t)
    ev, ep, t = np.concatenate(err_v), np.concatenate(err_p), np.concatenate(ts)
    out = {"val_l1": float(ev.mean()), "val_plan_l1": float(ep.mean())}
    for lo, hi in T_BUCKETS:
        sel = (t >= lo) & (t < hi)
        if sel.any():
            out[f"t{lo}-{hi - 1}"] = {
                "verifier_l1": round(float(ev[sel].mean()), 5),
                "plan_l1": round(float(ep[sel].mean()), 5),
                "n": int(sel.sum()),
            }
    return out


def _file_hash(folder: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(folder.iterdir()):
        if path.is_file():
            h.update(path.read_bytes())
    return h.hexdigest()


def _outputs_cache(cfg: VerifierTrainConfig, key: dict) -> Path:
    """The run folder's cache of planner outputs, made for `key` (planner, data) and this run's windows;
    refused, not mixed, when an earlier run made it for others."""
    cache = cfg.out / "planner-outputs"
    want = {**key, "window_stride": cfg.window_stride, "val_fraction": cfg.val_fraction, "seed": cfg.seed}
    stamp = cache / "made-for.json"
    if stamp.exists():
        if json.loads(stamp.read_text()) != json.loads(json.dumps(want)):
            raise ValueError(f"{cache} holds another planner's or data's outputs; use a new --out")
    else:
        cache.mkdir(parents=True, exist_ok=True)
        stamp.write_text(json.dumps(want, indent=2))
    return cache


def open_planner(cfg: VerifierTrainConfig) -> Planner:
    """The planner `cfg` trains against: the exported one it names, or the service it connects to."""
    if (cfg.planner is None) == (not cfg.planner_connect):
        raise ValueError("give the planner to train against: --planner FOLDER or --planner-connect ENDPOINT")
    if cfg.planner is not None:
        return OFTPlanner.load(cfg.planner)
    return ServedPlanner(cfg.planner_connect, model=cfg.planner_model)


def train_verifier(
    cfg: VerifierTrainConfig,
    command: str = "",
    log: Callable[[str], None] = print,
    planner: Planner | None = None,
) -> Path:
    """Train (or resume) and export `cfg.out/verifier`; returns that checkpoint folder. `planner`: the one
    `cfg` names, already opened (`open_planner`; else it is opened here, and closed at the end)."""
    if planner is not None:
        return _train_verifier(cfg, command, log, planner)
    opened = open_planner(cfg)
    try:
        return _train_verifier(cfg, command, log, opened)
    finally:
        if isinstance(opened, ServedPlanner):
            opened.close()


def _train_verifier(cfg: VerifierTrainConfig, command: str, log: Callable[[str], None], planner: Planner) -> Path:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    cfg.out.mkdir(parents=True, exist_ok=True)
    spec = planner.spec()
    identity = PlannerIdentity.of(spec)
    vcfg = cfg.verifier or VerifierConfig(image_size=spec.image_shapes["agentview"][0], context_dim=spec.context_dim)
    if vcfg.use_context and vcfg.context_dim != spec.context_dim:
        raise ValueError(f"verifier context_dim {vcfg.context_dim} != planner F0 size {spec.context_dim}")
    demos = load_demos(cfg.data)
    train, val = split_by_demo(demos, cfg.val_fraction, cfg.seed)
    log(
        f"caching the outputs of planner {identity} for {len(train) + len(val)} demonstrations (every "
        f"{cfg.window_stride} steps" + ("; and at every state, the target" if cfg.reference == "planner" else "") + ")"
    )
    planner_sha256 = _file_hash(cfg.planner) if cfg.planner is not None else None
    run_identity = {"trainer": "verifier", "planner_sha256": planner_sha256, "planner": identity.to_json()}
    data_sha256 = content_hash(cfg.data)
    cache = _outputs_cache(cfg, {**run_identity, "data_sha256": data_sha256})
    train_w = Windows(train, planner, vcfg.camera, cfg.window_stride, cfg.reference, cache / "train", log)
    val_w = Windows(val, planner, vcfg.camera, cfg.window_stride, cfg.reference, cache / "val", log) if val else None
    torch.manual_seed(cfg.seed)
    model = VerifierModel(vcfg)
    if cfg.freeze_encoder and cfg.encoder_weights is None:
        raise ValueError("--freeze-encoder needs --encoder-weights (a frozen random encoder sees nothing)")
    if cfg.encoder_weights is not None:
        if model.encoder is None:
            raise ValueError("--encoder-weights with --no-image: there is no encoder to load")
        unused = load_timm_vit(model.encoder, cfg.encoder_weights)
        log(f"encoder initialised from {cfg.encoder_weights} (ignored: {', '.join(unused) or 'nothing'})")
        if cfg.freeze_encoder:
            model.encoder.requires_grad_(False)
    log(
        f"verifier {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters "
        f"(image {'on' if vcfg.use_image else 'off'}, F0 {'on' if vcfg.use_context else 'off'}"
        f"{', planned action on' if vcfg.use_plan else ''}); "
        f"{len(train_w.rows)} train samples from {len(train_w.starts)} windows"
    )
    target = cfg.out / "verifier"

    def export(history: list[dict], step: int) -> dict | None:
        last_eval = next((h for h in reversed(history) if "val_l1" in h), None)
        record = training_record(
            cfg,
            command,
            step,
            history,
            planner=str(cfg.planner) if cfg.planner is not None else f"served at {', '.join(cfg.planner_connect)}",
            planner_sha256=planner_sha256,
            planner_identity=identity.to_json(),
            data=[str(p) for p in cfg.data],
            data_sha256=data_sha256,
            train_demonstrations=len(train),
            val_demonstrations=len(val),
            final_eval=last_eval,
        )
        extra = {"training": record}
        export_atomic(target, lambda folder: TorchVerifier(model, trained=True).save(folder, extra=extra))
        return last_eval

    history = run_loop(
        model,
        cfg.out,
        cfg,
        identity=run_identity,
        sample=lambda rng: train_w.sample(rng, cfg.batch_size),
        loss_fn=_l1,
        evaluate=(lambda m: evaluate(m, val_w)) if val_w is not None else None,
        log=log,
        on_checkpoint=lambda step, history: export(history, step),
        command=command,
    )
    last_eval = export(history, cfg.steps)
    log(
        f"verifier checkpoint written to {target}"
        + (
            f" (val L1 {last_eval['val_l1']:.4f}; the plan's own L1 {last_eval['val_plan_l1']:.4f})"
            if last_eval
            else ""
        )
    )
    return target


def main_args(args, argv: list[str]) -> int:
    """Entry from `svvla train verifier`."""
    planner: Planner | None = None
    try:
        cfg = VerifierTrainConfig(
            planner=args.planner,
            planner_connect=args.planner_connect,
            planner_model=args.planner_model,
            **run_args(args),
        )
        planner = open_planner(cfg)
        spec = planner.spec()
        vcfg = VerifierConfig(
            image_size=spec.image_shapes[args.camera][0],
            camera=args.camera,
            context_dim=spec.context_dim,
            use_context=not args.no_context,
            use_image=not args.no_image,
            use_plan=args.plan,
            **(VIT_TINY if args.vit_tiny else {}),
        )
        cfg = cfg.model_copy(
            update={
                "verifier": vcfg,
                "window_stride": args.window_stride,
                "encoder_weights": args.encoder_weights,
                "freeze_encoder": args.freeze_encoder,
                "reference": args.reference,
            }
        )
        train_verifier(cfg, command=" ".join(["svvla", *argv]), log=lambda s: print(s, flush=True), planner=planner)
    except (ValueError, OSError, PlannerException) as exc:
        print(f"svvla train verifier: {exc}", file=sys.stderr)
        return 2
    finally:
        if isinstance(planner, ServedPlanner):
            planner.close()
    return 0
