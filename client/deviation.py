"""The deviation rule of paper Sec. 3.2: E_t = ||a'_t - a_t||_1 / (2 * action_dim) in normalised space."""

from __future__ import annotations

import numpy as np
from svvla.protocol.actions import normalize


def normalize_action(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Environment units -> [-1, 1] with the planner's q01/q99 bounds, in float64 (`svvla.protocol.actions`)."""
    return normalize(np.asarray(action, np.float64), low, high)


def action_gap(reference: np.ndarray, planned: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """a'_t - a_t per dimension in normalised space (`reference` normalised, `planned` in env units)."""
    return np.clip(np.asarray(reference, np.float64), -1.0, 1.0) - normalize_action(planned, low, high)


def deviation(
    reference: np.ndarray,
    planned: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    skip: int | None = None,
    only: int | None = None,
    offset: np.ndarray | None = None,
) -> float:
    """E_t in [0, 1]: `reference` is the verifier's normalised action, `planned` is in env units;
    `skip` leaves one dimension out (and out of the mean), `only` compares that dimension alone;
    `offset` (normalised) is subtracted from reference - planned before the comparison (E_t may then
    exceed 1)."""
    if skip is not None and only is not None:
        raise ValueError("give skip or only, not both")
    gap = action_gap(reference, planned, low, high)
    diff = np.abs(gap if offset is None else gap - offset)
    if skip is not None:
        diff = np.delete(diff, skip, axis=-1)
    if only is not None:
        diff = diff[..., only : only + 1]
    return float(diff.sum() / (2.0 * diff.shape[-1]))
