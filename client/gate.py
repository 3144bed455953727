"""The replan gate: a verifier trained for the decision it makes, not to imitate demonstrations.

The paper's verifier predicts a reference action a'_t and compares it with the planned a_t; its
error (~0.15 L1) is as large as the differences that decide a replan (E_t ~ 0.2). The gate instead
estimates, from what the edge has (both cameras, proprio, F0, the stale chunk's next actions and
its index), the probability that a fresh plan from the current observation would differ from the
planned a_t by more than tau: P(E*_t > tau), E*_t being `sv-self`'s deviation (a fresh plan as
the reference). It is trained on the planner's own rollouts labelled with fresh plans
(`svvla data rollouts`, `svvla train gate`), and its operating point is calibrated on rollouts kept
apart: for a stated miss rate alpha, the replan threshold p_alpha is the alpha-quantile of the
gate's scores over the held-apart states where a replan was needed (split-conformal on the
positive class), so that about alpha of the needed replans are missed.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from safetensors.torch import load_file, save_file
from svvla.client.config import SETTABLE, EdgeConfig, settings_of, spell_parts
from svvla.client.verifier import TinyViT, VerifierConfig, recorded_planner
from svvla.protocol.identity import PlannerIdentity
from torch import nn

GATE_CONFIG_FILE = "gate.json"
GATE_WEIGHTS_FILE = "gate.safetensors"
TAUS: tuple[float, ...] = (0.1, 0.15, 0.2, 0.25, 0.3)
"""The deviation thresholds the gate has a head for (a method's tau must be one of them)."""
LOOKAHEAD = 4
"""The stale chunk's actions a_t .. a_{t+3} the gate sees (the last one repeated at the chunk's end)."""
MAX_INDEX = 64
GATE_BACKOFF = 16
"""The replan backoff a gate runs with by default (`EdgeConfig.replan_backoff`): chosen on the selection seeds."""
GATE_CORRECT_TAU = 0.1
"""The deviation threshold a correcting gate replans at by default (`EdgeConfig.tau`; with a verifier, or a gate
whose corrections are off, the paper's 0.2): chosen on the selection seeds with planner 21 against 0.15 to 0.3."""
GATE_CORRECT_MIN = 0.08
"""A correcting gate's deadband by default (`EdgeConfig.correct_min`): a planned action its correction would
move by E_t <= this is executed as planned. Chosen on the selection seeds against 0, 0.02, 0.05 and 0.12."""
GATE_MISS = 0.1
"""The miss rate a gate's replan threshold is calibrated for when neither its operating point nor the user says."""


RETIRED_KNOBS: dict[str, Any] = {
    "budget_after": 0,
    "confirm_reset": False,
    "confirm_raise": 0.0,
    "replan_min": 0.0,
}
"""Operating-point keys of knobs measured, found not to pay and taken out (docs/lab/), with their off values."""

GATE_DEFAULTS: dict[str, Any] = {"tau": GATE_CORRECT_TAU, "gate_miss": GATE_MISS, "replan_backoff": GATE_BACKOFF}
"""Where a correcting gate runs when its folder stores no operating point."""


class OperatingPoint:
    """Where `svvla-edge` runs a correcting gate by default: an `EdgeConfig` fragment (the replan head's tau, the
    calibrated miss rate, the backoff, a replan budget, confirm_tau, ...) over `GATE_DEFAULTS`. It is chosen on the
    selection seeds for one gate and stored in its folder (`svvla checkpoints add-gate --operating-point`): a
    head's tau means what that gate's label means (a deviation, a replan's benefit), so the point belongs to the
    gate. `EdgeConfig` says what goes together; `svvla eval` names it by `method()`."""

    def __init__(self, **settings: Any) -> None:
        for key, off in RETIRED_KNOBS.items():  # gates saved while these existed store them at their off values
            if key in settings:
                if settings[key] != off:
                    raise ValueError(f"operating point sets {key}={settings[key]!r}, a knob the edge no longer has")
                settings.pop(key)
        self.settings = settings_of(settings, "operating point")
        edge = self.edge_settings()
        if edge["replan_backoff"] < 1:  # (the method grid names no correcting gate without one)
            raise ValueError("an operating point's replan_backoff must be >= 1")
        EdgeConfig(policy="sv", gate_correct=True, **edge)  # refused here when its fields do not go together

    def edge_settings(self) -> dict[str, Any]:
        """The `EdgeConfig` fields it sets: the defaults, and what it stores over them."""
        return {**GATE_DEFAULTS, **self.settings}

    def to_json(self) -> dict[str, Any]:
        return self.edge_settings()

    def method(self) -> str:
        """Its name in `svvla eval`'s grid (`sv-gate-correct-tau<tau>[-miss<a>][-backoff<B>][-budget<C>r<R>]
        [-confirm<C>]`): the parts that differ from `sv-gate-correct`'s, tau always."""
        base = {**{f.name: f.default for f in fields(EdgeConfig)}, "replan_backoff": GATE_BACKOFF}
        return "sv-gate-correct" + spell_parts(self.edge_settings(), base, always=("tau",))

    def __getattr__(self, name: str) -> Any:
        edge = self.__dict__.get("settings")
        if edge is None or name not in SETTABLE:
            raise AttributeError(name)
        return self.edge_settings().get(name, SETTABLE[name].default)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, OperatingPoint) and self.edge_settings() == other.edge_settings()

    def __hash__(self) -> int:
        return hash(tuple(sorted(self.edge_settings().items())))

    def __repr__(self) -> str:
        return f"OperatingPoint({self.settings})"


class GateConfig(BaseModel):
    """Gate architecture; stored beside its weights."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    image_size: int = Field(default=128, ge=16)
    cameras: tuple[str, ...] = ("agentview", "wrist")
    patch: int = Field(default=16, ge=2)
    dim: int = Field(default=96, ge=16)
    depth: int = Field(default=2, ge=1)
    heads: int = Field(default=4, ge=1)
    context_dim: int = Field(default=128, ge=0)  # 0: a planner without F0 (the gate reads the rest)
    proprio_dim: int = 8
    action_dim: int = 7
    hidden: int = Field(default=256, ge=8)
    taus: tuple[float, ...] = TAUS
    correct: bool = False  # a correction head: the fresh plan's a_0 as a residual on the planned a_t
    # the E*_t its replan heads learned: the whole action's, or the arm's alone (the gripper command left to
    # the correction head, which the edge executes anyway); the edge measures a replan's own E*_t alike
    measure: Literal["action", "arm"] = "action"

    @model_validator(mode="after")
    def _check(self) -> GateConfig:
        if self.image_size % self.patch:
            raise ValueError("image_size must be a multiple of patch")
        if not self.cameras:
            raise ValueError("the gate needs at least one camera")
        if list(self.taus) != sorted(set(self.taus)) or not all(0 < t < 1 for t in self.taus):
            raise ValueError("taus must be increasing and lie in (0, 1)")
        return self

    def encoder_config(self) -> VerifierConfig:
        return VerifierConfig(
            image_size=self.image_size, patch=self.patch, dim=self.dim, depth=self.depth, heads=self.heads
        )


def lookahead(chunk_norm: np.ndarray, idx: int) -> np.ndarray:
    """Normalised a_idx .. a_{idx+LOOKAHEAD-1} of a chunk, the last action repeated past its end, flat."""
    rows = np.minimum(np.arange(idx, idx + LOOKAHEAD), len(chunk_norm) - 1)
    return np.asarray(chunk_norm, np.float32)[rows].reshape(-1)


class GateModel(nn.Module):
    """(images, proprio, F0, stale actions, index) -> one logit per tau of P(E*_t > tau), and E*_t itself."""

    def __init__(self, cfg: GateConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoders = nn.ModuleDict({cam: TinyViT(cfg.encoder_config()) for cam in cfg.cameras})
        self.context_norm = nn.LayerNorm(cfg.context_dim) if cfg.context_dim else None
        self.index = nn.Embedding(MAX_INDEX, 16)
        fused = cfg.dim * len(cfg.cameras) + cfg.context_dim + cfg.proprio_dim + cfg.action_dim * LOOKAHEAD + 16
        self.trunk = nn.Sequential(
            nn.Linear(fused, cfg.hidden), nn.GELU(), nn.Linear(cfg.hidden, cfg.hidden), nn.GELU()
        )
        self.out = nn.Linear(cfg.hidden, len(cfg.taus) + 1)
        self.correction = nn.Linear(cfg.hidden, cfg.action_dim) if cfg.correct else None

    def _sized(self, images: torch.Tensor) -> torch.Tensor:
        """Frames averaged down to the gate's image size (the edge renders larger ones)."""
        factor = images.shape[-1] // self.cfg.image_size
        if images.shape[-1] != self.cfg.image_size * factor or images.shape[-2] != images.shape[-1]:
            raise ValueError(f"frames of {tuple(images.shape[-2:])} px do not reduce to {self.cfg.image_size} px")
        return nn.functional.avg_pool2d(images, factor) if factor > 1 else images

    def forward(
        self,
        images: Mapping[str, torch.Tensor],  # camera -> (B, 3, H, W) in [0, 1]
        proprio: torch.Tensor,  # (B, proprio_dim)
        context: torch.Tensor,  # (B, context_dim)
        actions: torch.Tensor,  # (B, action_dim * LOOKAHEAD), normalised
        index: torch.Tensor,  # (B,) long, the chunk index of a_t
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Logits (B, len(taus)), the E*_t estimate (B,), and with a correction head the fresh plan's
        normalised a_0 estimate (B, action_dim): the planned a_t plus a learned residual, in [-1, 1]."""
        parts = [self.encoders[cam](self._sized(images[cam])) for cam in self.cfg.cameras]
        parts.append(proprio)
        if self.context_norm is not None:  # (a planner without F0 has none to read)
            parts.append(self.context_norm(context))
        parts += [actions, self.index(index.clamp(0, MAX_INDEX - 1))]
        hidden = self.trunk(torch.cat(parts, dim=-1))
        out = self.out(hidden)
        fresh = None
        if self.correction is not None:
            planned = actions[:, : self.cfg.action_dim]
            fresh = (planned + self.correction(hidden)).clamp(-1.0, 1.0)
        return out[:, :-1], nn.functional.softplus(out[:, -1]), fresh


def calibrate(scores: np.ndarray, needed: np.ndarray, miss_rate: float) -> float:
    """The replan threshold p for a stated miss rate: the `miss_rate`-quantile of the scores of the
    states where a replan was needed (a replan is asked when score > p, so about that fraction of
    needed replans is missed on data exchangeable with these). 1.0 when none was needed."""
    if not 0.0 <= miss_rate < 1.0:
        raise ValueError("miss_rate must lie in [0, 1)")
    pos = np.sort(np.asarray(scores, np.float64)[np.asarray(needed, bool)])
    if len(pos) == 0:
        return 1.0
    # conformal rank: p just below the k-th smallest positive score misses k of the n, and a new
    # exchangeable positive with probability k / (n + 1) <= miss_rate
    k = min(int(np.floor(miss_rate * (len(pos) + 1))), len(pos) - 1)
    return float(np.nextafter(np.float32(pos[k]), np.float32(-np.inf)))  # below it in float32 and float64 alike


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve: the chance a random positive outscores a random negative, ties half."""
    scores, labels = np.asarray(scores, np.float64), np.asarray(labels, bool)
    pos, neg = scores[labels], np.sort(scores[~labels])
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    below = np.searchsorted(neg, pos, side="left")  # negatives each positive beats
    tied = np.searchsorted(neg, pos, side="right") - below
    return float((below + 0.5 * tied).sum() / (len(pos) * len(neg)))


class TorchGate:
    """`GateModel` on the edge CPU. `assess` gives what the edge compares with the calibrated threshold
    (`client/checks.py`'s `GateCheck`); the gate gives no reference action (it cannot stand in for the plan)."""

    trained_for: PlannerIdentity | None = None  # the planner its training record names (None: not recorded)

    def __init__(
        self,
        model: GateModel,
        calibration: dict[str, dict[str, float]] | None = None,
        checkpoint: str | None = None,
        trained: bool = False,
    ) -> None:
        self.model = model.eval()
        self.cfg = model.cfg
        self.calibration = calibration or {}  # f"{tau:g}" -> {f"{miss:g}": p}
        self.checkpoint = checkpoint
        self.trained = trained
        self.operating_point = OperatingPoint()

    @classmethod
    def load(cls, path: str | Path) -> TorchGate:
        path = Path(path)
        meta = json.loads((path / GATE_CONFIG_FILE).read_text())
        model = GateModel(GateConfig.model_validate(meta["config"]))
        model.load_state_dict(load_file(path / GATE_WEIGHTS_FILE))
        gate = cls(model, meta.get("calibration"), checkpoint=str(path), trained=True)
        gate.trained_for = recorded_planner(meta)
        if "operating_point" in meta:
            gate.with_operating_point(OperatingPoint(**meta["operating_point"]))
        return gate

    def with_operating_point(self, point: OperatingPoint) -> TorchGate:
        """Set where the edge runs this gate by default; refused unless it has that head and that calibration."""
        self.threshold(point.tau, point.gate_miss)
        self.operating_point = point
        return self

    @staticmethod
    def is_gate_folder(path: str | Path) -> bool:
        return (Path(path) / GATE_CONFIG_FILE).is_file()

    def save(self, path: str | Path, extra: dict[str, Any] | None = None) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        save_file({k: v.contiguous() for k, v in self.model.state_dict().items()}, path / GATE_WEIGHTS_FILE)
        meta = {"config": self.cfg.model_dump(mode="json"), "calibration": self.calibration, **(extra or {})}
        if self.operating_point != OperatingPoint():
            meta["operating_point"] = self.operating_point.to_json()
        (path / GATE_CONFIG_FILE).write_text(json.dumps(meta, indent=2))

    def check_context(self, context_dim: int) -> None:
        if self.cfg.context_dim != context_dim:
            raise ValueError(f"gate expects F0 of size {self.cfg.context_dim}, planner sends {context_dim}")

    def tau_index(self, tau: float) -> int:
        for i, t in enumerate(self.cfg.taus):
            if abs(t - tau) < 1e-9:
                return i
        raise ValueError(f"the gate has heads for tau in {list(self.cfg.taus)}, not {tau:g}")

    def threshold(self, tau: float, miss_rate: float) -> float:
        """The calibrated replan threshold for this tau and miss rate."""
        self.tau_index(tau)
        table = self.calibration.get(f"{tau:g}", {})
        if f"{miss_rate:g}" not in table:
            known = ", ".join(sorted(table)) or "none"
            raise ValueError(f"the gate has no calibration for tau {tau:g} at miss rate {miss_rate:g} (has: {known})")
        return float(table[f"{miss_rate:g}"])

    @property
    def corrects(self) -> bool:
        """Whether the gate has a correction head (`assess` then also estimates the fresh plan's a_0)."""
        return self.cfg.correct

    def replan_probability(
        self, obs: Mapping[str, Any], context: np.ndarray, chunk_norm: np.ndarray, idx: int, tau: float
    ) -> float:
        """P(a fresh plan now differs from chunk[idx] by more than tau), from the current observation."""
        return self.assess(obs, context, chunk_norm, idx, tau)[0]

    @torch.inference_mode()
    def assess(
        self, obs: Mapping[str, Any], context: np.ndarray, chunk_norm: np.ndarray, idx: int, tau: float
    ) -> tuple[float, np.ndarray | None]:
        """One pass: the replan probability, and (with a correction head) the estimate of what a fresh
        plan would do now, normalised (None without the head)."""
        logits, _, fresh = self.model(*batch_inputs([obs], [context], [chunk_norm], [idx]))
        p = float(torch.sigmoid(logits[0, self.tau_index(tau)]))
        return p, (None if fresh is None else fresh[0].numpy().astype(np.float64))


def batch_inputs(
    observations: Sequence[Mapping[str, Any]],
    contexts: Sequence[np.ndarray],
    chunks_norm: Sequence[np.ndarray],
    indices: Sequence[int],
) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """GateModel's inputs from edge observations (the images by camera, proprio) and chunk state."""
    cams = observations[0]["images"].keys()
    images = {
        cam: torch.from_numpy(np.stack([o["images"][cam] for o in observations])).permute(0, 3, 1, 2).float() / 255.0
        for cam in cams
    }
    proprio = torch.from_numpy(np.stack([np.asarray(o["proprio"], np.float32) for o in observations]))
    context = torch.from_numpy(np.stack([np.asarray(c, np.float32) for c in contexts]))
    actions = torch.from_numpy(np.stack([lookahead(c, i) for c, i in zip(chunks_norm, indices, strict=True)]))
    return images, proprio, context, actions, torch.tensor(list(indices), dtype=torch.long)
