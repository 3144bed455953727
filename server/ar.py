"""`ar`: an autoregressive planner (OpenVLA's action tokens) and speculative decoding of its chunks.

The paper's third family of baselines (Spec-VLA) speeds up an autoregressive VLA: a small draft
model proposes action tokens and the big model checks them in one pass. This module holds the
pieces that do not depend on training:

- `ActionTokenizer`: OpenVLA's tokenisation. Each dimension of a normalised action in [-1, 1] falls
  in one of 256 equal bins, and a token decodes to its bin's centre.
- `ARModel`: the `oft` planner's observation encoder (`OFTModel.encode`, whose F0 comes from the same
  layer as `oft`'s, so a verifier can use it too) under a causal decoder. The decoder emits a chunk
  of `horizon` actions as `horizon * action_dim` tokens, dimension by dimension, cross-attending to
  the observation's tokens.
- `DraftModel`: a one-layer, narrow decoder over the same observation tokens. The target computes
  those once per chunk anyway, so a draft pass costs only its own small decoder. This is EAGLE's
  idea, reading the target's features, without its feature regression.
- `greedy_decode` and `speculative_decode`. The draft proposes `gamma` tokens, and the target scores
  all of them in one decoder pass. The longest accepted prefix is kept, then the target's own token
  at the first rejection (or after the last acceptance). Acceptance is exact (the draft token is the
  target's greedy choice) or relaxed, as in Spec-VLA (the bins lie at most `relax` apart). With exact
  acceptance the chunk is the one greedy decoding returns; both functions count their passes.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from safetensors.torch import load_file, save_file
from svvla.checkpoints import default_ar_checkpoint
from svvla.protocol import Observation
from svvla.server.oft import Normalization, OFTConfig, OFTModel, OFTPlanner
from svvla.server.planner import PlanBatch, Planner, PlannerSpec
from torch import nn

BINS = 256


class ActionTokenizer:
    """Normalised actions in [-1, 1] <-> bin indices 0 .. bins-1 (bins of equal width; OpenVLA's 256)."""

    def __init__(self, bins: int = BINS) -> None:
        self.bins = bins

    def encode(self, actions: np.ndarray | torch.Tensor) -> torch.Tensor:
        x = torch.as_tensor(actions, dtype=torch.float32).clamp(-1.0, 1.0)
        return ((x + 1.0) * (self.bins / 2.0)).floor().clamp(0, self.bins - 1).long()

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Each token's bin centre."""
        return (tokens.float() + 0.5) * (2.0 / self.bins) - 1.0


class ARConfig(BaseModel):
    """An `ar` planner: the observation encoder's architecture, the decoder's, the chunk it decodes."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    observation: OFTConfig = OFTConfig(aux_dim=0)
    horizon: int = Field(default=4, ge=1)  # actions per chunk (the paper's speculative-decoding row: 4)
    bins: int = Field(default=BINS, ge=2)
    decoder_depth: int = Field(default=2, ge=1)
    draft_width: int = Field(default=64, ge=8)
    draft_heads: int = Field(default=2, ge=1)

    @property
    def length(self) -> int:
        """Tokens per chunk."""
        return self.horizon * self.observation.action_dim


class _Decoder(nn.Module):
    """A causal token decoder cross-attending to observation tokens (projected to its width)."""

    def __init__(self, cfg: ARConfig, width: int, heads: int, depth: int) -> None:
        super().__init__()
        self.embed = nn.Embedding(cfg.bins + 1, width)  # the last index is the start token
        self.pos = nn.Parameter(torch.randn(cfg.length + 1, width) * 0.02)
        self.memory = nn.Linear(cfg.observation.width, width) if width != cfg.observation.width else nn.Identity()
        layer = nn.TransformerDecoderLayer(
            width, heads, 2 * width, 0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.layers = nn.TransformerDecoder(layer, depth)
        self.out = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, cfg.bins))
        self.start = cfg.bins

    def forward(self, prefix: torch.Tensor, memory: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        """Logits (B, n + 1, bins) for the tokens after the start token and each of `prefix` (B, n)."""
        start = torch.full((prefix.shape[0], 1), self.start, dtype=torch.long, device=prefix.device)
        seq = torch.cat([start, prefix], 1)
        x = self.embed(seq) + self.pos[: seq.shape[1]]
        causal = nn.Transformer.generate_square_subsequent_mask(seq.shape[1], device=seq.device, dtype=x.dtype)
        x = self.layers(x, self.memory(memory), tgt_mask=causal, tgt_is_causal=True, memory_key_padding_mask=pad)
        return self.out(x)


class ARModel(nn.Module):
    """The target: `OFTModel`'s encoder (F0 from its second-to-top layer) and a causal action decoder."""

    def __init__(self, cfg: ARConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = OFTModel(cfg.observation)
        obs = cfg.observation
        self.decoder = _Decoder(cfg, obs.width, obs.heads, cfg.decoder_depth)


class DraftModel(nn.Module):
    """The draft: a narrow one-layer decoder over the target's observation tokens."""

    def __init__(self, cfg: ARConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.decoder = _Decoder(cfg, cfg.draft_width, cfg.draft_heads, 1)


@dataclass
class Decoded:
    """A batch of decoded chunks and what they cost."""

    tokens: torch.Tensor  # (B, horizon * action_dim)
    context: torch.Tensor  # F0 (B, ...)
    target_passes: int  # decoder passes of the target (its one encoder pass not counted)
    draft_passes: int = 0
    accepted: list[int] | None = None  # draft tokens accepted at each verification pass


@torch.inference_mode()
def decode_tokens(decoder: nn.Module, memory: torch.Tensor, pad: torch.Tensor, length: int) -> torch.Tensor:
    """Greedy tokens (B, length) of one decoder over encoded observations: one pass per token."""
    tokens = torch.zeros((memory.shape[0], 0), dtype=torch.long, device=memory.device)
    for _ in range(length):
        nxt = decoder(tokens, memory, pad)[:, -1].argmax(-1, keepdim=True)
        tokens = torch.cat([tokens, nxt], 1)
    return tokens


@torch.inference_mode()
def greedy_decode(
    model: ARModel, images: dict[str, torch.Tensor], words: torch.Tensor, proprio: torch.Tensor
) -> Decoded:
    """Plain greedy decoding: one target decoder pass per token."""
    memory, pad, context = model.encoder.encode(images, words, proprio)
    tokens = decode_tokens(model.decoder, memory, pad, model.cfg.length)
    return Decoded(tokens, context, target_passes=model.cfg.length)


@torch.inference_mode()
def speculative_decode(
    model: ARModel,
    draft: DraftModel,
    images: dict[str, torch.Tensor],
    words: torch.Tensor,
    proprio: torch.Tensor,
    gamma: int = 4,
    relax: int = 0,
) -> Decoded:
    """Draft `gamma` tokens, verify them in one target pass, keep the accepted prefix and the target's
    next token; `relax` > 0 accepts a draft token within that many bins of the target's choice
    (Spec-VLA's relaxed acceptance; 0: exact). One observation at a time (accepted lengths differ)."""
    if proprio.shape[0] != 1:
        raise ValueError("speculative decoding runs one observation at a time")
    if gamma < 1 or relax < 0:
        raise ValueError("gamma must be >= 1 and relax >= 0")
    memory, pad, context = model.encoder.encode(images, words, proprio)
    out = speculate(model.decoder, draft.decoder, memory, pad, model.cfg.length, gamma, relax)
    return replace(out, context=context)


@torch.inference_mode()
def speculate(
    target: nn.Module, draft: nn.Module, memory: torch.Tensor, pad: torch.Tensor, length: int, gamma: int, relax: int
) -> Decoded:
    """`speculative_decode` over one encoded observation (`memory` (1, T, width)); its context is empty."""
    tokens = torch.zeros((1, 0), dtype=torch.long, device=memory.device)
    target_passes = draft_passes = 0
    accepted: list[int] = []
    while tokens.shape[1] < length:
        n = min(gamma, length - tokens.shape[1])
        proposal = tokens
        for _ in range(n):  # the draft's greedy proposal, one draft pass per token
            nxt = draft(proposal, memory, pad)[:, -1].argmax(-1, keepdim=True)
            proposal = torch.cat([proposal, nxt], 1)
            draft_passes += 1
        drafted = proposal[:, tokens.shape[1] :]
        # one target pass scores every drafted position and the one after the last
        choice = target(proposal, memory, pad)[:, tokens.shape[1] :].argmax(-1)  # (1, n + 1)
        target_passes += 1
        ok = (drafted - choice[:, :n]).abs() <= relax
        k = int(ok[0].long().cumprod(0).sum())  # the accepted prefix
        accepted.append(k)
        keep = drafted[:, :k]
        if tokens.shape[1] + k < length:  # the target's own token where the draft was rejected (or after it)
            keep = torch.cat([keep, choice[:, k : k + 1]], 1)
        tokens = torch.cat([tokens, keep], 1)
    return Decoded(tokens[:, :length], memory.new_zeros(0), target_passes, draft_passes, accepted)


MODEL_NAME = "ar"
WEIGHTS_FILE = "model.safetensors"
DRAFT_FILE = "draft.safetensors"
CONFIG_FILE = "config.json"


class ARPlanner(Planner):
    """`ARModel` (and a `DraftModel`, for speculative decoding) behind the `Planner` interface: chunks of
    `horizon` actions decoded token by token; each chunk's decoder passes go back in its reply."""

    def __init__(
        self,
        model: ARModel,
        draft: DraftModel | None = None,
        norm: Normalization | None = None,
        device: str = "cpu",
        trained: bool = False,
        checkpoint: str | None = None,
        gamma: int = 4,
        relax: int = 0,
        decoding: str | None = None,
    ) -> None:
        self.model = model.to(device).eval()
        self.draft = draft.to(device).eval() if draft is not None else None
        self.cfg = model.cfg
        self.decoding = decoding or ("speculative" if draft is not None else "greedy")
        if self.decoding not in DECODINGS:
            raise ValueError(f"decoding {self.decoding!r}: one of {', '.join(DECODINGS)}")
        if self.decoding == "speculative" and draft is None:
            raise ValueError("speculative decoding needs a draft model (this checkpoint has none)")
        if gamma < 1 or relax < 0:
            raise ValueError("gamma must be >= 1 and relax >= 0")
        self.gamma, self.relax = gamma, relax
        # observations are read as the `oft` planner reads them (its preprocessing and bounds)
        self.reader = OFTPlanner(model.encoder, norm, device, trained, checkpoint)
        self.tokenizer = ActionTokenizer(self.cfg.bins)

    @classmethod
    def fresh(
        cls, cfg: ARConfig | None = None, seed: int = 0, device: str = "cpu", draft: bool = True, **decoding: Any
    ) -> ARPlanner:
        """Randomly initialised (untrained), deterministic per seed; with a draft model unless `draft` is
        False; `decoding` (decoding, gamma, relax) as the constructor takes them."""
        torch.manual_seed(seed)
        cfg = cfg or ARConfig()
        return cls(ARModel(cfg), DraftModel(cfg) if draft else None, device=device, **decoding)

    @classmethod
    def from_oft(
        cls, oft: OFTPlanner, horizon: int = 4, decoder_depth: int = 2, seed: int = 0, draft: bool = False
    ) -> ARPlanner:
        """An untrained decoder (and draft) over a trained `oft` planner's encoder, its weights and
        normalisation: the observation tokens and F0 are that planner's."""
        torch.manual_seed(seed)
        cfg = ARConfig(observation=oft.cfg, horizon=horizon, decoder_depth=decoder_depth)
        model = ARModel(cfg)
        model.encoder.load_state_dict(oft.model.state_dict())
        return cls(model, DraftModel(cfg) if draft else None, oft.norm, oft.device, trained=oft.trained)

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu", **decoding: Any) -> ARPlanner:
        """A saved planner; `decoding` (decoding, gamma, relax) overrides what the checkpoint stores."""
        path = Path(path)
        meta = json.loads((path / CONFIG_FILE).read_text())
        if meta.get("model") != MODEL_NAME:
            raise ValueError(f"{path} holds a {meta.get('model')!r} checkpoint, not {MODEL_NAME!r}")
        cfg = ARConfig.model_validate(meta["config"])
        model = ARModel(cfg)
        model.load_state_dict(load_file(path / WEIGHTS_FILE, device="cpu"))
        draft = None
        if (path / DRAFT_FILE).is_file():
            draft = DraftModel(cfg)
            draft.load_state_dict(load_file(path / DRAFT_FILE, device="cpu"))
        digest = hashlib.sha256((path / WEIGHTS_FILE).read_bytes()).hexdigest()[:16]
        settings = {**meta.get("decoding", {}), **{k: v for k, v in decoding.items() if v is not None}}
        return cls(
            model,
            draft,
            Normalization.model_validate(meta["normalization"]),
            device,
            trained=True,
            checkpoint=f"{path.resolve().name} (weights sha256 {digest})",
            gamma=int(settings.get("gamma", 4)),
            relax=int(settings.get("relax", 0)),
            decoding=settings.get("decoding"),
        )

    def save(self, path: str | Path, extra: dict | None = None) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        save_file({k: v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}, path / WEIGHTS_FILE)
        if self.draft is not None:
            state = {k: v.detach().cpu().contiguous() for k, v in self.draft.state_dict().items()}
            save_file(state, path / DRAFT_FILE)
        meta = {
            "model": MODEL_NAME,
            "config": self.cfg.model_dump(mode="json"),
            "normalization": self.reader.norm.model_dump(mode="json"),
            "decoding": {"decoding": self.decoding, "gamma": self.gamma, "relax": self.relax},
            **(extra or {}),
        }
        (path / CONFIG_FILE).write_text(json.dumps(meta, indent=2))

    def spec(self) -> PlannerSpec:
        return replace(self.reader.spec(), model=MODEL_NAME, chunk_size=self.cfg.horizon)

    @torch.inference_mode()
    def plan(self, observations: Sequence[Observation]) -> PlanBatch:
        images, words, proprio = self.reader.preprocess(observations)
        if self.decoding == "greedy":  # plain greedy decoding, the whole batch at once
            out = greedy_decode(self.model, images, words, proprio)
            tokens, contexts = out.tokens, out.context
            passes = np.array([[out.target_passes, 0]] * len(observations))
        else:  # one encoder pass for the batch, then speculative decoding one observation at a time
            assert self.draft is not None
            memory, pad, contexts = self.model.encoder.encode(images, words, proprio)
            outs = [
                speculate(
                    self.model.decoder,
                    self.draft.decoder,
                    memory[i : i + 1],
                    pad[i : i + 1],
                    self.cfg.length,
                    self.gamma,
                    self.relax,
                )
                for i in range(len(observations))
            ]
            tokens = torch.cat([o.tokens for o in outs])
            passes = np.array([[o.target_passes, o.draft_passes] for o in outs])
        normalised = self.tokenizer.decode(tokens).reshape(len(observations), self.cfg.horizon, -1)
        return PlanBatch(
            actions=self.reader.unnormalize(normalised.cpu().numpy()),
            contexts=np.ascontiguousarray(contexts.float().cpu().numpy()),
            passes=passes,
        )


DECODINGS = ("greedy", "speculative")
OPTIONS = ("decoding", "gamma", "relax")


def serve(checkpoint: Path | None, device: str, seed: int, **options: str) -> ARPlanner:
    """`svvla-planner-server --model ar [--option decoding=greedy|speculative --option gamma=G --option
    relax=R]` (the `svvla.planners` entry point): the checkpoint, else the shipped one, else a fresh
    (untrained) planner with its draft model; the options override the decoding the checkpoint stores."""
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise ValueError(f"--option {unknown[0]}: the ar planner takes {', '.join(OPTIONS)}")
    try:
        numbers = {k: int(options[k]) for k in ("gamma", "relax") if k in options}
    except ValueError:
        raise ValueError("--option gamma and relax take whole numbers") from None
    decoding = {"decoding": options.get("decoding"), **numbers}
    checkpoint = checkpoint or default_ar_checkpoint()
    if checkpoint is not None:
        return ARPlanner.load(checkpoint, device, **decoding)
    return ARPlanner.fresh(seed=seed, device=device, **decoding)
