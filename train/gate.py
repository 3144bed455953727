"""`svvla train gate`: the replan gate (`svvla.client.gate`) on the planner's labelled rollouts.

Loss: binary cross-entropy of P(E*_t > tau) for every tau of the gate's heads, plus L1 on E*_t
itself (a dense signal that shapes the features the thresholds share), plus, with `--correct`, L1 of
the correction head's estimate of the fresh plan's normalised a_0 (what the edge executes instead of
the stale a_t between replans); with `label="corrected"` the replan heads learn instead where the
deviation the correction leaves exceeds tau, and with `label="benefit"` where a replan would bring the
next `label_horizon` actions closer to the scripted expert's course from the state by more than tau
(`replan_benefit`), and with `label="arm"` where the arm's dimensions alone deviate by more than tau
(`arm_deviation`: the gripper command is the correction head's to set, and one step's difference in when a
chunk and a fresh plan open or close it is no reason to call the planner). `init` fine-tunes an exported
gate. Held-out rollouts (whole episodes, `--val-fraction`) give the AUC per tau while it trains. At the
end, the calibration rollouts (other seeds, never trained on) give the threshold for each (tau, miss
rate) and the report: the gate's ROC AUC against the fresh-plan decision beside the paper-style verifier's (when
the calibration rollouts recorded its E_t), and the share of states each threshold would replan at.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field
from svvla.client.gate import TAUS, GateConfig, GateModel, TorchGate, calibrate, lookahead, roc_auc
from svvla.train.data import SampleSet, content_hash
from svvla.train.loop import LoopConfig, export_atomic, run_args, run_loop, training_record
from svvla.train.rollouts import rollouts_planner

MISS_RATES = (0.05, 0.1, 0.2, 0.3, 0.4)
CAMERAS = ("agentview", "wrist")
PATCH_GRID = 8
"""Patches per image side of a gate made by default: its patch is the frames' size / 8 (64 px: 8, 128 px: 16)."""


class GateTrainConfig(LoopConfig):
    """Everything that decides a gate training run."""

    data: list[Path]  # `svvla data rollouts` folders
    calibration: list[Path]  # rollout folders of other seeds, for the thresholds and the report
    out: Path
    gate: GateConfig | None = None
    val_fraction: float = Field(default=0.1, ge=0, lt=1)
    threads: int | None = None
    lr: float = 5e-4
    miss_rates: tuple[float, ...] = MISS_RATES
    correct: bool = False  # train a correction head (the rollouts must record the fresh plans' a_0)
    # what a replan is needed for: the stale a_t's deviation from the fresh plan, or (with a correction
    # head) the deviation left after correcting, so the gate replans only what the correction cannot fix
    # or (benefit) how much nearer the expert's course a fresh plan's next actions keep the gripper than the
    # stale chunk's do: a replan is needed where it buys something, not where two plans merely differ
    # or (arm) the stale a_t's deviation over the arm's dimensions, the gripper left out
    label: Literal["stale", "corrected", "benefit", "arm"] = "stale"
    label_horizon: int = Field(default=8, ge=1)  # with label="benefit": actions ahead it compares
    taus: tuple[float, ...] | None = None  # the replan heads' thresholds (default: --init's, or TAUS)
    # E*_t averaged over this many consecutive states of the same chunk (as many as the rollout ran it for): a
    # replan is needed where the chunk and the fresh plans part for a while, not where one fresh plan jitters
    label_window: int = Field(default=1, ge=1)
    # start from this exported gate (fine-tune): the same architecture, or one that differs only in image
    # size and patch with the same patch grid (its patch embedding is widened, `widened_patches`)
    init: Path | None = None


def widened_patches(state: dict[str, torch.Tensor], src: GateConfig, dst: GateConfig) -> dict[str, torch.Tensor]:
    """`src`'s weights for a gate of `dst`'s image size whose patches are `f` times wider on the same grid.

    Each patch kernel is spread over f x f pixels at 1/f^2 of its weight, so the new gate computes
    exactly what the old one did on frames averaged down to its size, and fine-tuning starts from there
    with the finer detail within reach. The heads' taus may be renamed (as many heads: a head's tau is
    only the label it learns), and so may what they measure (`GateConfig.measure`). Any other difference is refused.
    """
    if src == dst:
        return state
    factor = dst.patch // src.patch
    rest = {"image_size": dst.image_size, "patch": dst.patch, "taus": dst.taus, "measure": dst.measure}
    same_rest = src.model_copy(update=rest) == dst and len(src.taus) == len(dst.taus)
    if not same_rest or src.image_size // src.patch != dst.image_size // dst.patch or src.patch * factor != dst.patch:
        raise ValueError(
            "--init has another gate architecture than this run's (only the image size may differ, on the "
            f"same patch grid, and the taus of as many heads): {src} against {dst}"
        )
    out = dict(state)
    for cam in src.cameras:
        key = f"encoders.{cam}.patch.weight"
        out[key] = state[key].repeat_interleave(factor, dim=2).repeat_interleave(factor, dim=3) / factor**2
    return out


def load_rollouts(paths: list[Path]) -> dict[str, np.ndarray]:
    """Every shard of every rollout folder, concatenated; `episode` numbers episodes across folders."""
    parts: list[dict[str, np.ndarray]] = []
    for number, folder in enumerate(paths):
        shards = sorted(Path(folder).glob("shard-*.npz"), key=lambda p: int(p.stem.split("-")[1]))
        if not shards:
            raise ValueError(f"{folder} holds no rollout shards (svvla data rollouts writes them)")
        for shard in shards:
            with np.load(shard) as z:
                part = {k: z[k] for k in z.files if k != "success"}
            part["episode"] = number * 1_000_000 + part["seed"].astype(np.int64)
            parts.append(part)
    keys = set.intersection(*(set(p) for p in parts))
    return {k: np.concatenate([p[k] for p in parts]) for k in sorted(keys)}


def windowed_deviation(data: dict[str, np.ndarray], window: int) -> np.ndarray:
    """Each state's E*_t averaged with the next `window - 1` states' where the rollout went on executing the
    same chunk (same episode, the next step, the next index); a state without them keeps fewer terms."""
    dev = np.asarray(data["deviation"], np.float64)
    total, count = dev.copy(), np.ones_like(dev)
    alive = np.ones(len(dev), bool)
    for j in range(1, window):
        follows = np.zeros(len(dev), bool)
        follows[:-j] = (
            (data["episode"][j:] == data["episode"][:-j])
            & (data["step"][j:] == data["step"][:-j] + j)
            & (data["index"][j:] == data["index"][:-j] + j)
        )
        alive &= follows
        total[:-j] += np.where(alive[:-j], dev[j:], 0.0)
        count += alive
    return total / count


POSITION_DIMS = slice(0, 3)
GRIPPER_DIM = 6


def arm_deviation(data: dict[str, np.ndarray]) -> np.ndarray:
    """Each state's E*_t over the arm's dimensions: ||fresh a_0 - a_t||_1 without the gripper, over 2 x the
    dimensions left (`svvla.client.deviation.deviation` with the gripper skipped, as the edge measures it)."""
    chunk, index = data["chunk"], np.asarray(data["index"], np.int64)
    planned = chunk[np.arange(len(index)), index].astype(np.float64)
    gap = np.abs(data["fresh"].astype(np.float64) - planned)
    keep = np.arange(gap.shape[1]) != GRIPPER_DIM
    return gap[:, keep].sum(-1) / (2 * keep.sum())


def replan_benefit(data: dict[str, np.ndarray], horizon: int) -> np.ndarray:
    """What a replan buys at each state over the next `horizon` actions, against the scripted expert's clean
    continuation from it (`svvla data rollouts` records it): how much farther the stale chunk's path
    (its actions from the state's index on, summed: where it takes the gripper) strays from the
    expert's than the fresh plan's does, per position dimension and step, plus how much more often its
    gripper command disagrees with the expert's (0-1 per step). Positive: a replan steers back.

    A fresh plan whose first action only jitters about the chunk's buys about nothing; a chunk that has
    gone stale (the scene moved, the grasp slipped, the path drifted) and a fresh plan that sets it
    right buy much. All in the planner's normalised action units."""
    if "expert_chunk" not in data or "fresh_chunk" not in data:
        raise ValueError("--label benefit needs rollouts that record the expert's course (svvla data rollouts)")
    if horizon > data["expert_chunk"].shape[1]:
        raise ValueError(f"the rollouts record {data['expert_chunk'].shape[1]} actions ahead, not {horizon}")
    chunk, index = data["chunk"], np.asarray(data["index"], np.int64)
    ahead = np.minimum(index[:, None] + np.arange(horizon), chunk.shape[1] - 1)  # the chunk's last action holds
    stale = np.take_along_axis(chunk, ahead[:, :, None], 1).astype(np.float64)
    fresh = data["fresh_chunk"][:, :horizon].astype(np.float64)
    expert = data["expert_chunk"][:, :horizon].astype(np.float64)

    def strays(plan: np.ndarray) -> np.ndarray:
        path = np.abs(np.cumsum(plan[..., POSITION_DIMS] - expert[..., POSITION_DIMS], 1)).mean((1, 2))
        grip = (np.abs(plan[..., GRIPPER_DIM] - expert[..., GRIPPER_DIM]) / 2).mean(1)
        return path + grip

    return strays(stale) - strays(fresh)


class GateSamples(SampleSet):
    """Rollout samples as gate batches: (inputs, E*_t, the fresh plans' a_0 or None); the replan labels
    come from `targets`, which knows the labelling rule."""

    def __init__(self, data: dict[str, np.ndarray], rows: np.ndarray) -> None:
        self.data, self.rows = data, rows

    def make(self, rows: np.ndarray):
        d = self.data
        images = {cam: torch.from_numpy(d[f"image_{cam}"][rows]).permute(0, 3, 1, 2).float() / 255.0 for cam in CAMERAS}
        actions = np.stack([lookahead(d["chunk"][r], int(d["index"][r])) for r in rows])
        dev = torch.from_numpy(d["deviation"][rows].astype(np.float32))
        inputs = (
            images,
            torch.from_numpy(d["proprio"][rows].astype(np.float32)),
            torch.from_numpy(d["context"][rows].astype(np.float32)),
            torch.from_numpy(actions),
            torch.from_numpy(d["index"][rows].astype(np.int64)),
        )
        fresh = torch.from_numpy(d["fresh"][rows].astype(np.float32)) if "fresh" in d else None
        return inputs, dev, fresh


def left_after(corrected: torch.Tensor, fresh: torch.Tensor) -> torch.Tensor:
    """The deviation a corrected a_t leaves from the fresh plan's a_0, E_t's formula (B,)."""
    return (corrected.float() - fresh).abs().sum(-1) / (2 * fresh.shape[-1])


def targets(
    label: str, dev: torch.Tensor, corrected: torch.Tensor | None, fresh: torch.Tensor | None, taus: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(labels (B, len(taus)), deviation target (B,)) for the replan heads: from the stale a_t's E*_t, or
    with `label="corrected"` from what the correction (not trained through here) leaves of it."""
    if label == "corrected":
        if corrected is None or fresh is None:
            raise ValueError("corrected labels need a correction head and the fresh plans' a_0")
        dev = left_after(corrected.detach(), fresh)
    return (dev[:, None] > taus[None, :]).float(), dev


def make_loss(label: str, taus: tuple[float, ...]) -> Callable[[GateModel, tuple], torch.Tensor]:
    """The gate's training loss for one labelling rule."""
    tau_t = torch.tensor(taus, dtype=torch.float32)

    def loss_fn(model: GateModel, batch) -> torch.Tensor:
        inputs, dev, fresh = batch
        logits, estimate, corrected = model(*inputs)
        labels, target = targets(label, dev, corrected, fresh, tau_t)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits.float(), labels)
        loss = loss + (estimate.float() - target).abs().mean()
        if corrected is not None:
            loss = loss + (corrected.float() - fresh).abs().mean()
        return loss

    return loss_fn


def scores(
    model: GateModel, samples: GateSamples, limit: int = 100_000
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """P(label > tau) per tau (N, len(taus)) and the true label (N,) over up to `limit` samples, and with a
    correction head the deviation from the fresh a_0 that the corrected a_t leaves and the one the stale a_t
    has (E*_t, whatever the label), each ||fresh a_0 - a_t||_1 / (2 * dim) (N,)."""
    probs, devs, left, stale = [], [], [], []
    with torch.no_grad():
        for rows in samples.fixed(limit, 256):
            inputs, dev, fresh = samples.make(rows)
            logits, _, corrected = model(*inputs)
            probs.append(torch.sigmoid(logits.float()).numpy())
            devs.append(dev.numpy())
            if corrected is not None:
                left.append(left_after(corrected, fresh).numpy())
                stale.append(left_after(inputs[3][:, : fresh.shape[-1]], fresh).numpy())  # a_t leads the lookahead
    if not left:
        return np.concatenate(probs), np.concatenate(devs), None, None
    return np.concatenate(probs), np.concatenate(devs), np.concatenate(left), np.concatenate(stale)


def judged(label: str, dev: np.ndarray, left: np.ndarray | None) -> np.ndarray:
    """The deviation a replan is needed for under `label` (`targets`' rule, on `scores`' arrays)."""
    return left if label == "corrected" and left is not None else dev


def evaluate(model: GateModel, samples: GateSamples, label: str = "stale") -> dict[str, float]:
    probs, dev, left, stale = scores(model, samples, 4096)
    needed_dev = judged(label, dev, left)
    out = {}
    for i, tau in enumerate(model.cfg.taus):
        out[f"val_auc_tau{tau:g}"] = roc_auc(probs[:, i], needed_dev > tau)
    if left is not None and stale is not None:
        out["val_deviation_stale"] = float(stale.mean())
        out["val_deviation_corrected"] = float(left.mean())
    return out


def report(
    model: GateModel,
    samples: GateSamples,
    miss_rates: tuple[float, ...],
    paper: np.ndarray | None,
    label: str = "stale",
) -> dict:
    """Thresholds per (tau, miss rate) from the calibration samples, with AUCs and replan shares; with
    `label="corrected"` a replan is needed where the deviation left after correcting exceeds tau."""
    probs, dev, left, stale = scores(model, samples)
    needed_dev = judged(label, dev, left)
    calibration: dict[str, dict[str, float]] = {}
    summary: dict[str, dict] = {}
    for i, tau in enumerate(model.cfg.taus):
        needed = needed_dev > tau
        table, share = {}, {}
        for miss in miss_rates:
            p = calibrate(probs[:, i], needed, miss)
            table[f"{miss:g}"] = p
            share[f"{miss:g}"] = round(float((probs[:, i] > p).mean()), 4)
        calibration[f"{tau:g}"] = table
        summary[f"{tau:g}"] = {
            "needed": round(float(needed.mean()), 4),
            "gate_auc": round(roc_auc(probs[:, i], needed), 4),
            "paper_verifier_auc": round(roc_auc(paper[: len(dev)], needed), 4) if paper is not None else None,
            "replan_share_by_miss_rate": share,
        }
        if left is not None and label not in ("benefit", "arm"):  # (their taus are not on E*_t's scale)
            summary[f"{tau:g}"]["over_tau_after_correction"] = round(float((left > tau).mean()), 4)
    out = {"calibration": calibration, "summary": summary, "samples": len(dev), "label": label}
    if left is not None and stale is not None:
        out["correction"] = {
            "mean_deviation_stale": round(float(stale.mean()), 4),
            "mean_deviation_corrected": round(float(left.mean()), 4),
        }
    return out


def _dir_hash(paths: list[Path]) -> str:
    """sha256 over the rollout folders' shard bytes, in name order (names the exact data a gate saw)."""
    return content_hash([shard for folder in paths for shard in sorted(Path(folder).glob("shard-*.npz"))])


def train_gate(cfg: GateTrainConfig, command: str = "", log: Callable[[str], None] = print) -> Path:
    """Train (or resume), calibrate and export `cfg.out/gate`; returns that folder."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    cfg.out.mkdir(parents=True, exist_ok=True)
    data = load_rollouts(cfg.data)
    cal = load_rollouts(cfg.calibration)
    if cfg.label == "benefit":  # the labels the heads learn and the thresholds are calibrated on
        if cfg.label_window > 1:
            raise ValueError("--label benefit already looks --label-horizon actions ahead; leave --label-window 1")
        data["deviation"] = replan_benefit(data, cfg.label_horizon)
        cal["deviation"] = replan_benefit(cal, cfg.label_horizon)
    if cfg.label == "arm":
        if not ("fresh" in data and "fresh" in cal):
            raise ValueError("--label arm needs rollouts that record the fresh plans' a_0 (svvla data rollouts)")
        data["deviation"], cal["deviation"] = arm_deviation(data), arm_deviation(cal)
    if cfg.label_window > 1:
        data["deviation"] = windowed_deviation(data, cfg.label_window)
        cal["deviation"] = windowed_deviation(cal, cfg.label_window)
    size = data["image_wrist"].shape[1]
    if cfg.correct and not ("fresh" in data and "fresh" in cal):
        raise ValueError("--correct needs rollouts that record the fresh plans' a_0 (svvla data rollouts writes them)")
    init = TorchGate.load(cfg.init) if cfg.init is not None else None
    measure = "arm" if cfg.label == "arm" else "action"  # what the heads' E*_t is taken over
    if cfg.gate is not None:
        gcfg = cfg.gate
    elif init is not None:  # the init's architecture at the rollouts' frame size, on its patch grid
        grid = init.cfg.image_size // init.cfg.patch
        if size % grid:
            raise ValueError(f"the rollouts' {size} px frames do not split into --init's {grid} x {grid} patches")
        gcfg = init.cfg.model_copy(
            update={"image_size": size, "patch": size // grid, "taus": cfg.taus or init.cfg.taus, "measure": measure}
        )
        GateConfig.model_validate(gcfg.model_dump())  # the taus given are checked like any gate's
    else:
        if size % PATCH_GRID:
            raise ValueError(f"the rollouts' frames are {size} px, not a multiple of {PATCH_GRID}")
        gcfg = GateConfig(
            image_size=size,
            patch=size // PATCH_GRID,
            context_dim=data["context"].shape[1],
            correct=cfg.correct,
            taus=cfg.taus or TAUS,
            measure=measure,
        )
    if gcfg.measure != measure:
        raise ValueError(
            f"the gate config measures E*_t over the {gcfg.measure}, --label {cfg.label} over the {measure}"
        )
    if gcfg.correct != cfg.correct:
        raise ValueError("the gate config's `correct` and --correct disagree")
    if gcfg.image_size != size:
        raise ValueError(f"the rollouts' frames are {size} px, the gate's image_size is {gcfg.image_size}")
    if cfg.label == "corrected" and not cfg.correct:
        raise ValueError("--label corrected needs --correct (the deviation left after the correction head)")
    init_state = widened_patches(init.model.state_dict(), init.cfg, gcfg) if init is not None else None
    episodes = np.unique(data["episode"])
    rng = np.random.default_rng(cfg.seed)
    val_eps = set(rng.choice(episodes, size=round(len(episodes) * cfg.val_fraction), replace=False).tolist())
    is_val = np.isin(data["episode"], list(val_eps))
    train_s = GateSamples(data, np.flatnonzero(~is_val))
    val_s = GateSamples(data, np.flatnonzero(is_val)) if is_val.any() else None
    cal_s = GateSamples(cal, np.arange(len(cal["index"])))
    torch.manual_seed(cfg.seed)
    model = GateModel(gcfg)
    if init_state is not None:
        model.load_state_dict(init_state)
        changes = [f"patches widened {init.cfg.patch} -> {gcfg.patch} px"] if init.cfg.patch != gcfg.patch else []
        if init.cfg.taus != gcfg.taus:
            changes.append(f"heads renamed to tau {', '.join(f'{t:g}' for t in gcfg.taus)}")
        log(f"weights initialised from {cfg.init}" + (f" ({'; '.join(changes)})" if changes else ""))
    log(
        f"gate {sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters; {len(train_s.rows)} train, "
        f"{len(val_s.rows) if val_s else 0} validation and {len(cal_s.rows)} calibration samples; "
        f"share needing a replan at tau {gcfg.taus[0]:g} / {gcfg.taus[-1]:g}: "
        f"{(data['deviation'] > gcfg.taus[0]).mean():.3f} / {(data['deviation'] > gcfg.taus[-1]).mean():.3f}"
    )
    data_sha256, cal_sha256 = _dir_hash(cfg.data), _dir_hash(cfg.calibration)
    planner_identity = rollouts_planner([*cfg.data, *cfg.calibration])  # the planner the gate is for
    target = cfg.out / "gate"

    def export(history: list[dict], step: int, final: dict | None = None) -> None:
        record = training_record(
            cfg,
            command,
            step,
            history,
            data=[str(p) for p in cfg.data],
            data_sha256=data_sha256,
            calibration_data=[str(p) for p in cfg.calibration],
            calibration_sha256=cal_sha256,
            planner_identity=planner_identity,
            report=final["summary"] if final else None,
            correction=final.get("correction") if final else None,
        )
        calibration = final["calibration"] if final else {}
        export_atomic(target, lambda f: TorchGate(model, calibration).save(f, extra={"training": record}))

    history = run_loop(
        model,
        cfg.out,
        cfg,
        identity={"trainer": "gate", "data_sha256": data_sha256},
        sample=lambda r: train_s.sample(r, cfg.batch_size),
        loss_fn=make_loss(cfg.label, gcfg.taus),
        evaluate=(lambda m: evaluate(m, val_s, cfg.label)) if val_s is not None else None,
        log=log,
        on_checkpoint=lambda step, history: export(history, step),
        command=command,
    )
    final = report(model, cal_s, cfg.miss_rates, cal.get("verifier_deviation"), cfg.label)
    export(history, cfg.steps, final)
    for tau, row in final["summary"].items():
        log(
            f"tau {tau}: {row['needed']:.1%} of calibration states need a replan ({final['label']} a_t); "
            f"AUC gate {row['gate_auc']:.3f}"
            + (f", paper-style verifier {row['paper_verifier_auc']:.3f}" if row["paper_verifier_auc"] else "")
            + f"; replan share by miss rate {row['replan_share_by_miss_rate']}"
        )
    if "correction" in final:
        c = final["correction"]
        over = [
            f"{tau} {row['over_tau_after_correction']:.1%}"
            for tau, row in final["summary"].items()
            if "over_tau_after_correction" in row
        ]
        log(
            f"correction head: mean deviation from the fresh plan {c['mean_deviation_stale']:.4f} stale, "
            f"{c['mean_deviation_corrected']:.4f} corrected"
            + (f"; share over tau after correction: {', '.join(over)}" if over else "")
        )
    log(f"gate checkpoint written to {target}")
    return target


def main_args(args, argv: list[str]) -> int:
    """Entry from `svvla train gate`."""
    try:
        cfg = GateTrainConfig(
            calibration=args.calibration,
            correct=args.correct,
            label=args.label,
            label_window=args.label_window,
            label_horizon=args.label_horizon,
            taus=tuple(args.taus) if args.taus else None,
            init=args.init,
            **run_args(args),
        )
        train_gate(cfg, command=" ".join(["svvla", *argv]), log=lambda s: print(s, flush=True))
    except (ValueError, OSError) as exc:
        print(f"svvla train gate: {exc}", file=sys.stderr)
        return 2
    return 0


__all__ = [
    "TAUS",
    "GateTrainConfig",
    "arm_deviation",
    "main_args",
    "replan_benefit",
    "train_gate",
    "widened_patches",
    "windowed_deviation",
]
