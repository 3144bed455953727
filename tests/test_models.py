"""The `oft` planner and the verifier: shapes, F0's source layer, checkpoints, normalisation, ablations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from svvla.client.deviation import deviation, normalize_action
from svvla.client.verifier import TorchVerifier, VerifierConfig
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
    vision = 2 * SMALL.grid**2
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
