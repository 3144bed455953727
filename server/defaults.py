"""Where the shipped checkpoints live (`checkpoints/` at the repository root, or inside the package)."""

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


def default_verifier_checkpoint(variant: str = "full") -> Path | None:
    """The shipped verifier (`verifier/`), or an ablation's (`verifier-no-context/`, `verifier-no-image/`)."""
    path = checkpoint_root() / ("verifier" if variant == "full" else f"verifier-{variant}")
    return path if (path / "verifier.json").is_file() else None
