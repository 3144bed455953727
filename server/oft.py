"""`oft`: an OpenVLA-OFT-style chunking planner at a size this project can train.

Tokens: a conv stem per camera down to a small grid, hashed word tokens of the instruction, one
projected proprio token, and `num_queries` learned action queries that each decode
`chunk_size / num_queries` actions. Attention is bidirectional (parallel decoding); an MLP head
regresses normalised actions (L1 in training). F0 is the mean-pooled output of the second-to-top
layer, or that layer's full token sequence (`context_mode="tokens"`).
"""

from __future__ import annotations

import hashlib
import json
import re
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator
from safetensors.torch import load_file, save_file
from svvla.protocol import Observation
from svvla.protocol.actions import unnormalize
from svvla.server.planner import PlanBatch, Planner, PlannerSpec
from torch import nn

MODEL_NAME = "oft"
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


class OFTConfig(BaseModel):
    """Architecture and data conventions of an `oft` planner; stored beside its weights."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    image_size: int = Field(default=128, ge=32)
    cameras: tuple[str, ...] = ("agentview", "wrist")
    grid: int = Field(default=4, ge=1)  # vision tokens per camera = grid**2
    keypoints: int = Field(default=32, ge=0)  # spatial-softmax keypoints per camera, as one extra token (0: none)
    film: bool = True  # condition every conv stage on the instruction (FiLM, as RT-1 does)
    stem_channels: tuple[int, ...] = (16, 32, 64)  # 2.5x cheaper a training step here than (32, 64, 96)
    width: int = Field(default=128, ge=16)
    depth: int = Field(default=4, ge=2)  # >= 2 so a second-to-top layer exists
    heads: int = Field(default=4, ge=1)
    mlp_ratio: float = 2.0
    vocab_size: int = 1024
    max_words: int = 16
    proprio_dim: int = 8
    action_dim: int = 7
    chunk_size: int = Field(default=64, ge=1)
    num_queries: int = Field(default=16, ge=1)
    context_mode: str = Field(default="pooled", pattern="^(pooled|tokens)$")
    # auxiliary head regressing privileged state from the action queries (training only; 0: none):
    # the instructed object's and target's offsets from the gripper (`svvla.train.privileged`)
    aux_dim: int = Field(default=6, ge=0)
    dropout: float = 0.0

    @model_validator(mode="after")
    def _check(self) -> OFTConfig:
        if self.chunk_size % self.num_queries:
            raise ValueError("chunk_size must be a multiple of num_queries")
        if self.width % self.heads:
            raise ValueError("width must be a multiple of heads")
        return self

    @property
    def vision_tokens(self) -> int:
        return len(self.cameras) * (self.grid**2 + (1 if self.keypoints else 0))

    @property
    def num_tokens(self) -> int:
        return self.vision_tokens + self.max_words + 1 + self.num_queries


class Normalization(BaseModel):
    """Action bounds (q01/q99 of the training actions) and proprio statistics."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    action_low: tuple[float, ...] = (-1.0,) * 7
    action_high: tuple[float, ...] = (1.0,) * 7
    proprio_mean: tuple[float, ...] = (0.0,) * 8
    proprio_std: tuple[float, ...] = (1.0,) * 8


_WORD = re.compile(r"[a-z0-9]+")


def tokenize(instruction: str, vocab_size: int, max_words: int) -> list[int]:
    """Stable hashed word ids in [1, vocab_size); 0 pads. No vocabulary file to ship or download."""
    words = _WORD.findall(instruction.lower())[:max_words]
    ids = [1 + zlib.crc32(w.encode()) % (vocab_size - 1) for w in words]
    return ids + [0] * (max_words - len(ids))


class ConvStem(nn.Module):
    """uint8-range image -> grid x grid tokens of `width` channels, plus (with `keypoints`) one token
    of spatial-softmax keypoints: the expected (x, y) of each of K learned feature maps, which keeps
    positions precise where average pooling to a coarse grid blurs them (robomimic's encoder)."""

    def __init__(self, channels: Sequence[int], width: int, grid: int, keypoints: int = 0, film: bool = False) -> None:
        super().__init__()
        self.convs = nn.ModuleList()
        self.norms = nn.ModuleList()
        c_in = 3
        for i, c in enumerate(channels):
            self.convs.append(nn.Conv2d(c_in, c, 5 if i == 0 else 3, stride=2, padding=2 if i == 0 else 1))
            self.norms.append(nn.GroupNorm(8 if c % 8 == 0 else 1, c))
            c_in = c
        # FiLM: the instruction scales and shifts every stage's channels, so the features (and the
        # keypoints) can pick out the object the instruction names instead of every object
        self.films = nn.ModuleList(nn.Linear(width, 2 * c) for c in channels) if film else None
        if self.films is not None:
            for layer in self.films:
                nn.init.zeros_(layer.weight)
                nn.init.zeros_(layer.bias)
        self.to_grid = nn.Sequential(nn.Conv2d(c_in, width, 3, stride=2, padding=1), nn.AdaptiveAvgPool2d(grid))
        self.keypoints = keypoints
        if keypoints:
            self.to_maps = nn.Conv2d(c_in, keypoints, 1)
            self.log_temperature = nn.Parameter(torch.zeros(()))
            self.to_token = nn.Sequential(nn.Linear(2 * keypoints, width), nn.GELU(), nn.Linear(width, width))

    def forward(self, images: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] (and the instruction embedding (B, width) with FiLM) -> tokens."""
        f = images
        for i, (conv, norm) in enumerate(zip(self.convs, self.norms, strict=True)):
            f = norm(conv(f))
            if self.films is not None:
                assert cond is not None
                gamma, beta = self.films[i](cond).unsqueeze(-1).unsqueeze(-1).chunk(2, dim=1)
                f = f * (1.0 + gamma) + beta
            f = nn.functional.gelu(f)
        tokens = self.to_grid(f).flatten(2).transpose(1, 2)  # (B, grid*grid, width)
        if not self.keypoints:
            return tokens
        maps = self.to_maps(f)  # (B, K, h, w)
        b, k, h, w = maps.shape
        attn = torch.softmax(maps.flatten(2).float() / self.log_temperature.exp(), dim=-1).view(b, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=f.device)
        xs = torch.linspace(-1.0, 1.0, w, device=f.device)
        points = torch.stack([(attn.sum(2) * xs).sum(-1), (attn.sum(3) * ys).sum(-1)], dim=-1)  # (B, K, 2)
        point_token = self.to_token(points.flatten(1).to(tokens.dtype)).unsqueeze(1)
        return torch.cat([tokens, point_token], dim=1)


class OFTModel(nn.Module):
    """The network: returns normalised actions (B, K, A) and F0."""

    def __init__(self, cfg: OFTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.stems = nn.ModuleDict(
            {cam: ConvStem(cfg.stem_channels, w, cfg.grid, cfg.keypoints, cfg.film) for cam in cfg.cameras}
        )
        self.word_embed = nn.Embedding(cfg.vocab_size, w, padding_idx=0)
        # FiLM's instruction vector reads the word slots in order ("stack the red cube on the blue cube"
        # and "... blue ... red ..." hold the same words), not their bag
        self.instruction_mlp = (
            nn.Sequential(nn.Linear(cfg.max_words * w, w), nn.GELU(), nn.Linear(w, w)) if cfg.film else None
        )
        self.proprio_proj = nn.Sequential(nn.Linear(cfg.proprio_dim, w), nn.GELU(), nn.Linear(w, w))
        self.queries = nn.Parameter(torch.randn(cfg.num_queries, w) * 0.02)
        self.pos = nn.Parameter(torch.randn(cfg.num_tokens, w) * 0.02)
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(
                w, cfg.heads, int(w * cfg.mlp_ratio), cfg.dropout, activation="gelu", batch_first=True, norm_first=True
            )
            for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(w)
        per_query = cfg.chunk_size // cfg.num_queries
        self.head = nn.Sequential(nn.Linear(w, w), nn.GELU(), nn.Linear(w, per_query * cfg.action_dim))
        self.aux_head = nn.Sequential(nn.Linear(w, w), nn.GELU(), nn.Linear(w, cfg.aux_dim)) if cfg.aux_dim else None

    def forward(
        self,
        images: dict[str, torch.Tensor],
        words: torch.Tensor,
        proprio: torch.Tensor,
        with_aux: bool = False,
    ) -> tuple[torch.Tensor, ...]:
        """(actions (B, K, A), F0), and the auxiliary prediction (B, aux_dim) with `with_aux`."""
        cfg = self.cfg
        tokens, _, context = self.encode(images, words, proprio)
        q = tokens[:, -cfg.num_queries :]
        actions = self.head(q).reshape(proprio.shape[0], cfg.chunk_size, cfg.action_dim)
        if with_aux:
            if self.aux_head is None:
                raise ValueError("this model has no auxiliary head (aux_dim = 0)")
            return actions, context, self.aux_head(q.mean(1))
        return actions, context

    def encode(
        self, images: dict[str, torch.Tensor], words: torch.Tensor, proprio: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The top layer's tokens (layer-normed, (B, T, width)), their padding mask (B, T) and F0: what the
        action head reads, and what an autoregressive decoder can attend to (`server/ar.py`)."""
        cfg = self.cfg
        batch = proprio.shape[0]
        word_tokens = self.word_embed(words)
        cond = None
        if cfg.film:
            cond = self.instruction_mlp(word_tokens.flatten(1))  # padding embeds to zero (padding_idx)
        tokens = [self.stems[cam](images[cam], cond) for cam in cfg.cameras]
        tokens.append(word_tokens)
        tokens.append(self.proprio_proj(proprio).unsqueeze(1))
        tokens.append(self.queries.expand(batch, -1, -1))
        x = torch.cat(tokens, dim=1) + self.pos
        pad = torch.zeros(batch, x.shape[1], dtype=torch.bool, device=x.device)
        start = cfg.vision_tokens
        pad[:, start : start + cfg.max_words] = words == 0
        context = x
        for i, layer in enumerate(self.layers):
            x = layer(x, src_key_padding_mask=pad)
            if i == len(self.layers) - 2:
                context = x
        if cfg.context_mode == "pooled":
            keep = (~pad).unsqueeze(-1).to(context.dtype)
            context = (context * keep).sum(1) / keep.sum(1)
        return self.norm(x), pad, context


class OFTPlanner(Planner):
    """`OFTModel` behind the `Planner` interface: preprocessing, inference, unnormalisation."""

    def __init__(
        self,
        model: OFTModel,
        norm: Normalization | None = None,
        device: str = "cpu",
        trained: bool = False,
        checkpoint: str | None = None,
    ) -> None:
        self.model = model.to(device).eval()
        self.cfg = model.cfg
        self.norm = norm or Normalization(
            action_low=(-1.0,) * self.cfg.action_dim,
            action_high=(1.0,) * self.cfg.action_dim,
            proprio_mean=(0.0,) * self.cfg.proprio_dim,
            proprio_std=(1.0,) * self.cfg.proprio_dim,
        )
        self.device = device
        self.trained = trained
        self.checkpoint = checkpoint
        self._low = np.asarray(self.norm.action_low, np.float32)
        self._high = np.asarray(self.norm.action_high, np.float32)
        self._pmean = torch.tensor(self.norm.proprio_mean, dtype=torch.float32, device=device)
        self._pstd = torch.tensor(self.norm.proprio_std, dtype=torch.float32, device=device)

    @classmethod
    def fresh(cls, cfg: OFTConfig | None = None, seed: int = 0, device: str = "cpu") -> OFTPlanner:
        """Randomly initialised (untrained) planner, deterministic per seed."""
        torch.manual_seed(seed)
        return cls(OFTModel(cfg or OFTConfig()), device=device, trained=False)

    @staticmethod
    def _meta(path: Path) -> dict:
        meta = json.loads((path / CONFIG_FILE).read_text())
        if meta.get("model") != MODEL_NAME:
            raise ValueError(f"{path} holds a {meta.get('model')!r} checkpoint, not {MODEL_NAME!r}")
        return meta

    @classmethod
    def config_of(cls, path: str | Path) -> OFTConfig:
        """A checkpoint's architecture, without loading its weights."""
        return OFTConfig.model_validate(cls._meta(Path(path))["config"])

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> OFTPlanner:
        path = Path(path)
        meta = cls._meta(path)
        model = OFTModel(OFTConfig.model_validate(meta["config"]))
        model.load_state_dict(load_file(path / WEIGHTS_FILE, device="cpu"))
        # edges are told which model this is (folder name and weights hash), not where it lies on the server
        digest = hashlib.sha256((path / WEIGHTS_FILE).read_bytes()).hexdigest()[:16]
        identity = f"{path.resolve().name} (weights sha256 {digest})"
        return cls(
            model, Normalization.model_validate(meta["normalization"]), device, trained=True, checkpoint=identity
        )

    def save(self, path: str | Path, extra: dict | None = None) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
        save_file(state, path / WEIGHTS_FILE)
        meta = {
            "model": MODEL_NAME,
            "config": self.cfg.model_dump(mode="json"),
            "normalization": self.norm.model_dump(mode="json"),
            **(extra or {}),
        }
        (path / CONFIG_FILE).write_text(json.dumps(meta, indent=2))

    def spec(self) -> PlannerSpec:
        cfg = self.cfg
        dim = cfg.width
        return PlannerSpec(
            model=MODEL_NAME,
            chunk_size=cfg.chunk_size,
            action_dim=cfg.action_dim,
            proprio_dim=cfg.proprio_dim,
            action_low=tuple(self.norm.action_low),
            action_high=tuple(self.norm.action_high),
            image_shapes={cam: (cfg.image_size, cfg.image_size, 3) for cam in cfg.cameras},
            context_dim=dim,
            trained=self.trained,
            checkpoint=self.checkpoint,
            device=self.device,
        )

    def preprocess(
        self,
        observations: Sequence[Observation],
    ) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        images = {
            cam: torch.from_numpy(np.stack([o.images[cam] for o in observations]))
            .to(self.device)
            .permute(0, 3, 1, 2)
            .float()
            .div_(255.0)
            for cam in cfg.cameras
        }
        words = torch.tensor(
            [tokenize(o.instruction, cfg.vocab_size, cfg.max_words) for o in observations],
            dtype=torch.long,
            device=self.device,
        )
        proprio = torch.from_numpy(np.stack([o.proprio for o in observations]).astype(np.float32)).to(self.device)
        return images, words, (proprio - self._pmean) / self._pstd

    def unnormalize(self, actions: np.ndarray) -> np.ndarray:
        """OFT's a = 0.5 (x + 1)(q99 - q01) + q01, after clipping x to [-1, 1]."""
        return unnormalize(actions, self._low, self._high)

    @torch.inference_mode()
    def plan(self, observations: Sequence[Observation]) -> PlanBatch:
        images, words, proprio = self.preprocess(observations)
        actions, context = self.model(images, words, proprio)
        return PlanBatch(
            actions=self.unnormalize(actions.float().cpu().numpy()),
            contexts=np.ascontiguousarray(context.float().cpu().numpy()),
        )
