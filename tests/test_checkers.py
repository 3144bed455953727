"""One loader for the edge's checker: `svvla-edge` and `svvla eval` pick verifiers and gates the same way."""

from __future__ import annotations

from pathlib import Path

import pytest
from svvla.checkpoints import ENV_VAR
from svvla.client.checkers import load_checker
from svvla.client.gate import GateConfig, GateModel, TorchGate
from svvla.client.verifier import TorchVerifier, VerifierConfig

SMALL = {"image_size": 16, "patch": 8, "dim": 16, "depth": 1, "heads": 2, "fusion_dim": 8, "context_dim": 3}


@pytest.fixture
def shipped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    root = tmp_path / "checkpoints"
    root.mkdir()
    monkeypatch.setenv(ENV_VAR, str(root))
    return root


def test_without_anything_shipped_an_untrained_verifier_is_said_out_loud(shipped: Path) -> None:
    checker, what = load_checker(None, 3)
    assert isinstance(checker, TorchVerifier) and not checker.trained and "UNTRAINED" in what
    with pytest.raises(ValueError, match="replan gate is needed"):
        load_checker(None, 3, "gate")


def test_the_shipped_gate_comes_first_then_the_verifier_and_folders_say_what_they_hold(shipped: Path) -> None:
    TorchVerifier.fresh(VerifierConfig(**SMALL)).save(shipped / "verifier")
    TorchVerifier.fresh(VerifierConfig(**SMALL, use_image=False)).save(shipped / "verifier-no-image")
    checker, what = load_checker(None, 3)
    assert isinstance(checker, TorchVerifier) and what.startswith("full verifier")
    TorchGate(GateModel(GateConfig(image_size=16, patch=4, dim=16, depth=1, heads=2, hidden=8, context_dim=3))).save(
        shipped / "verifier-gate"
    )
    checker, what = load_checker(None, 3)
    assert isinstance(checker, TorchGate) and what.startswith("replan gate")
    assert isinstance(load_checker(None, 3, "full")[0], TorchVerifier)  # a method asks for its variant
    no_image, what = load_checker(shipped / "verifier-no-image", 3)  # a folder: whatever it holds
    assert not no_image.cfg.use_image and what.startswith("no-image verifier")
    with pytest.raises(ValueError, match="not a no-context verifier"):
        load_checker(shipped / "verifier-no-image", 3, "no-context")
    with pytest.raises(ValueError, match="F0 of size 3"):
        load_checker(shipped / "verifier", 5)
