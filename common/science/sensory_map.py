"""Head-centred topographic map of whisker space and its coarse coding into parallel fibres.

A contact writes a 2D Gaussian at the assumed tip (projected onto the camera plane). The map is
coarse coded into cells, one per parallel fibre: each fibre's signal is the Gaussian's mass inside
its cell (exact, by the separable erf integral), and the vector of signals is normalised to unit
length so that the learning rate β is the fraction of an error corrected at a contact's own spot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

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

    def _mass(self, edges: np.ndarray, centre: float) -> np.ndarray:
        width = self.sigma_mm * math.sqrt(2.0)
        cdf = np.fromiter((math.erf((e - centre) / width) for e in edges.tolist()), float)
        return cdf[1:] - cdf[:-1]

    def encode(self, xy: np.ndarray) -> np.ndarray:
        """Normalised parallel-fibre signals for a Gaussian at xy; zeros if it falls off the map."""
        p = (
            self._mass(self.y_edges, float(xy[1]))[:, None]
            * self._mass(self.x_edges, float(xy[0]))[None, :]
        ).ravel()
        norm = float(np.linalg.norm(p))
        return p / norm if norm > 1e-9 else np.zeros_like(p)

    def encode_many(self, xy: np.ndarray) -> np.ndarray:
        """encode() for each row of an (m, 2) array."""
        return np.array([self.encode(row) for row in np.asarray(xy)])
