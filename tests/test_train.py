"""Planner training end to end on a tiny recorded dataset: it learns, exports, records, resumes exactly."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from svvla.client.verifier import TorchVerifier, VerifierConfig, variant_flags
from svvla.protocol import Observation
from svvla.server.oft import OFTConfig, OFTModel, OFTPlanner
from svvla.sim.record import CollectConfig, collect
from svvla.train.data import Frames, content_hash, load_demos, normalize, split_by_demo
from svvla.train.planner import PlannerTrainConfig, deeper, load_grown, train_planner
from svvla.train.verifier import VerifierTrainConfig, Windows, train_verifier

TINY = OFTConfig(image_size=32, grid=2, stem_channels=(8,), width=32, depth=2, heads=2)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demos")
    collect(CollectConfig(out=out, episodes=4, image_size=32), progress=lambda _: None)
    return out


def config(data: Path, out: Path, steps: int, **kw) -> PlannerTrainConfig:
    kw.setdefault("model", TINY)
    return PlannerTrainConfig(
        data=[data],
        out=out,
        steps=steps,
        batch_size=8,
        lr=3e-3,
        warmup_steps=2,
        val_fraction=0.25,
        eval_every=10,
        save_every=5,
        log_every=5,
        threads=1,
        **kw,
    )


def test_tiny_training_learns_and_exports_a_loadable_recorded_checkpoint(data: Path, tmp_path: Path) -> None:
    lines: list[str] = []
    path = train_planner(config(data, tmp_path, 40), command="svvla train planner (test)", log=lines.append)
    meta = json.loads((path / "config.json").read_text())
    history = meta["training"]["history"]
    assert history[-1]["train_l1"] < history[0]["train_l1"] * 0.85  # it learned something
    assert meta["training"]["data_sha256"] == content_hash([data])
    assert meta["training"]["seed"] == 0 and meta["training"]["command"] == "svvla train planner (test)"
    assert meta["training"]["train_demonstrations"] == 3 and meta["training"]["val_demonstrations"] == 1
    assert meta["training"]["final_val_l1"] == history[-1]["val_l1"]
    planner = OFTPlanner.load(path)
    train, _ = split_by_demo(load_demos([data]), 0.25, seed=0)
    actions = np.concatenate([d.actions for d in train])
    spec = planner.spec()
    assert spec.trained and spec.chunk_size == 64
    q01, q99 = np.quantile(actions, 0.01, axis=0), np.quantile(actions, 0.99, axis=0)
    assert np.all(np.array(spec.action_low) <= q01 + 1e-6) and np.all(np.array(spec.action_high) >= q99 - 1e-6)
    moving = q99 - q01 > 0.5  # bounds are the quantiles themselves where a dimension moves enough
    assert moving.sum() >= 3
    np.testing.assert_allclose(np.array(spec.action_low)[moving], q01[moving], atol=1e-5)
    span = np.array(spec.action_high) - np.array(spec.action_low)
    np.testing.assert_allclose(span[~moving], 0.5, atol=1e-5)  # and widened to 0.5 where it barely moves
    assert any("val L1" in line for line in lines)
    life = meta["training"]["chunk_life"]  # measured on the held-out demonstration, one pass per state
    assert 1.0 <= life["chunk_life_mean"] <= spec.chunk_size and 0.0 <= life["chunk_life_censored"] <= 1.0
    assert life["tau"] == 0.2 and any("chunk life on 1 held-out" in line for line in lines)


class Interrupt(Exception):
    pass


def test_demos_keep_frames_compressed_and_give_back_the_recorded_pixels(data: Path) -> None:
    import h5py

    demos = load_demos([data])
    with h5py.File(data / "demo.hdf5", "r") as f:
        names = sorted(f["data"], key=lambda n: int(n.split("_")[1]))
        for demo, name in zip(demos, names, strict=True):
            for cam, key in (("agentview", "agentview_rgb"), ("wrist", "eye_in_hand_rgb")):
                frames, recorded = demo.images[cam], f["data"][name]["obs"][key][:]
                assert isinstance(frames, Frames) and frames.shape == recorded.shape
                assert all(np.array_equal(frames[t], recorded[t]) for t in range(len(recorded)))
                assert sum(map(len, frames.blobs)) < recorded.nbytes / 2  # held compressed, not decoded


def test_frames_stored_without_per_frame_gzip_are_read_in_full(tmp_path: Path) -> None:
    import h5py

    pixels = np.random.default_rng(0).integers(0, 256, (3, 8, 8, 3), dtype=np.uint8)
    with h5py.File(tmp_path / "f.hdf5", "w") as f:
        f.create_dataset("plain", data=pixels)
        f.create_dataset("shuffled", data=pixels, chunks=(1, 8, 8, 3), compression="gzip", shuffle=True)
        f.create_dataset("gz", data=pixels, chunks=(1, 8, 8, 3), compression="gzip")
        plain, shuffled, gz = Frames.read(f["plain"]), Frames.read(f["shuffled"]), Frames.read(f["gz"])
    assert isinstance(plain, np.ndarray) and isinstance(shuffled, np.ndarray) and isinstance(gz, Frames)
    for frames in (plain, shuffled, gz):
        assert all(np.array_equal(frames[t], pixels[t]) for t in range(3))


def test_resume_continues_exactly_where_it_stopped(data: Path, tmp_path: Path) -> None:
    whole = train_planner(config(data, tmp_path / "whole", 20), log=lambda _: None)

    def crash_at_step_12(line: str) -> None:
        if line.startswith("step 12/"):
            raise Interrupt  # like a kill: the last checkpoint is the one of step 10

    cfg = config(data, tmp_path / "split", 20).model_copy(update={"log_every": 4})
    with pytest.raises(Interrupt):
        train_planner(cfg, command="first", log=crash_at_step_12)
    # the interrupted run left a whole, loadable export of its last checkpoint
    partial = json.loads((tmp_path / "split" / "planner" / "config.json").read_text())["training"]
    assert partial["completed_steps"] == 10 and partial["steps"] == 20
    assert OFTPlanner.load(tmp_path / "split" / "planner").spec().trained
    assert not any(p.name.endswith((".partial", ".old")) for p in (tmp_path / "split").iterdir())
    lines: list[str] = []
    split = train_planner(cfg, command="second", log=lines.append)
    assert "resuming from step 10 of 20" in lines
    invocations = json.loads((split / "config.json").read_text())["training"]["invocations"]
    assert [(i["command"], i["from_step"]) for i in invocations] == [("first", 0), ("second", 10)]
    a, b = OFTPlanner.load(whole), OFTPlanner.load(split)
    for (name, x), (_, y) in zip(a.model.state_dict().items(), b.model.state_dict().items(), strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=0, msg=name)


def test_a_run_folder_refuses_another_configuration(data: Path, tmp_path: Path) -> None:
    train_planner(config(data, tmp_path, 5), log=lambda _: None)
    with pytest.raises(ValueError, match="another configuration"):
        train_planner(config(data, tmp_path, 10, seed=1), log=lambda _: None)


@pytest.fixture(scope="module")
def frozen_planner(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("planner") / "planner"
    OFTPlanner.fresh(TINY, seed=4).save(path)
    return path


TINY_VERIFIER = VerifierConfig(image_size=32, patch=8, dim=32, depth=1, heads=2, context_dim=32, fusion_dim=32)


def verifier_config(data: Path, planner: Path, out: Path, steps: int, **kw) -> VerifierTrainConfig:
    return VerifierTrainConfig(
        data=[data],
        planner=planner,
        out=out,
        steps=steps,
        batch_size=16,
        lr=3e-3,
        warmup_steps=2,
        val_fraction=0.25,
        eval_every=10,
        save_every=10,
        log_every=5,
        threads=1,
        window_stride=8,
        **kw,
    )


def test_verifier_training_caches_f0_learns_and_records(data: Path, frozen_planner: Path, tmp_path: Path) -> None:
    planner = OFTPlanner.load(frozen_planner)
    demos = load_demos([data])
    windows = Windows(demos, planner, "agentview", stride=8)
    w = 3
    d, t0 = windows.starts[w]
    obs = Observation(
        images={c: demos[d].images[c][t0] for c in ("agentview", "wrist")},
        proprio=demos[d].proprio[t0],
        instruction=demos[d].instruction,
    )
    np.testing.assert_allclose(windows.contexts[w], planner.plan([obs]).contexts[0], rtol=1e-5, atol=1e-6)
    assert all(
        1 <= t < 64 and windows.starts[wi][1] + t < len(demos[windows.starts[wi][0]].actions) for wi, t in windows.rows
    )

    path = train_verifier(
        verifier_config(data, frozen_planner, tmp_path, 40, verifier=TINY_VERIFIER),
        command="svvla train verifier (test)",
        log=lambda _: None,
    )
    meta = json.loads((path / "verifier.json").read_text())["training"]
    assert meta["history"][-1]["train_l1"] < meta["history"][0]["train_l1"]
    assert meta["planner"] == str(frozen_planner) and len(meta["planner_sha256"]) == 64
    final = meta["final_eval"]
    assert {"val_l1", "val_plan_l1", "t1-7"} <= set(final) and final["t1-7"]["n"] > 0
    verifier = TorchVerifier.load(path)
    ref = verifier.reference_action(demos[0].images["agentview"][5], windows.contexts[0])
    assert ref.shape == (7,) and np.all(np.isfinite(ref))


def test_planner_reference_targets_a_fresh_plans_first_action(data: Path, frozen_planner: Path, tmp_path: Path) -> None:
    planner = OFTPlanner.load(frozen_planner)
    demos = load_demos([data])
    expert = Windows(demos, planner, "agentview", stride=8)
    fresh = Windows(demos, planner, "agentview", stride=8, reference="planner")
    rows = fresh.rows[[0, len(fresh.rows) // 2, -1]]
    _, _, target, planned, _ = fresh.make(rows)
    for (w, t), got in zip(rows, target.numpy(), strict=True):
        d, t0 = fresh.starts[w]
        obs = Observation(
            images={c: demos[d].images[c][t0 + t] for c in ("agentview", "wrist")},
            proprio=demos[d].proprio[t0 + t],
            instruction=demos[d].instruction,
        )
        want = normalize(planner.plan([obs]).actions[0, :1], fresh.low, fresh.high)[0]
        np.testing.assert_allclose(got, want, atol=1e-4)
    # the window's own cache (F0 and the stale plan) is the same whichever target is learnt
    np.testing.assert_array_equal(planned, expert.make(rows)[3])
    assert not np.allclose(target.numpy(), expert.make(rows)[2].numpy(), atol=1e-3)
    path = train_verifier(
        verifier_config(data, frozen_planner, tmp_path, 5, verifier=TINY_VERIFIER, reference="planner"),
        log=lambda _: None,
    )
    assert json.loads((path / "verifier.json").read_text())["training"]["settings"]["reference"] == "planner"


@pytest.mark.parametrize(
    "ablation", [{"use_context": False}, {"use_image": False}, {"camera": "wrist"}, {"use_plan": True}]
)
def test_verifier_ablations_train(data: Path, frozen_planner: Path, tmp_path: Path, ablation: dict) -> None:
    vcfg = TINY_VERIFIER.model_copy(update=ablation)
    path = train_verifier(verifier_config(data, frozen_planner, tmp_path, 5, verifier=vcfg), log=lambda _: None)
    loaded = TorchVerifier.load(path)
    assert variant_flags(loaded.cfg) == variant_flags(vcfg)
    assert loaded.camera == vcfg.camera


def test_plan_aware_verifier_learns_a_correction_that_beats_trusting_the_plan(
    data: Path, frozen_planner: Path, tmp_path: Path
) -> None:
    """Starting from a'_t = a_t (the plan's own error), training on (I, F0, a_t) -> the demonstrated
    action must bring the held-out error below the plan's."""
    vcfg = TINY_VERIFIER.model_copy(update={"use_plan": True})
    cfg = verifier_config(data, frozen_planner, tmp_path, 60, verifier=vcfg)
    path = train_verifier(cfg.model_copy(update={"eval_every": 60, "val_fraction": 0.25}), log=lambda _: None)
    final = json.loads((path / "verifier.json").read_text())["training"]["final_eval"]
    assert final["val_l1"] < final["val_plan_l1"]


def test_verifier_trains_on_a_frozen_timm_format_encoder(data: Path, frozen_planner: Path, tmp_path: Path) -> None:
    from safetensors.torch import save_file
    from svvla.client.verifier import _TIMM_FIXED, TinyViT, VerifierModel

    # a timm-named file for the tiny test encoder: our own fresh encoder's weights under timm's names
    source = TinyViT(TINY_VERIFIER).state_dict()
    ours_to_timm = {v: k for k, v in _TIMM_FIXED.items()}
    block = {"self_attn.in_proj_weight": "attn.qkv.weight", "self_attn.in_proj_bias": "attn.qkv.bias",
             "self_attn.out_proj.weight": "attn.proj.weight", "self_attn.out_proj.bias": "attn.proj.bias",
             "linear1.weight": "mlp.fc1.weight", "linear1.bias": "mlp.fc1.bias", "linear2.weight": "mlp.fc2.weight",
             "linear2.bias": "mlp.fc2.bias", "norm1.weight": "norm1.weight", "norm1.bias": "norm1.bias",
             "norm2.weight": "norm2.weight", "norm2.bias": "norm2.bias"}  # fmt: skip
    timm = {}
    for key, value in source.items():
        if key in ours_to_timm:
            timm[ours_to_timm[key]] = value
        else:
            _, i, rest = key.split(".", 2)
            timm[f"blocks.{i}.{block[rest]}"] = value
    save_file({k: v.contiguous() for k, v in timm.items()}, tmp_path / "encoder.safetensors")

    cfg = verifier_config(data, frozen_planner, tmp_path / "run", 10, verifier=TINY_VERIFIER,
                          encoder_weights=tmp_path / "encoder.safetensors", freeze_encoder=True)  # fmt: skip
    path = train_verifier(cfg, log=lambda _: None)
    trained = TorchVerifier.load(path).model
    for key, value in source.items():  # the frozen encoder is exactly the loaded one
        torch.testing.assert_close(trained.encoder.state_dict()[key], value)
    torch.manual_seed(cfg.seed)  # the trainer's initialisation: the head did move away from it
    assert not torch.equal(trained.head[0].weight, VerifierModel(TINY_VERIFIER).head[0].weight)
    with pytest.raises(ValueError, match="needs --encoder-weights"):
        train_verifier(verifier_config(data, frozen_planner, tmp_path / "r2", 2, verifier=TINY_VERIFIER,
                                       freeze_encoder=True), log=lambda _: None)  # fmt: skip


def test_checkpoints_pack_and_verify_against_their_manifest(data: Path, tmp_path: Path) -> None:
    from svvla.ship import MANIFEST, pack, record_results, verify

    planner = train_planner(config(data, tmp_path / "p", 4, model=TINY.model_copy(update={"film": True})), log=str)
    verifier = train_verifier(
        verifier_config(data, planner, tmp_path / "v", 3, verifier=TINY_VERIFIER), log=lambda _: None
    )
    report = tmp_path / "k8.json"
    report.write_text(json.dumps({"config": {"policy": "open-loop"}, "episodes": [], "summary": {"success_rate": 0.5}}))
    evaluation = tmp_path / "eval"
    evaluation.mkdir()
    timing = {"planner_ms": 1.0, "transport_ms": 1.0, "verifier_ms": 0.0}
    rows = [{"suite": "goal", "method": "base-k8", "seed": s, "success": s < 3, "steps": 30, "planner_calls": 4,
             "verifier_calls": 0, **timing} for s in range(4)]  # fmt: skip
    (evaluation / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (evaluation / "commands.txt").write_text("svvla eval --suites goal --methods base-k8 --episodes 4\n")
    root = tmp_path / "checkpoints"
    manifest = pack(root, planner, verifier, {"base_k8": report}, {"main": evaluation})
    assert manifest["results"]["base_k8"]["summary"]["success_rate"] == 0.5
    main = manifest["results"]["main"]
    assert main["results"]["static"]["base-k8"]["goal"]["success"] == 0.75
    assert main["results"]["static"]["base-k8"]["goal"]["episodes"] == 4
    assert main["commands"] == ["svvla eval --suites goal --methods base-k8 --episodes 4"]
    record = manifest["models"]["planner"]["training"]
    assert record["seed"] == 0 and record["data_sha256"] == content_hash([data]) and "history" not in record
    assert manifest["models"]["planner"]["data_bytes"] == (data / "demo.hdf5").stat().st_size
    collected = json.loads((data / "collection.json").read_text())
    assert manifest["models"]["planner"]["data_collection"] == {str(data): collected}
    assert collected["episodes"] >= 1 and "suite" in collected
    assert manifest["models"]["verifier"]["training"]["planner_sha256"]
    assert verify(root)["total_bytes"] == manifest["total_bytes"]

    # evaluations run later join the results (a name given again is replaced); models stay as packed
    later = tmp_path / "later"
    later.mkdir()
    (later / "results.jsonl").write_text("".join(json.dumps({**r, "success": True}) + "\n" for r in rows[:2]))
    updated = record_results(root, {"main": later, "dynamic": evaluation})
    assert updated["models"] == manifest["models"] and sorted(updated["results"]) == ["base_k8", "dynamic", "main"]
    assert updated["results"]["main"]["results"]["static"]["base-k8"]["goal"]["episodes"] == 2
    assert verify(root)["results"] == updated["results"]
    with pytest.raises(ValueError, match="holds no evaluation results"):
        record_results(root, {"empty": tmp_path})
    for needs_manifest in (lambda: verify(tmp_path), lambda: record_results(tmp_path, {"main": evaluation})):
        with pytest.raises(ValueError, match=r"no manifest\.json under"):  # a folder never packed
            needs_manifest()

    # an ablation verifier ships beside them, under the name svvla eval looks for; a mislabelled one
    # is refused, and packing without it again leaves none behind unlisted
    tiny_nc = TINY_VERIFIER.model_copy(update={"use_context": False})
    no_context = train_verifier(
        verifier_config(data, planner, tmp_path / "nc", 2, verifier=tiny_nc), log=lambda _: None
    )
    with pytest.raises(ValueError, match="not a no-image verifier"):
        pack(root, planner, verifier, {}, ablations={"no-image": no_context})
    pack(root, planner, verifier, {}, ablations={"no-context": no_context})
    assert sorted(verify(root)["models"]) == ["planner", "verifier", "verifier-no-context"]
    assert (root / "verifier-no-context" / "verifier.json").is_file()
    pack(root, planner, verifier, {"base_k8": report}, {"main": evaluation})
    assert not (root / "verifier-no-context").exists() and sorted(verify(root)["models"]) == ["planner", "verifier"]

    # a replan gate joins the packed models with its record; verify checks its files; a new pack drops it
    from svvla.client.gate import GateConfig, GateModel, TorchGate
    from svvla.ship import add_gate

    gate_dir = tmp_path / "gate"
    TorchGate(
        GateModel(GateConfig(image_size=16, patch=4, dim=16, depth=1, heads=2, hidden=8)), {"0.2": {"0.1": 0.4}}
    ).save(gate_dir, extra={"training": {"command": "svvla train gate ...", "seed": 0, "data": []}})
    added = add_gate(root, gate_dir)
    assert sorted(verify(root)["models"]) == ["planner", "verifier", "verifier-gate"]
    assert added["models"]["verifier-gate"]["training"]["command"] == "svvla train gate ..."
    assert added["models"]["planner"] == manifest["models"]["planner"]
    assert TorchGate.load(root / "verifier-gate").threshold(0.2, 0.1) == 0.4
    gate_weights = root / "verifier-gate" / "gate.safetensors"
    gate_blob = bytearray(gate_weights.read_bytes())
    gate_blob[-1] ^= 0xFF
    gate_weights.write_bytes(bytes(gate_blob))
    with pytest.raises(ValueError, match=r"gate\.safetensors"):
        verify(root)
    with pytest.raises(ValueError, match="not an exported replan gate"):
        add_gate(root, tmp_path)
    # shipped with an operating point: stored in the shipped copy (and hashed), the trained folder untouched
    from svvla.client.gate import OperatingPoint

    source_meta = (gate_dir / "gate.json").read_text()
    with pytest.raises(ValueError, match=r"no calibration for tau 0\.2 at miss rate 0\.3"):
        add_gate(root, gate_dir, {"tau": 0.2, "gate_miss": 0.3})
    with pytest.raises(ValueError, match="heads for tau"):
        add_gate(root, gate_dir, {"tau": 0.5})
    with pytest.raises(ValueError, match="replan_budget"):
        add_gate(root, gate_dir, {"tau": 0.2, "replan_budget": -1})
    with pytest.raises(ValueError, match=r"gate\.safetensors"):
        verify(root)  # the refusals replaced nothing: the shipped copy is still the one with the flipped byte
    add_gate(root, gate_dir, {"tau": "0.2", "gate_miss": "0.1", "replan_budget": "8", "budget_refill": "32"})
    shipped = TorchGate.load(root / "verifier-gate")
    assert shipped.operating_point == OperatingPoint(tau=0.2, gate_miss=0.1, replan_budget=8, budget_refill=32)
    assert TorchGate.load(gate_dir).operating_point == OperatingPoint()
    assert (gate_dir / "gate.json").read_text() == source_meta and sorted(verify(root)["models"])[-1] == "verifier-gate"
    # stamped again in place, the shipped copy as its own source, where its rollouts are not on this machine: the
    # manifest keeps how they were recorded
    listed = json.loads((root / "manifest.json").read_text())
    listed["models"]["verifier-gate"]["data_collection"] = {"runs/roll/train-goal": {"suite": "goal"}}
    (root / "manifest.json").write_text(json.dumps(listed))
    again = add_gate(root, root / "verifier-gate", {"tau": 0.2, "confirm_tau": 0.1})
    assert again["models"]["verifier-gate"]["data_collection"] == {"runs/roll/train-goal": {"suite": "goal"}}
    assert TorchGate.load(root / "verifier-gate").operating_point.confirm_tau == 0.1
    assert sorted(verify(root)["models"])[-1] == "verifier-gate"  # hashed after the stamp
    pack(root, planner, verifier, {"base_k8": report}, {"main": evaluation})
    assert not (root / "verifier-gate").exists() and sorted(verify(root)["models"]) == ["planner", "verifier"]

    # a new pack carries named records of the old one over verbatim (a model shipped again unchanged)
    kept = pack(root, planner, verifier, {}, {"again": evaluation}, keep_results=["main"])
    assert kept["results"]["main"] == manifest["results"]["main"] and sorted(kept["results"]) == ["again", "main"]
    with pytest.raises(ValueError, match="no record"):
        pack(root, planner, verifier, {}, keep_results=["base_k8"])
    with pytest.raises(ValueError, match="both kept and recorded"):
        pack(root, planner, verifier, {}, {"main": evaluation}, keep_results=["main"])

    # a checker trained for another planner's F0 is refused by verify
    other = tmp_path / "other-verifier"
    shutil.copytree(verifier, other)
    meta = json.loads((other / "verifier.json").read_text())
    meta["training"]["planner_identity"]["weights"] = "0" * 64
    (other / "verifier.json").write_text(json.dumps(meta))
    pack(root, planner, other, {})
    with pytest.raises(ValueError, match="trained for planner"):
        verify(root)
    pack(root, planner, verifier, {"base_k8": report}, {"main": evaluation})

    weights = root / "planner" / "model.safetensors"
    blob = bytearray(weights.read_bytes())
    blob[-1] ^= 0xFF
    weights.write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="does not match its sha256"):
        verify(root)
    assert (root / MANIFEST).is_file()


def test_the_shipped_checkpoints_load_and_match_their_manifest() -> None:
    from svvla.checkpoints import checkpoint_root
    from svvla.ship import MANIFEST, SIZE_LIMIT, verify

    root = checkpoint_root()
    if not (root / MANIFEST).is_file():
        pytest.skip(f"no checkpoints shipped in {root} yet")
    manifest = verify(root)
    assert manifest["total_bytes"] <= SIZE_LIMIT
    for model in manifest["models"].values():
        assert model["training"]["command"] and len(model["training"]["data_sha256"]) == 64
    # and what they were measured to do: success rates with the command that measured them
    assert manifest["results"], "the manifest carries no evaluation of the shipped models"
    for result in manifest["results"].values():
        assert result.get("commands") or result.get("config")
    # the records name paths relative to the repository or the run folder, never one machine's absolute ones
    records = [(root / MANIFEST).read_text()] + [p.read_text() for p in sorted(root.glob("*/*.json"))]
    for text in records:
        assert not re.search(r'(?:"|\s|=)/(?:work|home|root|tmp|Users)/', text), (
            "an absolute path in the shipped records"
        )


# goal seed 7 draws blue_on_red; recorded with that task fixed (`--task`), it places the cubes elsewhere
@pytest.mark.parametrize(("suite", "task"), [("spatial", None), ("goal", None), ("goal", "blue_on_red")])
def test_auxiliary_offsets_replayed_from_states_match_the_live_episode(suite: str, task: str | None) -> None:
    """The auxiliary targets come from replaying recorded states; they must be what the simulator
    showed while the expert ran, including after the object was picked up and moved, whether the
    collection drew each seed's task or fixed it."""
    from svvla.sim.env import TabletopEnv
    from svvla.sim.expert import ExpertConfig, ScriptedExpert
    from svvla.train.privileged import OFFSET_SCALE, goal_offsets

    env = TabletopEnv(suite, task=task, render_images=False)
    env.reset(seed=7)
    ep = env.episode
    assert ep is not None
    expert = ScriptedExpert(env, ExpertConfig(noise=0.05), np.random.default_rng(1))
    states, live = [], []
    for _ in range(120):
        states.append(np.concatenate([env.data.qpos, env.data.qvel]))
        live.append(
            np.concatenate([env.body_pos(ep.object_name), env.body_pos(ep.target_name)]) - np.tile(env.eef_pos, 2)
        )
        *_, terminated, truncated, _ = env.step(expert.perturb(expert.act()))
        if terminated or truncated:
            break
    assert terminated, "the expert should finish the episode"
    offsets = goal_offsets(suite, ep.task, 7, np.stack(states))
    # within a millimetre: after mj_step the live positions are those of the last substep's start,
    # the replay computes them from the stored (integrated) state
    np.testing.assert_allclose(offsets * OFFSET_SCALE, np.stack(live), atol=1e-3)
    assert np.ptp(offsets[:, :3], axis=0).max() > 1.0  # the object moved relative to the gripper (> 10 cm)
    if task is None:  # a drawn task is part of what the seed replays: naming another one is refused
        with pytest.raises(ValueError, match="replays neither"):
            other = next(t for t in env.suite.tasks if t != ep.task)
            goal_offsets(suite, other, 7, np.stack(states))


def test_auxiliary_offsets_follow_a_plate_that_a_dynamic_scene_moved() -> None:
    """A moved plate is not in the MuJoCo state (it is a fixed body): the replay must move it at the
    recorded step, or the target offsets after it would point at where the plate was."""
    from svvla.sim.env import TabletopEnv
    from svvla.sim.expert import ExpertConfig, ScriptedExpert
    from svvla.train.privileged import OFFSET_SCALE, goal_offsets

    env = TabletopEnv("spatial", render_images=False, dynamic=True)
    seed = next(s for s in range(100) if env.reset(seed=s) and env.perturber and env.perturber.p.kind == "target")
    env.reset(seed=seed)
    ep = env.episode
    assert ep is not None and env.suite.shape(ep.target_name) == "plate"
    expert = ScriptedExpert(env, ExpertConfig(noise=0.0), np.random.default_rng(1))
    states, live, event = [], [], None
    for _ in range(200):
        states.append(np.concatenate([env.data.qpos, env.data.qvel]))
        live.append(env.body_pos(ep.target_name) - env.eef_pos)
        *_, terminated, truncated, info = env.step(expert.act())
        event = info.get("perturbation", event)
        if terminated or truncated:
            break
    assert event is not None and "to" in event, "the plate should have moved"
    replayed = goal_offsets("spatial", ep.task, seed, np.stack(states), perturbation=event)
    np.testing.assert_allclose(replayed[:, 3:] * OFFSET_SCALE, np.stack(live), atol=1e-3)
    stale = goal_offsets("spatial", ep.task, seed, np.stack(states))  # without the event: the old place
    moved = np.abs(stale[event["step"] :, 3:5] - replayed[event["step"] :, 3:5]).max() * OFFSET_SCALE
    assert moved > 0.025  # target moves are 3-5 cm
    np.testing.assert_array_equal(stale[: event["step"]], replayed[: event["step"]])


def test_chunk_head_weighs_more_and_the_auxiliary_loss_is_optional(data: Path, tmp_path: Path) -> None:
    from svvla.train.planner import Batches, chunk_weights

    demos = load_demos([data])
    demos[1].driver = "policy"  # a DAgger episode: only the head of its chunks is supervised
    planner = OFTPlanner.fresh(TINY)
    *_, mask, live = Batches(demos, TINY, planner.norm, head_steps=8).make(np.array([[0, 2], [1, 2]]))
    # steps past a demonstration's end (its last action repeated) are not part of its path
    assert [int(row.sum()) for row in live] == [min(64, len(demos[0].actions) - 2), min(64, len(demos[1].actions) - 2)]
    assert mask[0].sum() == 64 and mask[1, :8].sum() == 8 and mask[1, 8:].sum() == 0
    w = chunk_weights(64, 8, 3.0)
    assert w.mean().item() == pytest.approx(1.0) and w[0] / w[8] == pytest.approx(3.0)
    path = train_planner(config(data, tmp_path, 10, aux_weight=0.0), log=lambda _: None)
    history = json.loads((path / "config.json").read_text())["training"]["history"]
    assert "val_aux_l1" not in history[-1] and "val_l1_head" in history[-1]
    lines: list[str] = []
    with_aux = train_planner(config(data, tmp_path / "aux", 10, init=path), command="fine-tune", log=lines.append)
    record = json.loads((with_aux / "config.json").read_text())["training"]
    assert "val_aux_l1" in record["history"][-1]
    assert any("initialised from" in line for line in lines)
    # the lineage: how the starting weights were trained travels with the new ones
    assert record["init"] == str(path) and record["init_training"]["completed_steps"] == 10
    assert "history" not in record["init_training"]


def test_the_consistency_term_compares_a_chunk_with_the_next_states_chunk_shifted_by_one(data: Path) -> None:
    import torch
    from svvla.train.planner import Batches, chunk_weights, planner_loss

    demos = load_demos([data])
    torch.manual_seed(0)
    planner = OFTPlanner.fresh(TINY)
    batches = Batches(demos, TINY, planner.norm, shift=0)
    n = len(demos[0].actions)
    now, following = batches.with_next(np.array([[0, 3], [0, n - 1]]))  # a state, and the last (no next state)
    frames = demos[0].images["agentview"]
    assert torch.equal(following[0]["agentview"][0], _frame(frames[4]))
    assert torch.equal(following[0]["agentview"][1], _frame(frames[n - 1]))
    model = planner.model.eval()
    w = chunk_weights(TINY.chunk_size, 8, 3.0)
    with torch.no_grad():
        plain, _ = planner_loss(model, now, w, 0.0)
        both, terms = planner_loss(model, now, w, 0.0, following=following, consistency_weight=2.0)
        a = model(*now[:3], with_aux=False)[0].float()
        b = model(*following[:3], with_aux=False)[0].float()
    # only the first row counts, over the actions 1 .. of its chunk that lie before the demonstration's end
    expected = (a[0, 1:] - b[0, :-1]).abs().mean(-1)[: min(n - 3, TINY.chunk_size) - 1].mean()
    assert terms["consistency_l1"].item() == pytest.approx(expected.item(), rel=1e-5) and expected > 0
    assert both.item() == pytest.approx(plain.item() + 2.0 * expected.item(), rel=1e-5)


def _frame(image: np.ndarray):
    import torch

    return torch.from_numpy(np.asarray(image)).permute(2, 0, 1).float().div_(255.0)


def test_path_error_is_the_drift_the_position_deltas_add_up_to_and_ignores_the_rest() -> None:
    from svvla.train.planner import path_error

    targets = torch.zeros(1, 4, 7)
    pred = torch.zeros(1, 4, 7)
    pred[0, 0, 0] = 0.6  # one early error in x stays in the path for the rest of the chunk
    pred[0, 2, 0] = -0.6  # and an opposite one later cancels it
    pred[0, :, 3:] = 1.0  # rotation deltas and the gripper command are not part of the position path
    mask = torch.ones(1, 4)
    assert path_error(pred, targets, mask)[0].tolist() == pytest.approx([0.2, 0.2, 0.0, 0.0])
    assert (pred - targets)[..., :3].abs().mean(-1)[0].tolist() == pytest.approx([0.2, 0.0, 0.2, 0.0])
    mask[0, 2:] = 0.0  # steps outside the mask (a DAgger chunk's tail, past a demonstration's end) add nothing
    assert path_error(pred, targets, mask)[0].tolist() == pytest.approx([0.2, 0.2, 0.2, 0.2])


def test_train_planner_command_line_passes_every_recipe_flag(data: Path, tmp_path: Path) -> None:
    from svvla.cli import main

    start = tmp_path / "start"
    OFTPlanner.fresh(TINY).save(start)
    (tmp_path / "tiny.json").write_text(TINY.model_dump_json())
    argv = ["train", "planner", "--data", str(data), "--out", str(tmp_path / "run"), "--steps", "2"]
    argv += ["--model-config", str(tmp_path / "tiny.json"), "--init", str(start), "--threads", "1"]
    argv += ["--head-steps", "4", "--head-weight", "2", "--aux-weight", "0.25", "--augment-shift", "2"]
    argv += ["--path-weight", "0.1"]
    assert main(argv) == 0
    record = json.loads((tmp_path / "run" / "planner" / "config.json").read_text())["training"]
    assert record["init"] == str(start) and record["command"].startswith("svvla train planner")
    s = record["settings"]
    assert (s["head_steps"], s["head_weight"], s["aux_weight"], s["augment_shift"]) == (4, 2.0, 0.25, 2)
    assert s["path_weight"] == 0.1
    assert s["steps"] == 2 and s["threads"] == 1
    assert record["invocations"][0]["command"] == record["command"]
    # --own-data reaches the trainer: an expert collection is not the planner's own closed loop
    assert main([*argv[:5], str(tmp_path / "own"), *argv[6:], "--own-data", str(data)]) == 2


@pytest.mark.parametrize("flag", ["--fp32", "--bf16", None])
def test_training_precision_is_the_cpus_native_one_unless_forced(flag: str | None) -> None:
    from svvla.cli import build_parser
    from svvla.train.loop import native_bf16, precision

    argv = ["train", "gate", "--data", "d", "--calibration", "c", "--out", "o"] + ([flag] if flag else [])
    args = build_parser().parse_args(argv)
    assert precision(args) == {"--fp32": False, "--bf16": True, None: native_bf16()}[flag]
    with pytest.raises(SystemExit):  # not both
        build_parser().parse_args([*argv[:8], "--fp32", "--bf16"])


def test_a_grown_planner_starts_as_its_source_and_then_learns(data: Path, tmp_path: Path) -> None:
    from svvla.cli import main

    start = train_planner(config(data, tmp_path / "src", 5), log=lambda _: None)
    assert OFTPlanner.config_of(start) == TINY
    demo = load_demos([data])[0]
    obs = [
        Observation(
            images={c: demo.images[c][t] for c in TINY.cameras}, proprio=demo.proprio[t], instruction=demo.instruction
        )
        for t in (0, 5)
    ]
    # as initialised, the grown model plans exactly what its source plans (and gives the same F0)
    src = OFTPlanner.load(start)
    model = OFTModel(deeper(TINY, 2))
    load_grown(model, src.model)
    before, at_init = src.plan(obs), OFTPlanner(model, src.norm).plan(obs)
    np.testing.assert_allclose(at_init.actions, before.actions, atol=1e-5)
    np.testing.assert_allclose(at_init.contexts, before.contexts, atol=1e-5)
    argv = ["train", "planner", "--data", str(data), "--init", str(start), "--grow-depth", "2", "--threads", "1"]
    # a few steps later the new layers are no longer the identity
    assert main([*argv, "--out", str(tmp_path / "g3"), "--steps", "3", "--batch-size", "8", "--lr", "3e-3"]) == 0
    trained = OFTPlanner.load(tmp_path / "g3" / "planner")
    assert trained.cfg == deeper(TINY, 2)
    assert trained.model.layers[TINY.depth].linear2.weight.detach().abs().sum().item() > 0  # a new layer
    assert not np.allclose(trained.plan(obs).actions, before.actions, atol=1e-5)
    record = json.loads((tmp_path / "g3" / "planner" / "config.json").read_text())["training"]
    assert record["settings"]["grow_depth"] == 2 and record["init"] == str(start)
    # growing needs a planner to grow
    assert main(["train", "planner", "--data", str(data), "--out", str(tmp_path / "x"), "--grow-depth", "1"]) == 2


def test_libero_demonstration_files_load_upright_with_their_instruction(tmp_path: Path) -> None:
    """A folder in LIBERO's own layout (one file per task, the instruction in `problem_info`, frames
    upside down, robosuite's states) loads as demonstrations `--sim libero` observations match."""
    import h5py

    rng = np.random.default_rng(0)
    frames = {}
    for i, task in enumerate(("pick_up_the_bowl", "open_the_drawer")):
        with h5py.File(tmp_path / f"{task}_demo.hdf5", "w") as f:
            data = f.create_group("data")
            words = f'"{task.replace("_", " ")}"'
            data.attrs["problem_info"] = json.dumps({"problem_name": "libero", "language_instruction": words})
            for d in range(2):
                g = data.create_group(f"demo_{d}")
                n = 5 + d
                g.create_dataset("actions", data=rng.uniform(-1, 1, (n, 7)))
                g.create_dataset("states", data=rng.normal(size=(n, 79)))
                obs = g.create_group("obs")
                for key in ("agentview_rgb", "eye_in_hand_rgb"):
                    frames[(i, d, key)] = rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8)
                    obs.create_dataset(key, data=frames[(i, d, key)])
                obs.create_dataset("ee_pos", data=rng.normal(size=(n, 3)))
                obs.create_dataset("ee_ori", data=rng.normal(size=(n, 3)))
                obs.create_dataset("gripper_states", data=rng.normal(size=(n, 2)))
    demos = load_demos([tmp_path])
    assert [(d.task, d.seed, len(d.actions)) for d in demos] == [
        ("open_the_drawer_demo", 0, 5),
        ("open_the_drawer_demo", 1, 6),
        ("pick_up_the_bowl_demo", 0, 5),
        ("pick_up_the_bowl_demo", 1, 6),
    ]
    assert demos[0].instruction == "open the drawer" and demos[3].instruction == "pick up the bowl"
    np.testing.assert_array_equal(demos[1].images["agentview"][4], frames[(1, 1, "agentview_rgb")][4][::-1, ::-1])
    np.testing.assert_array_equal(demos[2].images["wrist"][0], frames[(0, 0, "eye_in_hand_rgb")][0][::-1, ::-1])
    assert demos[0].proprio.shape == (5, 8) and demos[0].states is None  # robosuite's states are not the tabletop's
    assert content_hash([tmp_path]) != content_hash([tmp_path / "open_the_drawer_demo.hdf5"])
