"""The autoregressive planner's pieces: OpenVLA's action tokens, and speculative decoding that returns
exactly what greedy decoding returns (exact acceptance) in fewer target passes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from svvla.server.ar import ActionTokenizer, ARConfig, ARModel, DraftModel, greedy_decode, speculative_decode
from svvla.server.oft import OFTConfig

pytestmark = pytest.mark.process  # an ar planner server process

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


def test_server_options_choose_the_decoding_and_refuse_what_does_not_fit(tmp_path) -> None:
    from svvla.server import plugins
    from svvla.server.ar import ARPlanner, serve

    torch.manual_seed(5)
    ARPlanner(ARModel(TINY), DraftModel(TINY), gamma=3).save(tmp_path / "with-draft")
    ARPlanner(ARModel(TINY)).save(tmp_path / "no-draft")
    assert serve(tmp_path / "with-draft", "cpu", 0).decoding == "speculative"  # what the checkpoint says
    greedy = plugins.load("ar", tmp_path / "with-draft", "cpu", 0, plugins.parse_options(["decoding=greedy"]))
    assert isinstance(greedy, ARPlanner) and greedy.decoding == "greedy"
    relaxed = serve(tmp_path / "with-draft", "cpu", 0, gamma="6", relax="2")
    assert (relaxed.decoding, relaxed.gamma, relaxed.relax) == ("speculative", 6, 2)
    assert serve(tmp_path / "no-draft", "cpu", 0).decoding == "greedy"
    with pytest.raises(ValueError, match="needs a draft"):
        serve(tmp_path / "no-draft", "cpu", 0, decoding="speculative")
    with pytest.raises(ValueError, match="takes decoding, gamma, relax"):
        serve(tmp_path / "with-draft", "cpu", 0, beam="2")
    with pytest.raises(ValueError, match="whole numbers"):
        serve(tmp_path / "with-draft", "cpu", 0, gamma="four")
    with pytest.raises(ValueError, match="key=value"):
        plugins.parse_options(["gamma"])
    rng = np.random.default_rng(1)
    from svvla.protocol import Observation

    obs = Observation(
        images={c: rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for c in ("agentview", "wrist")},
        proprio=rng.normal(size=8).astype(np.float32),
        instruction="open the drawer",
    )
    out = greedy.plan([obs, obs])
    assert out.passes.tolist() == [[TINY.length, 0]] * 2  # greedy: a pass per token, no draft
    spec = serve(tmp_path / "with-draft", "cpu", 0).plan([obs, obs])
    np.testing.assert_array_equal(spec.actions, out.actions)  # exact acceptance: the greedy chunk, batched
    assert np.all(spec.passes[:, 0] <= TINY.length) and np.all(spec.passes[:, 1] > 0)


@pytest.fixture(scope="module")
def trained_ar(tmp_path_factory: pytest.TempPathFactory):
    """A tiny ar planner trained on four recorded demonstrations over a fresh oft encoder (128 px, as the
    edge renders), with its draft, and the lines its trainer printed."""
    from svvla.server.oft import OFTPlanner
    from svvla.sim.record import CollectConfig, collect
    from svvla.train.ar import ARTrainConfig, train_ar

    root = tmp_path_factory.mktemp("ar-train")
    collect(CollectConfig(out=root / "demos", episodes=4), progress=lambda _: None)
    OFTPlanner.fresh(OFTConfig(depth=2, aux_dim=0), seed=2).save(root / "oft")
    cfg = ARTrainConfig(
        data=[root / "demos"],
        out=root / "run",
        init=root / "oft",
        steps=80,
        draft_steps=80,
        batch_size=16,
        lr=3e-3,
        warmup_steps=5,
        val_fraction=0.25,
        eval_every=40,
        save_every=40,
        log_every=10,
        threads=1,
        bf16=False,
    )
    lines: list[str] = []
    path = train_ar(cfg, command="svvla train ar (test)", log=lines.append)
    return cfg, path, lines


def test_the_ar_trainer_learns_the_chunks_and_a_draft_that_saves_target_passes(trained_ar) -> None:
    import json

    from svvla.server.ar import ARPlanner
    from svvla.train.ar import train_ar

    cfg, path, lines = trained_ar
    meta = json.loads((path / "config.json").read_text())
    record = meta["training"]
    history = record["history"]
    assert history[-1]["train_ce"] < 0.6 * history[0]["train_ce"]  # it learned the demonstrations' tokens
    assert record["target"]["val_token_acc"] > 1 / 256 * 10  # far above chance on held-out demonstrations
    assert record["command"] == "svvla train ar (test)" and record["seed"] == 0 and record["val_demonstrations"] == 1
    draft = record["draft"]  # distilled from the target: its greedy tokens mostly agree, so passes are saved
    assert draft["val_draft_agreement"] > 0.5 and 1.5 < draft["val_tokens_per_pass"] <= cfg.gamma + 1
    planner = ARPlanner.load(path)
    assert planner.decoding == "speculative" and planner.draft is not None and planner.gamma == cfg.gamma
    assert any("train CE" in line for line in lines)
    again: list[str] = []  # rerunning the finished command resumes both phases at their end
    train_ar(cfg, command="svvla train ar (test)", log=again.append)
    assert sum("resuming from step 80 of 80" in line for line in again) == 2
    # a target trained further has other greedy tokens: the draft learned from the old ones is refused
    with pytest.raises(ValueError, match="another configuration"):
        train_ar(cfg.model_copy(update={"steps": 90}), command="svvla train ar (test)", log=again.append)


def test_spec_decoding_runs_the_greedy_chunks_in_fewer_target_passes_through_the_real_edge(
    trained_ar, tmp_path
) -> None:
    from svvla.evaluation.runner import EvalConfig, run_eval
    from svvla.evaluation.tables import load_results

    _, path, _ = trained_ar
    cfg = EvalConfig(
        out=tmp_path,
        suites=["spatial"],
        methods=["ar", "spec-decoding", "spec-decoding-relax255"],
        episodes=1,
        max_steps=12,
        ar_planner=path,
        video=False,
    )
    lines: list[str] = []
    tables = run_eval(cfg, progress=lines.append)
    rows = {r["method"]: r for r in load_results(tmp_path / "results.jsonl")}
    ar, exact, relaxed = rows["ar"], rows["spec-decoding"], rows["spec-decoding-relax255"]
    # exact acceptance executes the very chunks greedy decoding gives: the same episode
    assert (exact["steps"], exact["planner_calls"], exact["success"]) == (
        ar["steps"],
        ar["planner_calls"],
        ar["success"],
    )
    assert ar["planner_calls"] == 3 and ar["target_passes"] == 3 * 28 and ar["draft_passes"] == 0
    assert ar["decoded_tokens"] == 3 * 28
    assert 0 < exact["target_passes"] < ar["target_passes"] and exact["draft_passes"] > 0
    # every drafted token accepted: one target pass per gamma + 1 tokens, ceil(28 / 5) a chunk
    assert relaxed["target_passes"] == relaxed["planner_calls"] * 6
    text = tables.read_text()
    assert "Table 4 (static): decoding" in text
    assert "| ar | " in text and " 1.00 | " in text.split("Table 4")[1]  # greedy: one token per target pass
    assert sum("planner " in line and "(ar, decoding=" in line for line in lines) == 3  # a server per decoding


def test_an_ar_planner_ships_beside_the_other_models_and_is_verified(trained_ar, tmp_path) -> None:
    import json
    import shutil

    from svvla.checkpoints import checkpoint_root
    from svvla.ship import add_ar, verify

    _, path, _ = trained_ar
    root = tmp_path / "checkpoints"
    shutil.copytree(checkpoint_root(), root, ignore=shutil.ignore_patterns("ar-planner"))
    with pytest.raises(ValueError, match="not an exported ar planner"):
        add_ar(root, root / "planner")  # an oft planner is refused
    manifest = add_ar(root, path)
    entry = manifest["models"]["ar-planner"]
    assert entry["training"]["command"] == "svvla train ar (test)" and "history" not in entry["training"]
    assert set(entry["files"]) == {"config.json", "model.safetensors", "draft.safetensors"}
    assert json.loads((root / "manifest.json").read_text())["models"]["ar-planner"] == entry
    assert "ar-planner" in verify(root)["models"]
    (root / "ar-planner" / "draft.safetensors").write_bytes(b"not the draft")
    with pytest.raises(ValueError, match=r"draft\.safetensors does not match"):
        verify(root)
