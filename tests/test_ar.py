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


def test_an_ar_planner_is_served_and_says_what_each_chunk_cost(tmp_path, endpoint: str) -> None:
    from svvla.client import PlannerClient
    from svvla.protocol import Observation
    from svvla.protocol.actions import normalize
    from svvla.server.ar import ARPlanner

    from .conftest import start_server

    torch.manual_seed(3)
    planner = ARPlanner(ARModel(TINY), DraftModel(TINY), gamma=3)
    planner.save(tmp_path / "ar")
    loaded = ARPlanner.load(tmp_path / "ar")
    assert loaded.gamma == 3 and loaded.draft is not None and loaded.spec().chunk_size == TINY.horizon
    rng = np.random.default_rng(0)
    obs = Observation(
        images={c: rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for c in ("agentview", "wrist")},
        proprio=rng.normal(size=8).astype(np.float32),
        instruction="put the bowl on the plate",
    )
    here = loaded.plan([obs])
    np.testing.assert_array_equal(here.actions, planner.plan([obs]).actions)  # the saved weights, exactly
    server = start_server(endpoint, "srv-ar", "--model", "ar", "--checkpoint", str(tmp_path / "ar"))
    try:
        with PlannerClient([endpoint], model="ar") as client:
            client.wait_for_server(timeout=60)
            info = client.info()
            assert (info.model, info.chunk_size, info.trained) == ("ar", TINY.horizon, True)
            plan = client.plan(obs, timeout=30)
    finally:
        server.kill()
        server.wait()
    assert plan.actions.shape == (TINY.horizon, 7)
    np.testing.assert_allclose(plan.actions, here.actions[0], atol=1e-6)  # the same greedy-exact chunk
    # every action dimension decodes to a bin centre, and the reply counts the passes it took
    bins = (normalize(plan.actions, np.array(info.action_low), np.array(info.action_high)) + 1) * 128 - 0.5
    np.testing.assert_allclose(bins, np.round(bins), atol=1e-3)
    timing = plan.server_timing
    assert timing.target_passes == int(here.passes[0, 0]) and 1 <= timing.target_passes <= TINY.length
    assert timing.draft_passes == int(here.passes[0, 1]) and timing.draft_passes >= timing.target_passes - 1
