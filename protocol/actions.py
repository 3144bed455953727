"""OpenVLA-OFT's action normalisation, the one definition every part of svvla uses.

A planner's q01/q99 bounds (`ServerInfo.action_low/high`) map actions to [-1, 1]: the space the
planner regresses in, the verifier and the gate compare in, and the trainers fit in. Both directions
compute in the dtype of their inputs, so a float32 planner stays float32 and a float64 edge float64.
"""

from __future__ import annotations

import numpy as np

SPAN_EPS = 1e-8  # a dimension whose bounds coincide does not divide by zero


def normalize(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Environment units -> [-1, 1] (clipped): 2 (a - q01) / (q99 - q01) - 1."""
    span = np.maximum(high - low, SPAN_EPS)
    return np.clip(2.0 * (actions - low) / span - 1.0, -1.0, 1.0)


def unnormalize(x: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """[-1, 1] -> environment units, float32, after clipping x to [-1, 1]: 0.5 (x + 1)(q99 - q01) + q01."""
    return (0.5 * (np.clip(x, -1.0, 1.0) + 1.0) * (high - low) + low).astype(np.float32)
