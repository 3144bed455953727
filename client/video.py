"""Videos of episodes (agentview frames at the control rate), for `svvla-edge --video` and `svvla eval`."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

from svvla.client.config import RealtimeConfig

FPS = int(RealtimeConfig().hz)  # one frame per control step


def can_write(suffix: str) -> str | None:
    """None when a video with this suffix can be written here, else what to install."""
    if importlib.util.find_spec("imageio") is None:
        return "videos need imageio (pip install 'svvla[video]')"
    if suffix.lower() != ".gif" and importlib.util.find_spec("imageio_ffmpeg") is None:
        what = suffix or "a file without suffix"
        return f"writing {what} needs imageio-ffmpeg (pip install 'svvla[video]'); a .gif needs only imageio"
    return None


def best_suffix() -> str | None:
    """.mp4 where imageio-ffmpeg is installed, else .gif, None without imageio."""
    if can_write(".mp4") is None:
        return ".mp4"
    return ".gif" if can_write(".gif") is None else None


def open_writer(path: Path) -> Any:
    """A writer taking frames one by one (`append_data`, `close`); ValueError saying what is missing."""
    missing = can_write(path.suffix)
    if missing is not None:
        raise ValueError(missing)
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        return imageio.get_writer(str(path), mode="I", duration=1 / FPS)
    return imageio.get_writer(str(path), fps=FPS, macro_block_size=1)
