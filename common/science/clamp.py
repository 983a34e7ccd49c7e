"""Clamping small arrays on hot paths (the 500 Hz world step, the board's frames)."""

from __future__ import annotations

import numpy as np


def clamp(values: np.ndarray, low: float, high: float, out: np.ndarray | None = None) -> np.ndarray:
    """`values` held within [low, high] (into `out` if given) by two ufuncs: np.clip's Python
    layers cost more than the clamp itself on arrays of a few dozen numbers, hundreds of times a
    second."""
    return np.minimum(np.maximum(values, low, out=out), high, out=out)
