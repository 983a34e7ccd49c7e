"""Morphed maps: the assumed geometry distorted on purpose, the truth untouched (paper §III)."""

from __future__ import annotations

from enum import IntEnum

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bellabot.common.science.geometry import WhiskerArray


class MorphType(IntEnum):
    EXPAND = 1
    ROTATE = 2
    EXPAND_ROTATE = 3
    RANDOM_TRANSLATE = 4


class MorphParams(BaseModel):
    """Magnitudes of the four morph types; defaults are the paper's."""

    model_config = ConfigDict(extra="forbid")

    expand_mm: float = Field(default=30.0, ge=-100, le=200)
    rotate_deg: float = Field(default=45.0, ge=-180, le=180)
    jitter_mm: float = Field(default=20.0, ge=0, le=200)


def morphed_bases(
    truth: WhiskerArray, morph: MorphType, params: MorphParams, rng: np.random.Generator
) -> np.ndarray:
    """Base positions the map assumes: the true bases with their polar coordinates distorted.

    Types 1-3 change each base's polar radius and/or angle in the camera plane; type 4 moves
    each base by jitter_mm in a direction drawn uniformly from ±π. Depth (z) is never changed.
    """
    bases = truth.bases.copy()
    radius = np.hypot(bases[:, 0], bases[:, 1])
    angle = np.arctan2(bases[:, 1], bases[:, 0])
    if morph in (MorphType.EXPAND, MorphType.EXPAND_ROTATE):
        radius = radius + params.expand_mm
    if morph in (MorphType.ROTATE, MorphType.EXPAND_ROTATE):
        angle = angle + np.radians(params.rotate_deg)
    bases[:, 0] = radius * np.cos(angle)
    bases[:, 1] = radius * np.sin(angle)
    if morph is MorphType.RANDOM_TRANSLATE:
        direction = rng.uniform(-np.pi, np.pi, size=truth.count)
        bases[:, 0] += params.jitter_mm * np.cos(direction)
        bases[:, 1] += params.jitter_mm * np.sin(direction)
    return bases
