"""Bayesian regression on a basis of the map ("rbf", "polar", "affine").

The camera error is first turned into the map-space miss of the orient, −J⁻¹e (see
pointing.map_miss): off the optical axis the orient's gain falls (to ~0.45 for the outer
circle), so the raw error understates the miss. The weights are the posterior mean of a
linear-Gaussian model fitted to those misses (recursive least squares, a Kalman filter on the
weights): the step comes from the posterior covariance, large where the map has seen little and
small where it has averaged many contacts. β is not used by this family. The learners never see
the truth: only the estimate, their own orient target, the camera error and the orient's fixed
depth D, the map's own assumption.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bellabot.common.science.learners.base import (
    SYMMETRISE_EVERY,
    posterior_from,
    posterior_state,
)
from bellabot.common.science.pointing import OrientModel, map_miss

BAYES_STATE_VERSION = 1


def _unit_rows(values: np.ndarray) -> np.ndarray:
    """Each row scaled to unit length (rows that vanish stay zero: the estimate is off the map)."""
    norms = np.linalg.norm(values, axis=1, keepdims=True)
    return np.divide(values, norms, out=np.zeros_like(values), where=norms > 1e-9)


@dataclass(frozen=True)
class GaussianLayer:
    """Radial basis functions of the estimate: Gaussian tuning curves at fixed centres, the
    vector unit-normalised so that the layer's prior variance is its variance at every spot."""

    centres: np.ndarray
    sigma_mm: float
    prior_var_mm2: float

    @classmethod
    def grid(
        cls, extent_mm: float, per_side: int, sigma_mm: float, prior_var_mm2: float
    ) -> GaussianLayer:
        edges = np.linspace(-extent_mm, extent_mm, per_side + 1)
        axis = 0.5 * (edges[:-1] + edges[1:])
        gx, gy = np.meshgrid(axis, axis)
        return cls(np.column_stack([gx.ravel(), gy.ravel()]), sigma_mm, prior_var_mm2)

    @property
    def size(self) -> int:
        return len(self.centres)

    def fibre_centres(self) -> np.ndarray:
        return self.centres

    def encode(self, xy: np.ndarray) -> np.ndarray:
        squared = ((xy[:, None, :] - self.centres[None, :, :]) ** 2).sum(axis=2)
        return _unit_rows(np.exp(-0.5 * squared / self.sigma_mm**2))


@dataclass(frozen=True)
class PolarLayer:
    """Fibres on rings × sectors around the camera: tuned in radius and in bearing, so a fibre is
    long along the radial whisk arcs and narrow across them, and fine near the centre where the
    inner whiskers' arcs begin close together."""

    ring_radii_mm: np.ndarray
    sectors: int
    ring_sigma_mm: float
    sector_sigma_fraction: float
    prior_var_mm2: float

    @property
    def size(self) -> int:
        return len(self.ring_radii_mm) * self.sectors

    def bearings(self) -> np.ndarray:
        return 2.0 * np.pi * np.arange(self.sectors) / self.sectors

    def fibre_centres(self) -> np.ndarray:
        """(size, 2) centres, ring-major (fibre index = ring * sectors + sector)."""
        radius, bearing = np.meshgrid(self.ring_radii_mm, self.bearings(), indexing="ij")
        return np.column_stack(
            [(radius * np.cos(bearing)).ravel(), (radius * np.sin(bearing)).ravel()]
        )

    def encode(self, xy: np.ndarray) -> np.ndarray:
        radius = np.hypot(xy[:, 0], xy[:, 1])
        bearing = np.arctan2(xy[:, 1], xy[:, 0])
        turn = np.angle(np.exp(1j * (bearing[:, None] - self.bearings()[None, :])))
        width = self.sector_sigma_fraction * 2.0 * np.pi / self.sectors
        across = np.exp(-0.5 * (turn / width) ** 2)
        along = np.exp(
            -0.5 * ((radius[:, None] - self.ring_radii_mm[None, :]) / self.ring_sigma_mm) ** 2
        )
        return _unit_rows((along[:, :, None] * across[:, None, :]).reshape(len(xy), -1))


@dataclass(frozen=True)
class AffineLayer:
    """[x/s, y/s, 1]: the bias is an affine function of the estimate (s keeps it well scaled)."""

    scale_mm: float
    prior_var_mm2: float

    @property
    def size(self) -> int:
        return 3

    def fibre_centres(self) -> None:
        """Its weights are a transform's coefficients: they have no place on the map."""
        return None

    def encode(self, xy: np.ndarray) -> np.ndarray:
        return np.column_stack([xy / self.scale_mm, np.ones(len(xy))])


Layer = GaussianLayer | PolarLayer | AffineLayer


class BayesianLearner:
    """Posterior-mean weights of a linear-Gaussian model of the orient's miss over a fixed basis.

    Model: the correction that centres a contact = Σ layers φ(estimate)·W, with a zero-mean
    Gaussian prior on W (each layer its own variance: coarse layers explain first, fine ones the
    detail) and measurement noise of `noise_mm` per axis (the scatter of where along the shaft the
    ball is met, plus the camera). Each contact is one recursive-least-squares / Kalman update.

    The world may change under the map: the bias at a spot may wander by `drift_mm` per contact
    (process noise keeps the gain from vanishing), and `forgetting` λ < 1 divides the covariance by
    λ at each contact (exponential forgetting, for low-dimensional bases that every contact
    excites: in a local basis it would inflate unvisited regions without bound).

    Features carry the estimate itself in their last two entries, so that `learn` knows the
    orient target it made (estimate + bias) and can linearise the orient there.
    """

    def __init__(
        self,
        name: str,
        layers: list[Layer],
        depth_mm: float,
        orient: OrientModel = OrientModel.POINT,
        noise_mm: float = 4.0,
        drift_mm: float = 0.0,
        forgetting: float = 1.0,
    ) -> None:
        if depth_mm <= 0:
            raise ValueError("depth_mm must be positive: it is the orient's fixed depth D")
        if noise_mm <= 0:
            raise ValueError("noise_mm must be positive")
        if drift_mm < 0:
            raise ValueError("drift_mm must not be negative")
        if not 0.5 <= forgetting <= 1.0:
            raise ValueError("forgetting must be in [0.5, 1]")
        self.name = name
        self.layers = layers
        self.depth_mm = depth_mm
        self.orient = orient
        self.noise_mm = noise_mm
        self.noise_var = noise_mm**2
        self.drift_mm = drift_mm
        self.forgetting = forgetting
        self.prior_var = np.concatenate(
            [np.full(layer.size, float(layer.prior_var_mm2)) for layer in layers]
        )
        self.drift_var = (
            drift_mm**2 * self.prior_var / float(sum(layer.prior_var_mm2 for layer in layers))
        )
        self.n_basis = len(self.prior_var)
        self.reset()

    def reset(self) -> None:
        self.weights = np.zeros((self.n_basis, 2))
        self.covariance = np.diag(self.prior_var)
        self.updates = 0

    def features(
        self,
        xy: np.ndarray,
        whisker: np.ndarray | int | None = None,
        angle_deg: np.ndarray | float | None = None,
        fraction: np.ndarray | float | None = None,
    ) -> np.ndarray:
        xy = np.asarray(xy, dtype=float)
        rows = xy[None, :] if xy.ndim == 1 else xy
        encoded = np.concatenate([layer.encode(rows) for layer in self.layers] + [rows], axis=1)
        return encoded[0] if xy.ndim == 1 else encoded

    def bias(self, features: np.ndarray) -> np.ndarray:
        return features[..., : self.n_basis] @ self.weights

    def bias_with(self, features: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """bias() under other weights, or under each of a stack of them ((t, n, 2) → (t, m, 2))."""
        return np.ascontiguousarray(features[..., : self.n_basis]) @ weights

    def touch_gains(self, features: np.ndarray) -> np.ndarray:
        """Per row of features, a candidate touch: how much one contact there would shrink
        the summed predictive variance (mm², both axes) of the bias at all rows, under the
        current posterior (active placement asks for the largest)."""
        phi = np.atleast_2d(features)[:, : self.n_basis]
        shared = phi @ self.covariance @ phi.T
        return 2.0 * np.sum(shared**2, axis=0) / (np.diag(shared) + self.noise_var)

    def learn(self, features: np.ndarray, error_mm: np.ndarray) -> None:
        """One posterior update from this orient's miss; a positive step cancels the error."""
        phi = features[: self.n_basis]
        target = features[self.n_basis :] + phi @ self.weights
        miss = map_miss(target, error_mm, self.depth_mm, self.orient)
        self.updates += 1
        if miss is None:
            return
        spread = self.covariance @ phi
        gain = spread / (float(phi @ spread) + self.noise_var)
        self.weights += np.outer(gain, miss)
        self.covariance -= np.outer(gain, spread)
        if self.forgetting < 1.0:
            self.covariance /= self.forgetting
        if self.drift_var.any():
            self.covariance[np.diag_indices(self.n_basis)] += self.drift_var
        if self.updates % SYMMETRISE_EVERY == 0:
            self.covariance = 0.5 * (self.covariance + self.covariance.T)

    def fibre_centres(self) -> np.ndarray | None:
        centres = [layer.fibre_centres() for layer in self.layers]
        return None if any(c is None for c in centres) else np.concatenate(centres)

    def state(self) -> dict:
        return posterior_state(self, BAYES_STATE_VERSION)

    def load_state(self, state: dict) -> None:
        """Restore the posterior and count, or raise LearnerStateError and change nothing."""
        self.weights, self.covariance, self.updates = posterior_from(
            self, state, BAYES_STATE_VERSION
        )
