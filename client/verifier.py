"""The edge verifier: a small ViT encoder phi, FC fusion with F0, and a head predicting a'_t.

h_t = phi(I_t); Z_t = FC([h_t || F0]); a'_t = head(Z_t), in normalised action units [-1, 1] (the paper
writes E_t for the image feature; here E_t is only the deviation of `client/deviation.py`).
Ablations by config: `use_context=False` drops F0, `use_image=False` drops I_t (paper Table 3).
`use_plan=True` (an extension, not in the paper) also feeds the planned action a_t being checked and
predicts a correction to it, a'_t = a_t + head(Z_t): the deviation E_t is then the correction the
verifier thinks the plan needs, not the gap between two independent estimates each as far from the truth.
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from safetensors.torch import load_file, save_file
from svvla.protocol.identity import PlannerIdentity
from torch import nn

WEIGHTS_FILE = "verifier.safetensors"
VARIANTS: dict[str, tuple[bool, bool, bool]] = {
    "full": (True, True, False),
    "no-context": (True, False, False),
    "no-image": (False, True, False),
    "plan": (True, True, True),
}
"""Verifier variant name -> (use_image, use_context, use_plan): the full verifier, the paper's two
ablations, and the plan-aware extension."""
CONFIG_FILE = "verifier.json"


class VerifierConfig(BaseModel):
    """Verifier architecture; stored beside its weights."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    image_size: int = Field(default=128, ge=16)
    camera: str = "agentview"
    patch: int = Field(default=16, ge=2)
    dim: int = Field(default=128, ge=16)
    depth: int = Field(default=2, ge=1)
    heads: int = Field(default=4, ge=1)
    mlp_ratio: float = 2.0
    norm_eps: float = 1e-5  # timm's ViTs use 1e-6
    context_dim: int = Field(default=128, ge=0)
    fusion_dim: int = Field(default=256, ge=8)
    action_dim: int = 7
    use_image: bool = True
    use_context: bool = True
    use_plan: bool = False  # see the planned action a_t and predict a correction to it (extension)

    @model_validator(mode="after")
    def _check(self) -> VerifierConfig:
        if self.image_size % self.patch:
            raise ValueError("image_size must be a multiple of patch")
        if not (self.use_image or self.use_context):
            raise ValueError("the verifier needs the image, the context, or both")
        if self.use_context and self.context_dim == 0:
            raise ValueError("a planner without F0 (context_dim 0) gives the verifier no context: use no-context")
        return self


def variant_flags(cfg: VerifierConfig | dict) -> tuple[bool, bool, bool]:
    """(use_image, use_context, use_plan) of a config, or of its JSON form (older files lack use_plan)."""
    if isinstance(cfg, VerifierConfig):
        return cfg.use_image, cfg.use_context, cfg.use_plan
    return bool(cfg.get("use_image", True)), bool(cfg.get("use_context", True)), bool(cfg.get("use_plan", False))


class TinyViT(nn.Module):
    """ViT-Tiny-style encoder in plain torch (patch embedding, CLS token, pre-norm blocks)."""

    def __init__(self, cfg: VerifierConfig) -> None:
        super().__init__()
        n = (cfg.image_size // cfg.patch) ** 2
        self.patch = nn.Conv2d(3, cfg.dim, cfg.patch, stride=cfg.patch)
        self.cls = nn.Parameter(torch.zeros(1, 1, cfg.dim))
        self.pos = nn.Parameter(torch.randn(1, n + 1, cfg.dim) * 0.02)
        self.blocks = nn.ModuleList(
            nn.TransformerEncoderLayer(
                cfg.dim,
                cfg.heads,
                int(cfg.dim * cfg.mlp_ratio),
                0.0,
                activation="gelu",
                layer_norm_eps=cfg.norm_eps,
                batch_first=True,
                norm_first=True,
            )
            for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(cfg.dim, eps=cfg.norm_eps)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:  # (B, 3, H, W) in [0, 1]
        x = self.patch((images - self.mean) / self.std).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls.expand(x.shape[0], -1, -1), x], dim=1) + self.pos
        for block in self.blocks:
            x = block(x)
        return self.norm(x[:, 0])


VIT_TINY = {"patch": 16, "dim": 192, "depth": 12, "heads": 3, "mlp_ratio": 4.0, "norm_eps": 1e-6}
"""timm's `vit_tiny_patch16_224` shape, for `VerifierConfig(**VIT_TINY)` and `load_timm_vit`."""


_TIMM_FIXED = {
    "patch_embed.proj.weight": "patch.weight",
    "patch_embed.proj.bias": "patch.bias",
    "cls_token": "cls",
    "pos_embed": "pos",
    "norm.weight": "norm.weight",
    "norm.bias": "norm.bias",
}
_TIMM_BLOCK = {
    "attn.qkv.weight": "self_attn.in_proj_weight",  # both stack q, k, v along the output dim
    "attn.qkv.bias": "self_attn.in_proj_bias",
    "attn.proj.weight": "self_attn.out_proj.weight",
    "attn.proj.bias": "self_attn.out_proj.bias",
    "mlp.fc1.weight": "linear1.weight",
    "mlp.fc1.bias": "linear1.bias",
    "mlp.fc2.weight": "linear2.weight",
    "mlp.fc2.bias": "linear2.bias",
    "norm1.weight": "norm1.weight",
    "norm1.bias": "norm1.bias",
    "norm2.weight": "norm2.weight",
    "norm2.bias": "norm2.bias",
}


def _timm_to_ours(key: str) -> str | None:
    """timm ViT state-dict key -> `TinyViT` key (None: not part of the encoder, e.g. the classifier)."""
    if key in _TIMM_FIXED:
        return _TIMM_FIXED[key]
    if not key.startswith("blocks."):
        return None
    _, i, rest = key.split(".", 2)
    return f"blocks.{i}.{_TIMM_BLOCK[rest]}" if rest in _TIMM_BLOCK else None


def load_timm_vit(encoder: TinyViT, path: str | Path) -> list[str]:
    """Load timm-format ViT weights (e.g. ImageNet `vit_tiny_patch16_224`, as .safetensors or a torch
    state dict) into `encoder`, resampling the position grid to this image size. Every encoder
    weight must be covered; returns the file's keys that were not used (the classifier head)."""
    path = Path(path)
    state = (
        load_file(path) if path.suffix == ".safetensors" else torch.load(path, map_location="cpu", weights_only=True)
    )
    if "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    ours: dict[str, torch.Tensor] = {}
    unused = []
    for key, value in state.items():
        name = _timm_to_ours(key)
        if name is None:
            unused.append(key)
        else:
            ours[name] = value
    pos = ours.get("pos")
    if pos is not None and pos.shape != encoder.pos.shape:
        ours["pos"] = _resample_pos(pos, encoder.pos.shape[1] - 1)
    missing = sorted(set(encoder.state_dict()) - set(ours))
    if missing:
        raise ValueError(f"{path} lacks encoder weights {missing[:5]}{'...' if len(missing) > 5 else ''}")
    encoder.load_state_dict(ours)
    return unused


def _resample_pos(pos: torch.Tensor, n_patches: int) -> torch.Tensor:
    """(1, 1 + g*g, d) position embeddings -> (1, 1 + n_patches, d), bicubic over the patch grid."""
    cls, grid = pos[:, :1], pos[:, 1:]
    g_old, g_new = round(grid.shape[1] ** 0.5), round(n_patches**0.5)
    grid = grid.reshape(1, g_old, g_old, -1).permute(0, 3, 1, 2)
    grid = nn.functional.interpolate(grid, size=(g_new, g_new), mode="bicubic", align_corners=False)
    return torch.cat([cls, grid.permute(0, 2, 3, 1).reshape(1, g_new * g_new, -1)], dim=1)


class VerifierModel(nn.Module):
    """(I_t, F0) -> a'_t (normalised); with `use_plan`, (I_t, F0, a_t) -> a_t + correction."""

    def __init__(self, cfg: VerifierConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = TinyViT(cfg) if cfg.use_image else None
        fused_in = (cfg.dim if cfg.use_image else 0) + (cfg.context_dim if cfg.use_context else 0)
        fused_in += cfg.action_dim if cfg.use_plan else 0
        self.context_norm = nn.LayerNorm(cfg.context_dim) if cfg.use_context else None
        self.fuse = nn.Sequential(nn.Linear(fused_in, cfg.fusion_dim), nn.GELU())
        self.head = nn.Sequential(
            nn.Linear(cfg.fusion_dim, cfg.fusion_dim), nn.GELU(), nn.Linear(cfg.fusion_dim, cfg.action_dim)
        )
        if cfg.use_plan:  # start from "the plan is right": no correction until training finds one
            nn.init.zeros_(self.head[-1].weight)
            nn.init.zeros_(self.head[-1].bias)

    def forward(
        self, images: torch.Tensor | None, context: torch.Tensor | None, planned: torch.Tensor | None = None
    ) -> torch.Tensor:
        parts = []
        if self.encoder is not None:
            assert images is not None
            parts.append(self.encoder(images))
        if self.context_norm is not None:
            assert context is not None
            parts.append(self.context_norm(context))
        if self.cfg.use_plan:
            if planned is None:
                raise ValueError("a plan-aware verifier needs the planned action it checks")
            parts.append(planned)
        out = self.head(self.fuse(torch.cat(parts, dim=-1)))
        return planned + out if self.cfg.use_plan else out

    def inputs(
        self, images: torch.Tensor, context: torch.Tensor, planned: torch.Tensor
    ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor | None]:
        """The arguments this variant takes, the rest None (training batches carry all three)."""
        cfg = self.cfg
        return (
            images if cfg.use_image else None,
            context if cfg.use_context else None,
            planned if cfg.use_plan else None,
        )


def recorded_planner(meta: dict[str, Any]) -> PlannerIdentity | None:
    """The planner a checkpoint's training record says it was trained for (None: the record predates it)."""
    found = (meta.get("training") or {}).get("planner_identity")
    return PlannerIdentity.from_json(found) if found else None


class Verifier(ABC):
    """What the edge runtime needs from a verifier: a reference action for (image, F0)."""

    camera: str = "agentview"
    uses_plan: bool = False  # whether reference_action needs the planned a_t (the runtime skips it otherwise)
    trained_for: PlannerIdentity | None = None  # the planner its training record names (None: not recorded)

    @abstractmethod
    def reference_action(self, image: np.ndarray, context: np.ndarray, planned: np.ndarray | None = None) -> np.ndarray:
        """a'_t in normalised units, shape (action_dim,); `planned` is the normalised a_t being checked
        (used by plan-aware verifiers only)."""


class TorchVerifier(Verifier):
    """`VerifierModel` on the edge CPU: one observation at a time, no autograd."""

    def __init__(self, model: VerifierModel, trained: bool = False, checkpoint: str | None = None) -> None:
        self.model = model.eval()
        self.cfg = model.cfg
        self.camera = model.cfg.camera
        self.uses_plan = model.cfg.use_plan
        self.trained = trained
        self.checkpoint = checkpoint

    @classmethod
    def fresh(cls, cfg: VerifierConfig | None = None, seed: int = 0) -> TorchVerifier:
        torch.manual_seed(seed)
        return cls(VerifierModel(cfg or VerifierConfig()))

    @classmethod
    def load(cls, path: str | Path) -> TorchVerifier:
        path = Path(path)
        meta = json.loads((path / CONFIG_FILE).read_text())
        model = VerifierModel(VerifierConfig.model_validate(meta["config"]))
        model.load_state_dict(load_file(path / WEIGHTS_FILE))
        verifier = cls(model, trained=True, checkpoint=str(path))
        verifier.trained_for = recorded_planner(meta)
        return verifier

    def save(self, path: str | Path, extra: dict | None = None) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        save_file({k: v.contiguous() for k, v in self.model.state_dict().items()}, path / WEIGHTS_FILE)
        meta = {"config": self.cfg.model_dump(mode="json"), **(extra or {})}
        (path / CONFIG_FILE).write_text(json.dumps(meta, indent=2))

    def check_context(self, context_dim: int) -> None:
        """Refuse a planner whose F0 size this verifier was not built for."""
        if self.cfg.use_context and self.cfg.context_dim != context_dim:
            raise ValueError(f"verifier expects F0 of size {self.cfg.context_dim}, planner sends {context_dim}")

    @torch.inference_mode()
    def reference_action(self, image: np.ndarray, context: np.ndarray, planned: np.ndarray | None = None) -> np.ndarray:
        img = None
        if self.cfg.use_image:
            img = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).unsqueeze(0).float().div_(255.0)
        ctx = torch.tensor(np.asarray(context, np.float32)).reshape(1, -1) if self.cfg.use_context else None
        plan = torch.tensor(np.asarray(planned, np.float32)).reshape(1, -1) if planned is not None else None
        return self.model(img, ctx, plan)[0].numpy()  # a plan-aware model refuses plan=None
