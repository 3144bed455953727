"""Where the shipped checkpoints live (`checkpoints/` at the repository root, or `$SVVLA_CHECKPOINTS`): the one
neutral place the server, the edge, training and evaluation all read them from."""

from __future__ import annotations

import os
from pathlib import Path

ENV_VAR = "SVVLA_CHECKPOINTS"


def checkpoint_root() -> Path:
    """`$SVVLA_CHECKPOINTS`, else the `checkpoints/` folder of the source tree."""
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "checkpoints"


def default_planner_checkpoint() -> Path | None:
    path = checkpoint_root() / "planner"
    return path if (path / "config.json").is_file() else None


def default_ar_checkpoint() -> Path | None:
    """The shipped autoregressive planner (`svvla-planner-server --model ar`), if there is one."""
    path = checkpoint_root() / "ar-planner"
    return path if (path / "config.json").is_file() else None


def verifier_folder(variant: str = "full") -> str:
    """The folder a verifier variant ships in: `verifier/`, or `verifier-no-context/`, `verifier-no-image/`,
    `verifier-plan/`, `verifier-gate/` (the replan gate)."""
    return "verifier" if variant == "full" else f"verifier-{variant}"


def default_verifier_checkpoint(variant: str = "full") -> Path | None:
    """The shipped verifier of this variant, if there is one."""
    path = checkpoint_root() / verifier_folder(variant)
    config = "gate.json" if variant == "gate" else "verifier.json"
    return path if (path / config).is_file() else None
