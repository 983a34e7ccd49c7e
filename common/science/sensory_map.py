"""Head-centred topographic map of whisker space and its coarse coding into parallel fibres.

A contact writes a 2D Gaussian at the assumed tip (projected onto the camera plane). The map is
coarse coded into cells, one per parallel fibre: each fibre's signal is the Gaussian's mass inside
its cell (exact, by the separable erf integral), and the vector of signals is normalised to unit
length so that the learning rate β is the fraction of an error corrected at a contact's own spot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from operator import sub

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

# math.erf over arrays (NumPy has no erf), for exact Gaussian masses over many cells at once.
ERF = np.frompyfunc(math.erf, 1, 1)


class MapParams(BaseModel):
    """Extent, blur and fibre grid of the map."""

    model_config = ConfigDict(extra="forbid")

    # The map covers [-extent_mm, +extent_mm] in x and y around the camera.
    extent_mm: float = Field(default=180.0, gt=0, le=2000)
    # Standard deviation of the Gaussian written at a contact.
    sigma_mm: float = Field(default=22.0, gt=0, le=500)
    # Parallel fibres per side: grid × grid cells (8 × 8 in the paper).
    grid: int = Field(default=8, ge=1, le=128)
    # Raster cells per side used only to draw the map.
    raster: int = Field(default=96, ge=8, le=1024)


def gaussian_raster(params: MapParams, centre_xy: np.ndarray) -> np.ndarray:
    """The map itself, sampled on a raster (for figures): a unit-peak Gaussian at the estimate."""
    axis = np.linspace(-params.extent_mm, params.extent_mm, params.raster)
    gx = np.exp(-0.5 * ((axis - centre_xy[0]) / params.sigma_mm) ** 2)
    gy = np.exp(-0.5 * ((axis - centre_xy[1]) / params.sigma_mm) ** 2)
    return np.outer(gy, gx)


@dataclass(frozen=True)
class CoarseCoder:
    """Cells bounded by x_edges × y_edges (possibly non-uniform); fibre index = iy * nx + ix."""

    x_edges: np.ndarray
    y_edges: np.ndarray
    sigma_mm: float
    # The edges in units of the erf's width (σ√2), as plain floats, once: encode() runs per contact.
    _x_scaled: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _y_scaled: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _inv_width: float = field(init=False, repr=False, compare=False)

    @classmethod
    def uniform(cls, params: MapParams) -> CoarseCoder:
        edges = np.linspace(-params.extent_mm, params.extent_mm, params.grid + 1)
        return cls(x_edges=edges, y_edges=edges.copy(), sigma_mm=params.sigma_mm)

    @property
    def n_fibres(self) -> int:
        return (len(self.x_edges) - 1) * (len(self.y_edges) - 1)

    def cell_centres(self) -> np.ndarray:
        """(n_fibres, 2) centres in fibre order."""
        cx = 0.5 * (self.x_edges[:-1] + self.x_edges[1:])
        cy = 0.5 * (self.y_edges[:-1] + self.y_edges[1:])
        gx, gy = np.meshgrid(cx, cy)
        return np.column_stack([gx.ravel(), gy.ravel()])

    def __post_init__(self) -> None:
        inv_width = 1.0 / (self.sigma_mm * math.sqrt(2.0))
        object.__setattr__(self, "_inv_width", inv_width)
        object.__setattr__(self, "_x_scaled", tuple((self.x_edges * inv_width).tolist()))
        object.__setattr__(self, "_y_scaled", tuple((self.y_edges * inv_width).tolist()))

    @staticmethod
    def _mass(scaled_edges: tuple[float, ...], scaled_centre: float) -> list[float]:
        """The Gaussian's mass between consecutive edges along one axis, up to the constant factor
        that normalising removes: one erf per edge, each step a C-level map over the edges."""
        cdf = list(map(math.erf, map(scaled_centre.__rsub__, scaled_edges)))
        return list(map(sub, cdf[1:], cdf))

    def encode(self, xy: np.ndarray) -> np.ndarray:
        """Normalised parallel-fibre signals for a Gaussian at xy; zeros if it falls off the map.

        The code is separable: the masses per column times the masses per row, its norm the
        product of theirs. So one erf per edge and one outer product make the whole code, in
        plain floats up to that product (per contact, NumPy's per-call cost outweighs the
        arithmetic on a few dozen numbers)."""
        mass_x = self._mass(self._x_scaled, float(xy[0]) * self._inv_width)
        mass_y = self._mass(self._y_scaled, float(xy[1]) * self._inv_width)
        norm = math.hypot(*mass_y) * math.hypot(*mass_x)
        if not norm > 1e-9:  # off the map (or not a number): no fibre fires
            return np.zeros(len(mass_y) * len(mass_x))
        code = np.multiply.outer(mass_y, mass_x).ravel()
        code /= norm
        return code

    def encode_many(self, xy: np.ndarray) -> np.ndarray:
        """encode() for each row of an (m, 2) array."""
        return np.array([self.encode(row) for row in np.asarray(xy)])
