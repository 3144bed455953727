"""The `oft` planner and the verifier: shapes, F0's source layer, checkpoints, normalisation, ablations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from svvla.client.deviation import deviation, normalize_action
from svvla.client.verifier import VARIANTS, TorchVerifier, VerifierConfig, variant_flags
from svvla.protocol import Observation
from svvla.server.oft import Normalization, OFTConfig, OFTModel, OFTPlanner, tokenize

SMALL = OFTConfig(image_size=64, grid=2, stem_channels=(16, 16), width=32, depth=3, heads=2)


def obs(seed: int, size: int = 64, text: str = "put the red cube on the white plate") -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(
        images={c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in ("agentview", "wrist")},
        proprio=rng.standard_normal(8).astype(np.float32),
        instruction=text,
    )


def test_chunk_shape_and_context_from_the_second_to_top_layer() -> None:
    planner = OFTPlanner.fresh(SMALL, seed=1)
    out = planner.plan([obs(0), obs(1)])
    assert out.actions.shape == (2, 64, 7) and out.contexts.shape == (2, 32)
    captured: list[torch.Tensor] = []
    handle = planner.model.layers[-2].register_forward_hook(lambda m, i, o: captured.append(o))
    images, words, proprio = planner.preprocess([obs(0)])
    with torch.inference_mode():
        _, context = planner.model(images, words, proprio)
    handle.remove()
    keep = (words != 0).float()
    vision = SMALL.vision_tokens
    mask = torch.ones(1, captured[0].shape[1])
    mask[:, vision : vision + SMALL.max_words] = keep
    pooled = (captured[0] * mask.unsqueeze(-1)).sum(1) / mask.sum()
    torch.testing.assert_close(context, pooled, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(context, captured[0].mean(1))  # padding words are left out of the pool


def test_instruction_and_images_change_the_plan() -> None:
    planner = OFTPlanner.fresh(SMALL, seed=1)
    base = planner.plan([obs(0)]).actions
    assert not np.allclose(base, planner.plan([obs(0, text="put the blue cube on the black plate")]).actions)
    assert not np.allclose(base, planner.plan([obs(9)]).actions)
    np.testing.assert_allclose(base, planner.plan([obs(0)]).actions)


def test_token_context_mode_returns_the_whole_sequence() -> None:
    cfg = SMALL.model_copy(update={"context_mode": "tokens"})
    out = OFTPlanner(OFTModel(cfg)).plan([obs(0)])
    assert out.contexts.shape == (1, cfg.num_tokens, cfg.width)


def test_checkpoint_round_trip_keeps_weights_and_bounds(tmp_path: Path) -> None:
    torch.manual_seed(0)
    norm = Normalization(action_low=(-0.5,) * 7, action_high=(0.25,) * 7)
    planner = OFTPlanner(OFTModel(SMALL), norm)
    planner.save(tmp_path / "ck", extra={"note": "test"})
    loaded = OFTPlanner.load(tmp_path / "ck")
    np.testing.assert_array_equal(loaded.plan([obs(3)]).actions, planner.plan([obs(3)]).actions)
    spec = loaded.spec()
    assert spec.trained and spec.action_low == (-0.5,) * 7 and spec.action_high == (0.25,) * 7
    assert np.all(loaded.plan([obs(3)]).actions <= 0.25 + 1e-6)


def test_unnormalise_and_normalise_are_inverse() -> None:
    low, high = np.array([-0.2, 0, -1, 0.1, -3, 2, -1.0]), np.array([0.4, 1, 1, 0.5, 3, 4, 1.0])
    planner = OFTPlanner(OFTModel(SMALL), Normalization(action_low=tuple(low), action_high=tuple(high)))
    x = np.random.default_rng(0).uniform(-1, 1, (10, 7))
    np.testing.assert_allclose(normalize_action(planner.unnormalize(x), low, high), x, atol=1e-5)


def test_deviation_is_l1_over_twice_the_action_dim() -> None:
    low, high = -np.ones(7), np.ones(7)
    assert deviation(np.zeros(7), np.zeros(7), low, high) == 0.0
    assert deviation(np.ones(7), -np.ones(7), low, high) == pytest.approx(1.0)
    assert deviation(np.full(7, 0.5), np.zeros(7), low, high) == pytest.approx(0.25)
    # bounds matter: a planned 0.1 in a [0, 0.2] dimension is the middle (0), not 0.1
    low2, high2 = np.zeros(7), np.full(7, 0.2)
    assert deviation(np.zeros(7), np.full(7, 0.1), low2, high2) == pytest.approx(0.0, abs=1e-9)
    assert deviation(np.zeros(7), np.full(7, 0.2), low2, high2) == pytest.approx(0.5)
    one_off = np.zeros(7)
    one_off[6] = 1.0
    assert deviation(one_off, np.zeros(7), low, high) == pytest.approx(0.5 / 7)
    assert deviation(one_off, np.zeros(7), low, high, only=6) == pytest.approx(0.5)  # the gripper alone
    assert deviation(one_off, np.zeros(7), low, high, skip=6) == 0.0
    with pytest.raises(ValueError):
        deviation(one_off, np.zeros(7), low, high, skip=6, only=6)
    assert deviation(one_off, np.zeros(7), low, high, offset=one_off) == 0.0  # the gap it started with
    assert deviation(np.zeros(7), np.zeros(7), low, high, offset=one_off) == pytest.approx(0.5 / 7)


@pytest.mark.parametrize(("use_image", "use_context"), [(True, True), (False, True), (True, False)])
def test_verifier_variants_use_exactly_their_inputs(use_image: bool, use_context: bool) -> None:
    v = TorchVerifier.fresh(
        VerifierConfig(image_size=64, context_dim=16, use_image=use_image, use_context=use_context), seed=0
    )
    rng = np.random.default_rng(0)
    img, ctx = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8), rng.standard_normal(16).astype(np.float32)
    a = v.reference_action(img, ctx)
    assert a.shape == (7,) and np.all(np.isfinite(a))
    other_img = v.reference_action(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8), ctx)
    other_ctx = v.reference_action(img, rng.standard_normal(16).astype(np.float32))
    assert (not np.allclose(a, other_img)) is use_image
    assert (not np.allclose(a, other_ctx)) is use_context


def test_plan_aware_verifier_starts_from_the_plan_and_corrects_it_from_every_input(tmp_path: Path) -> None:
    cfg = VerifierConfig(image_size=64, context_dim=16, use_plan=True)
    v = TorchVerifier.fresh(cfg, seed=0)
    rng = np.random.default_rng(0)
    img, ctx = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8), rng.standard_normal(16).astype(np.float32)
    plan = rng.uniform(-1, 1, 7).astype(np.float32)
    np.testing.assert_allclose(v.reference_action(img, ctx, plan), plan, atol=1e-6)  # untrained: E_t = 0
    with pytest.raises(ValueError, match="planned action"):
        v.reference_action(img, ctx)
    with torch.no_grad():  # as training would: a non-zero correction head
        v.model.head[-1].weight.normal_(0.0, 0.5)
    a = v.reference_action(img, ctx, plan)
    assert not np.allclose(a, plan, atol=1e-3)
    other_plan = rng.uniform(-1, 1, 7).astype(np.float32)
    for changed in (
        v.reference_action(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8), ctx, plan),
        v.reference_action(img, rng.standard_normal(16).astype(np.float32), plan),
        v.reference_action(img, ctx, other_plan) - other_plan + plan,  # the correction itself depends on a_t
    ):
        assert not np.allclose(a, changed, atol=1e-4)
    v.save(tmp_path / "v")
    w = TorchVerifier.load(tmp_path / "v")
    assert w.cfg.use_plan and variant_flags(w.cfg) == VARIANTS["plan"]
    np.testing.assert_array_equal(w.reference_action(img, ctx, plan), a)


def test_verifier_checkpoint_round_trip_and_context_check(tmp_path: Path) -> None:
    v = TorchVerifier.fresh(VerifierConfig(image_size=64, context_dim=16), seed=2)
    v.save(tmp_path / "v")
    w = TorchVerifier.load(tmp_path / "v")
    img, ctx = np.zeros((64, 64, 3), np.uint8), np.ones(16, np.float32)
    np.testing.assert_array_equal(v.reference_action(img, ctx), w.reference_action(img, ctx))
    assert w.trained
    with pytest.raises(ValueError, match="F0"):
        w.check_context(32)
    with pytest.raises(ValueError):
        VerifierConfig(use_image=False, use_context=False)


def test_tokenizer_is_stable_and_padded() -> None:
    ids = tokenize("Put the RED cube!", 1024, 8)
    assert ids == tokenize("put the red cube", 1024, 8)
    assert len(ids) == 8 and ids[4:] == [0] * 4 and all(0 < i < 1024 for i in ids[:4])


def _timm_reference(state: dict[str, torch.Tensor], images: torch.Tensor, heads: int, depth: int) -> torch.Tensor:
    """timm's ViT forward written out from its state dict alone (pre-logits CLS feature)."""
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    w, bias = state["patch_embed.proj.weight"], state["patch_embed.proj.bias"]
    x = torch.nn.functional.conv2d((images - mean) / std, w, bias, stride=16)
    x = x.flatten(2).transpose(1, 2)
    x = torch.cat([state["cls_token"].expand(x.shape[0], -1, -1), x], 1) + state["pos_embed"]
    ln = torch.nn.functional.layer_norm
    for i in range(depth):
        p = {k.split(".", 2)[2]: v for k, v in state.items() if k.startswith(f"blocks.{i}.")}
        h = ln(x, x.shape[-1:], p["norm1.weight"], p["norm1.bias"], eps=1e-6)
        b, n, d = h.shape
        qkv = (
            (h @ p["attn.qkv.weight"].T + p["attn.qkv.bias"]).reshape(b, n, 3, heads, d // heads).permute(2, 0, 3, 1, 4)
        )
        att = ((qkv[0] @ qkv[1].transpose(-2, -1)) * (d // heads) ** -0.5).softmax(-1)
        x = x + ((att @ qkv[2]).transpose(1, 2).reshape(b, n, d) @ p["attn.proj.weight"].T + p["attn.proj.bias"])
        h = ln(x, x.shape[-1:], p["norm2.weight"], p["norm2.bias"], eps=1e-6)
        h = torch.nn.functional.gelu(h @ p["mlp.fc1.weight"].T + p["mlp.fc1.bias"])
        x = x + (h @ p["mlp.fc2.weight"].T + p["mlp.fc2.bias"])
    return ln(x, x.shape[-1:], state["norm.weight"], state["norm.bias"], eps=1e-6)[:, 0]


def _timm_state(dim: int, depth: int, grid: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """A random state dict with timm `vit_*_patch16` key names and shapes (classifier included)."""
    g = torch.Generator().manual_seed(seed)

    def r(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g) * 0.05

    shapes = {
        "patch_embed.proj.weight": (dim, 3, 16, 16),
        "patch_embed.proj.bias": (dim,),
        "cls_token": (1, 1, dim),
        "pos_embed": (1, grid * grid + 1, dim),
        "norm.weight": (dim,),
        "norm.bias": (dim,),
        "head.weight": (1000, dim),
        "head.bias": (1000,),
    }
    block = {
        "norm1.weight": (dim,),
        "norm1.bias": (dim,),
        "attn.qkv.weight": (3 * dim, dim),
        "attn.qkv.bias": (3 * dim,),
        "attn.proj.weight": (dim, dim),
        "attn.proj.bias": (dim,),
        "norm2.weight": (dim,),
        "norm2.bias": (dim,),
        "mlp.fc1.weight": (4 * dim, dim),
        "mlp.fc1.bias": (4 * dim,),
        "mlp.fc2.weight": (dim, 4 * dim),
        "mlp.fc2.bias": (dim,),
    }
    for i in range(depth):
        shapes.update({f"blocks.{i}.{k}": v for k, v in block.items()})
    state = {k: r(*v) for k, v in shapes.items()}
    for k in state:
        if k.endswith(("norm.weight", "norm1.weight", "norm2.weight")):
            state[k] += 1.0
    return state


def test_timm_format_vit_weights_load_and_compute_what_timm_computes(tmp_path) -> None:
    from safetensors.torch import save_file
    from svvla.client.verifier import VIT_TINY, TinyViT, VerifierConfig, load_timm_vit

    depth = 2  # ViT-Tiny's width and heads, fewer blocks to keep the test quick
    state = _timm_state(VIT_TINY["dim"], depth, grid=14)
    save_file(state, tmp_path / "vit.safetensors")
    torch.save(state, tmp_path / "vit.pth")
    images = torch.rand(2, 3, 224, 224, generator=torch.Generator().manual_seed(1))
    expected = _timm_reference(state, images, heads=VIT_TINY["heads"], depth=depth)
    for name in ("vit.safetensors", "vit.pth"):
        encoder = TinyViT(VerifierConfig(image_size=224, **{**VIT_TINY, "depth": depth})).eval()
        unused = load_timm_vit(encoder, tmp_path / name)
        assert sorted(unused) == ["head.bias", "head.weight"]
        with torch.no_grad():
            torch.testing.assert_close(encoder(images), expected, atol=2e-5, rtol=1e-4)

    # at the project's 128x128 the 14x14 position grid is resampled to 8x8; the CLS position is kept
    small = TinyViT(VerifierConfig(image_size=128, **{**VIT_TINY, "depth": depth}))
    load_timm_vit(small, tmp_path / "vit.safetensors")
    assert small.pos.shape == (1, 65, VIT_TINY["dim"])
    torch.testing.assert_close(small.pos[:, 0], state["pos_embed"][:, 0])
    # a file for another architecture is refused, naming what is missing
    del state["blocks.1.mlp.fc2.bias"]
    save_file(state, tmp_path / "broken.safetensors")
    with pytest.raises(ValueError, match="lacks encoder weights"):
        load_timm_vit(
            TinyViT(VerifierConfig(image_size=224, **{**VIT_TINY, "depth": depth})), tmp_path / "broken.safetensors"
        )


def test_film_conditioning_reads_word_order() -> None:
    """The same words in another order name another goal; FiLM must see the difference."""
    planner = OFTPlanner.fresh(SMALL, seed=1)
    a, b = "stack the red cube on the blue cube", "stack the blue cube on the red cube"
    words = torch.tensor([tokenize(t, SMALL.vocab_size, SMALL.max_words) for t in (a, b)])
    assert sorted(words[0].tolist()) == sorted(words[1].tolist())
    with torch.inference_mode():
        cond = planner.model.instruction_mlp(planner.model.word_embed(words).flatten(1))
    assert not torch.allclose(cond[0], cond[1])


def test_a_loaded_planner_tells_edges_its_name_and_weights_hash_not_its_path(tmp_path) -> None:
    import hashlib

    from svvla.server.oft import WEIGHTS_FILE, OFTPlanner

    folder = tmp_path / "deep" / "where" / "my-planner"
    OFTPlanner.fresh(seed=1).save(folder)
    named = OFTPlanner.load(folder).spec().checkpoint
    digest = hashlib.sha256((folder / WEIGHTS_FILE).read_bytes()).hexdigest()[:16]
    assert named == f"my-planner (weights sha256 {digest})" and str(tmp_path) not in named
