"""Offscreen renderers' lifetime in one process: never freed while it runs, all freed before EGL ends.

Freeing a MuJoCo EGL context (Renderer.close, or its __del__) calls eglReleaseThread, after which every
other live renderer in the process returns wrong images (measured: mean abs error 35/255 against a
fresh process). So every renderer is kept from its making to the process's exit, closed environments'
too; each holds only a 128x128 offscreen buffer. At exit, MuJoCo and robosuite (LIBERO) each end the
EGL display from an `atexit` handler, and a renderer freed after that prints EGL tracebacks from its
__del__. So the kept renderers are closed by an `atexit` handler registered after theirs (handlers
run last-registered first), while the display is still there.
"""

from __future__ import annotations

import atexit
from typing import Protocol, TypeVar


class Closable(Protocol):
    """Anything that frees its renderer on `close()`: a MuJoCo renderer, a LIBERO environment."""

    def close(self) -> None: ...


_T = TypeVar("_T", bound=Closable)
_KEPT: list[Closable] = []  # MuJoCo renderers, and LIBERO environments (their renderers inside)


def keep(renderer: _T) -> _T:
    """Hold a renderer just made (or a whole LIBERO environment) until exit, then `close()` it; returns it.

    Call it right after making it: making the first one may create the EGL display and register its end.
    """
    _KEPT.append(renderer)
    atexit.unregister(_close_all)  # (re-)registered last, so it runs before every display's end
    atexit.register(_close_all)
    return renderer


def _close_all() -> None:
    """Close every kept renderer; at exit, when none draws again."""
    kept = _KEPT[::-1]
    _KEPT.clear()
    for renderer in kept:
        renderer.close()
