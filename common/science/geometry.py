"""The whisker array as data: validated geometry, assumed tips and true shaft points.

Head frame = camera frame (OpenCV convention): origin at the camera, x right, y down, z forward
along the optical axis, millimetres. A whisker rotates at its base about its whisk axis; a positive
whisk angle turns the rest direction about that axis by the right-hand rule.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from importlib import resources
from pathlib import Path
from typing import Annotated, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from bellabot.common.config import load_model

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]

# The head of the paper, shipped as package data so that any install (editable or not) has it.
DEFAULT_ARRAY_FILE = Path(str(resources.files("bellabot.deploy") / "whisker_array.toml"))


class Circle(StrEnum):
    INNER = "inner"
    OUTER = "outer"


def _unit(vector: list[float], field: str) -> list[float]:
    norm = float(np.linalg.norm(vector))
    if norm < 1e-9:
        raise ValueError(f"{field} must be a non-zero vector")
    return [float(c) / norm for c in vector]


class WhiskerSpec(BaseModel):
    """One whisker as built: where its base sits, where it points, and how it is bent."""

    model_config = ConfigDict(extra="forbid")

    id: int = Field(ge=1)
    circle: Circle
    base_mm: Vec3
    rest_direction: Vec3
    whisk_axis: Vec3
    length_mm: float = Field(gt=0, le=500)
    # Lateral offset of the tip caused by an intrinsic bend (0 = straight); the shaft curves
    # quadratically along its length towards bend_direction.
    bend_mm: float = Field(default=0.0, ge=0, le=60)
    bend_direction: Vec3 = [0.0, 0.0, 0.0]

    @field_validator("rest_direction", "whisk_axis")
    @classmethod
    def _normalised(cls, value: list[float], info) -> list[float]:
        return _unit(value, info.field_name)

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        if abs(float(np.dot(self.rest_direction, self.whisk_axis))) > 1e-3:
            raise ValueError("whisk_axis must be perpendicular to rest_direction")
        if self.bend_mm > 0:
            self.bend_direction = _unit(self.bend_direction, "bend_direction")
            if abs(float(np.dot(self.bend_direction, self.rest_direction))) > 1e-3:
                raise ValueError("bend_direction must be perpendicular to rest_direction")
        return self


class WhiskerArraySpec(BaseModel):
    """The whole head: whiskers numbered 1..N, inner circle first, and the orient's fixed depth."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1)
    whisker_count: int = Field(ge=1, le=1024)
    # Whisking sweeps each whisker through ±whisk_range_deg about its rest direction.
    whisk_range_deg: float = Field(gt=0, le=45)
    # The fixed perpendicular distance at which the map's 2D estimate is placed for the orient.
    orient_depth_mm: float = Field(gt=0, le=1000)
    whiskers: list[WhiskerSpec]

    @model_validator(mode="after")
    def _numbered(self) -> Self:
        if len(self.whiskers) != self.whisker_count:
            raise ValueError(
                f"whiskers: {len(self.whiskers)} entries but whisker_count is {self.whisker_count}"
            )
        ids = [w.id for w in self.whiskers]
        if len(set(ids)) != len(ids):
            duplicated = sorted({i for i in ids if ids.count(i) > 1})
            raise ValueError(f"whiskers: duplicate id {duplicated[0]}")
        if ids != list(range(1, len(ids) + 1)):
            raise ValueError("whiskers: ids must be 1..whisker_count in order")
        return self


def load_array_spec(path: Path = DEFAULT_ARRAY_FILE) -> WhiskerArraySpec:
    return load_model(WhiskerArraySpec, path)


def rotate(vectors: np.ndarray, axes: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of row vectors about unit row axes by per-row angles (broadcasting)."""
    cos = np.cos(angles_rad)[..., None]
    sin = np.sin(angles_rad)[..., None]
    ax, ay, az = axes[..., 0], axes[..., 1], axes[..., 2]
    vx, vy, vz = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    cross = np.stack([ay * vz - az * vy, az * vx - ax * vz, ax * vy - ay * vx], axis=-1)
    dot = (ax * vx + ay * vy + az * vz)[..., None]
    return vectors * cos + cross * sin + axes * dot * (1.0 - cos)


@dataclass(frozen=True)
class WhiskerArray:
    """Array form of a WhiskerArraySpec for fast vectorised geometry (index 0 = whisker 1)."""

    spec: WhiskerArraySpec
    bases: np.ndarray
    rests: np.ndarray
    axes: np.ndarray
    lengths: np.ndarray
    bends: np.ndarray
    inner: np.ndarray

    @classmethod
    def from_spec(cls, spec: WhiskerArraySpec) -> WhiskerArray:
        whiskers = spec.whiskers
        return cls(
            spec=spec,
            bases=np.array([w.base_mm for w in whiskers], dtype=float),
            rests=np.array([w.rest_direction for w in whiskers], dtype=float),
            axes=np.array([w.whisk_axis for w in whiskers], dtype=float),
            lengths=np.array([w.length_mm for w in whiskers], dtype=float),
            bends=np.array([np.multiply(w.bend_direction, w.bend_mm) for w in whiskers]),
            inner=np.array([w.circle is Circle.INNER for w in whiskers]),
        )

    @property
    def count(self) -> int:
        return len(self.lengths)

    @property
    def orient_depth_mm(self) -> float:
        return self.spec.orient_depth_mm

    @property
    def whisk_range_deg(self) -> float:
        return self.spec.whisk_range_deg

    def with_bases(self, bases: np.ndarray) -> WhiskerArray:
        """The same whiskers mounted at other base positions (used to build morphed maps)."""
        specs = [
            w.model_copy(update={"base_mm": [float(c) for c in b]})
            for w, b in zip(self.spec.whiskers, bases, strict=True)
        ]
        return WhiskerArray.from_spec(self.spec.model_copy(update={"whiskers": specs}))

    def assumed_tip(self, index: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
        """Tip as the map assumes it: rigid, straight, contact at the tip, coaxial with base."""
        index = np.asarray(index)
        direction = rotate(self.rests[index], self.axes[index], np.radians(angle_deg))
        return self.bases[index] + self.lengths[index][..., None] * direction

    def shaft_point(
        self, index: np.ndarray, angle_deg: np.ndarray, fraction: np.ndarray
    ) -> np.ndarray:
        """Point at `fraction` (0 base .. 1 tip) along the real, possibly bent, shaft."""
        index = np.asarray(index)
        fraction = np.asarray(fraction, dtype=float)[..., None]
        local = (
            fraction * self.lengths[index][..., None] * self.rests[index]
            + fraction**2 * self.bends[index]
        )
        return self.bases[index] + rotate(local, self.axes[index], np.radians(angle_deg))

    def true_tip(self, index: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
        return self.shaft_point(index, angle_deg, np.ones(np.shape(angle_deg)))

    def sweep_direction(self, index: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Unit direction in which shaft points move as the whisk angle grows (the side from
        which a whisker sweeping forward meets a ball)."""
        index = np.asarray(index)
        motion = np.cross(self.axes[index], np.asarray(points) - self.bases[index])
        return motion / np.linalg.norm(motion, axis=-1, keepdims=True)

    def ball_touching(
        self, index: np.ndarray, points: np.ndarray, ball_radius_mm: float
    ) -> np.ndarray:
        """Centre of a ball of that radius touching the shaft at `points` from the sweep side."""
        return np.asarray(points) + ball_radius_mm * self.sweep_direction(index, points)

    def shaft_polyline(self, index: int, angle_deg: float, samples: int = 23) -> np.ndarray:
        """The real shaft at one whisk angle as `samples` points from base to tip."""
        fractions = np.linspace(0.0, 1.0, samples)
        return self.shaft_point(np.full(samples, index), np.full(samples, angle_deg), fractions)


def distance_to_polyline(point: np.ndarray, polyline: np.ndarray) -> tuple[float, np.ndarray]:
    """Shortest distance from a point to a polyline and the closest point on it."""
    starts, ends = polyline[:-1], polyline[1:]
    segments = ends - starts
    lengths_sq = np.maximum(np.sum(segments**2, axis=1), 1e-12)
    t = np.clip(np.sum((point - starts) * segments, axis=1) / lengths_sq, 0.0, 1.0)
    closest = starts + t[:, None] * segments
    distances = np.linalg.norm(closest - point, axis=1)
    best = int(np.argmin(distances))
    return float(distances[best]), closest[best]


def ball_contact(
    array: WhiskerArray,
    index: int,
    ball_centre: np.ndarray,
    ball_radius_mm: float,
    angle_deg: float,
) -> np.ndarray | None:
    """Where the real shaft at `angle_deg` touches a ball, or None if it does not reach it."""
    distance, closest = distance_to_polyline(ball_centre, array.shaft_polyline(index, angle_deg))
    return closest if distance <= ball_radius_mm else None
