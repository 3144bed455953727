"""The autoregressive planner's pieces: OpenVLA's action tokens, and speculative decoding that returns
exactly what greedy decoding returns (exact acceptance) in fewer target passes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from svvla.server.ar import ActionTokenizer, ARConfig, ARModel, DraftModel, greedy_decode, speculative_decode
from svvla.server.oft import OFTConfig

TINY = ARConfig(
    observation=OFTConfig(image_size=32, grid=2, stem_channels=(8,), width=32, depth=2, heads=2, aux_dim=0),
    decoder_depth=2,
    draft_width=16,
)


def observation(seed: int) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    images = {cam: torch.rand(1, 3, 32, 32, generator=g) for cam in ("agentview", "wrist")}
    words = torch.randint(1, 1000, (1, 16), generator=g)
    words[:, 6:] = 0
    return images, words, torch.randn(1, 8, generator=g)


def test_action_tokens_are_256_equal_bins_decoded_to_their_centres() -> None:
    tok = ActionTokenizer()
    x = torch.linspace(-1, 1, 1001)
    t = tok.encode(x)
    assert int(t.min()) == 0 and int(t.max()) == 255 and int(tok.encode(torch.tensor(-0.001))) == 127
    assert torch.all((tok.decode(t) - x).abs() <= 1 / 256 + 1e-6)  # within half a bin of 2/256
    assert torch.equal(tok.encode(tok.decode(torch.arange(256))), torch.arange(256))
    assert torch.equal(tok.encode(torch.tensor([-3.0, 3.0])), torch.tensor([0, 255]))  # clipped


@pytest.fixture(scope="module")
def models() -> tuple[ARModel, DraftModel]:
    torch.manual_seed(0)
    return ARModel(TINY).eval(), DraftModel(TINY).eval()


@pytest.mark.parametrize("gamma", [1, 3, 5])
def test_exact_speculative_decoding_returns_the_greedy_chunk(models: tuple[ARModel, DraftModel], gamma: int) -> None:
    model, draft = models
    for seed in range(4):
        obs = observation(seed)
        greedy = greedy_decode(model, *obs)
        spec = speculative_decode(model, draft, *obs, gamma=gamma)
        assert torch.equal(spec.tokens, greedy.tokens) and spec.tokens.shape == (1, TINY.length)
        torch.testing.assert_close(spec.context, greedy.context)
        assert greedy.target_passes == TINY.length and spec.target_passes == len(spec.accepted or [])
        assert spec.draft_passes <= gamma * spec.target_passes


def test_a_draft_that_is_always_right_needs_one_target_pass_per_gamma_plus_one_tokens(
    models: tuple[ARModel, DraftModel],
) -> None:
    model, _ = models
    perfect = DraftModel(TINY)
    perfect.decoder = model.decoder  # proposes exactly the target's greedy tokens
    obs = observation(7)
    spec = speculative_decode(model, perfect, *obs, gamma=4)
    assert torch.equal(spec.tokens, greedy_decode(model, *obs).tokens)
    assert spec.target_passes == math.ceil(TINY.length / 5) == 6 and spec.accepted == [4, 4, 4, 4, 4, 3]
    assert spec.draft_passes == 4 * 5 + 3


def test_relaxed_acceptance_trades_exactness_for_target_passes(models: tuple[ARModel, DraftModel]) -> None:
    model, draft = models
    passes = []
    for relax in (0, 8, 64, 255):
        specs = [speculative_decode(model, draft, *observation(s), gamma=4, relax=relax) for s in range(3)]
        passes.append(sum(s.target_passes for s in specs))
        if relax == 255:  # every draft token lies within 255 bins: all accepted, the draft's own chunk
            assert all(s.accepted == [4, 4, 4, 4, 4, 3] for s in specs)
    assert passes[-1] == 3 * 6 < passes[0]  # everything accepted: the fewest passes there can be
    with pytest.raises(ValueError):
        speculative_decode(model, draft, *observation(0), gamma=0)
    batch = {k: v.repeat(2, 1, 1, 1) for k, v in observation(0)[0].items()}
    with pytest.raises(ValueError, match="one observation"):
        speculative_decode(model, draft, batch, observation(0)[1].repeat(2, 1), torch.zeros(2, 8))
    assert np.isfinite(ActionTokenizer().decode(specs[0].tokens).numpy()).all()
