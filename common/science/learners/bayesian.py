"""Bayesian regression on a basis of the map ("rbf", "polar", "affine").

The camera error is first turned into the map-space miss of the orient, −J⁻¹e (see
pointing.map_miss): off the optical axis the orient's gain falls (to ~0.45 for the outer
circle), so the raw error understates the miss. The weights are the posterior mean of a
linear-Gaussian model fitted to those misses (recursive least squares, a Kalman filter on the
weights): the step comes from the posterior covariance, large where the map has seen little and
small where it has averaged many contacts. β is not used by this family. The learners never see
the truth: only the estimate, their own orient target, the camera error and the orient's fixed
depth D, the map's own assumption.

With depth (`learners.depth`) the first layer (the paper's coarse grid, or the affine map) is
also taken times a few tuning curves over the estimated fraction along the shaft, with a prior
of its own: the bias may then change along each shaft. Only the first layer: the fine layers'
hundreds of fibres times the curves would make a covariance of millions of entries to update at
every contact, and the fine detail is what the depth part must not have to learn again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bellabot.common.science.learners.base import (
    SYMMETRISE_EVERY,
    Capabilities,
    FieldLearner,
    older_posterior,
    posterior_from,
    posterior_state,
    version_of,
)
from bellabot.common.science.learners.depth import (
    DEFAULT_DEPTH_BINS,
    DepthCode,
    code_of,
    depth_clause,
    shared_only,
)
from bellabot.common.science.learners.registry import LearnerKind
from bellabot.common.science.pointing import OrientModel, map_miss
from bellabot.common.science.sensory_map import MapParams

# 2: the basis gained the depth part (version 1's, the layers alone, still load).
BAYES_STATE_VERSION = 2
# Each update's rank-one change to the covariance is kept as a factor u (the update subtracts
# u uᵀ) until this many have gathered, then all are subtracted as one matrix product: rewriting
# the whole 768 × 768 covariance at every contact was most of `bellabot compare`'s time.
FOLD_EVERY = 64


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

    def describe(self) -> str:
        side = round(len(self.centres) ** 0.5)
        return (
            f"{side}×{side} Gaussians (σ {self.sigma_mm:.0f} mm, prior σ "
            f"{self.prior_var_mm2**0.5:.0f} mm)"
        )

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

    def describe(self) -> str:
        return (
            f"{len(self.ring_radii_mm)} rings × {self.sectors} sectors (ring σ "
            f"{self.ring_sigma_mm:.0f} mm, prior σ {self.prior_var_mm2**0.5:.0f} mm)"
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

    def describe(self) -> str:
        return f"[x, y, 1] features (prior σ {self.prior_var_mm2**0.5:.0f} mm)"

    def encode(self, xy: np.ndarray) -> np.ndarray:
        return np.column_stack([xy / self.scale_mm, np.ones(len(xy))])


Layer = GaussianLayer | PolarLayer | AffineLayer


class BayesianLearner(FieldLearner):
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
        depth: DepthCode | None = None,
        depth_prior_mm: float = 10.0,
    ) -> None:
        if depth_mm <= 0:
            raise ValueError("depth_mm must be positive: it is the orient's fixed depth D")
        if noise_mm <= 0:
            raise ValueError("noise_mm must be positive")
        if drift_mm < 0:
            raise ValueError("drift_mm must not be negative")
        if not 0.5 <= forgetting <= 1.0:
            raise ValueError("forgetting must be in [0.5, 1]")
        if depth_prior_mm <= 0:
            raise ValueError("depth_prior_mm must be positive")
        self.name = name
        self.layers = layers
        self.depth_mm = depth_mm
        self.orient = orient
        self.noise_mm = noise_mm
        self.noise_var = noise_mm**2
        self.drift_mm = drift_mm
        self.forgetting = forgetting
        self.depth = depth
        self.n_shared = sum(layer.size for layer in layers)
        depth_size = layers[0].size * depth.bins if depth else 0
        self.prior_var = np.concatenate(
            [np.full(layer.size, float(layer.prior_var_mm2)) for layer in layers]
            + [np.full(depth_size, depth_prior_mm**2)]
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
        # Whether a contact with a fraction has been learned: until one, the depth part is
        # uncorrelated with the layers, and a tip contact updates the layers' block alone.
        self._depth_reached = False

    @property
    def covariance(self) -> np.ndarray:
        """The posterior covariance, the updates not yet folded in subtracted first."""
        self._fold()
        return self._base

    @covariance.setter
    def covariance(self, value: np.ndarray) -> None:
        self._base = value
        self._factors = np.zeros((self.n_basis, FOLD_EVERY))
        self._pending = 0

    def _fold(self) -> None:
        """Subtract the pending rank-one updates from the base as one matrix product."""
        if self._pending:
            factors = self._factors[:, : self._pending]
            self._base -= factors @ factors.T
            self._pending = 0

    def _code(self, xy: np.ndarray, fraction: np.ndarray | float | None) -> np.ndarray:
        rows = xy[None, :] if xy.ndim == 1 else xy
        codes = [layer.encode(rows) for layer in self.layers]
        if self.depth:
            along = None if fraction is None else np.broadcast_to(fraction, (len(rows),))
            codes.append(self.depth.extend(codes[0], along)[:, codes[0].shape[1] :])
        encoded = np.concatenate([*codes, rows], axis=1)
        return encoded[0] if xy.ndim == 1 else encoded

    def _used(self, features: np.ndarray) -> int:
        """How many leading basis functions these features use (the layers alone when no
        estimate has a fraction: the depth part's products would only add zeros)."""
        if self.depth and shared_only(features, self.n_shared, self.n_basis):
            return self.n_shared
        return self.n_basis

    def bias(self, features: np.ndarray) -> np.ndarray:
        used = self._used(features)
        return features[..., :used] @ self.weights[:used]

    def bias_with(self, features: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """bias() under other weights, or under each of a stack of them ((t, n, 2) → (t, m, 2))."""
        used = self._used(features)
        return np.ascontiguousarray(features[..., :used]) @ weights[..., :used, :]

    def touch_gains(self, features: np.ndarray) -> np.ndarray:
        """Per row of features, a candidate touch: how much one contact there would shrink
        the summed predictive variance (mm², both axes) of the bias at all rows, under the
        current posterior (active placement asks for the largest)."""
        shared = self._shared(features)
        return 2.0 * np.sum(shared**2, axis=0) / (np.diag(shared) + self.noise_var)

    def touch_covariance(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The predictive covariance of the bias at every row of features, (m, 1, m, 1), and
        one contact's noise (1, 1): each axis alike (the axes share the covariance), so a plan
        over the candidates is one plan for both."""
        shared = self._shared(features)
        count = len(shared)
        return shared.reshape(count, 1, count, 1), np.full((1, 1), self.noise_var)

    def _shared(self, features: np.ndarray) -> np.ndarray:
        """The predictive covariance of one axis of the bias between the rows of features."""
        used = self._used(features)
        phi = np.atleast_2d(features)[:, :used]
        return phi @ self.covariance[:used, :used] @ phi.T

    def learn(self, features: np.ndarray, error_mm: np.ndarray) -> None:
        """One posterior update from this orient's miss; a positive step cancels the error.
        (A tip estimate's basis is the layers alone: its spread reaches the depth part only
        through their covariance with it, none until a contact has had a fraction.)"""
        used = self._used(features)
        self._depth_reached = self._depth_reached or used > self.n_shared
        phi = features[:used]
        target = features[self.n_basis :] + phi @ self.weights[:used]
        miss = map_miss(target, error_mm, self.depth_mm, self.orient)
        self.updates += 1
        if miss is None:
            return
        reached = self.n_basis if self._depth_reached else self.n_shared
        pending = self._factors[:, : self._pending]
        spread = self._base[:reached, :used] @ phi
        if self._pending:
            spread -= pending[:reached] @ (pending[:used].T @ phi)
        innovation = float(phi @ spread[:used]) + self.noise_var
        self.weights[:reached] += np.outer(spread / innovation, miss)
        self._factors[:reached, self._pending] = spread / math.sqrt(innovation)
        self._factors[reached:, self._pending] = 0.0
        self._pending += 1
        if self.forgetting < 1.0:
            self._base /= self.forgetting
            self._factors[:, : self._pending] /= math.sqrt(self.forgetting)
        if self.drift_var.any():
            self._base[np.diag_indices(self.n_basis)] += self.drift_var
        if self._pending == FOLD_EVERY:
            self._fold()
        if self.updates % SYMMETRISE_EVERY == 0:
            self.covariance = 0.5 * (self.covariance + self.covariance.T)

    def fibre_centres(self) -> np.ndarray | None:
        """Each basis function's centre (a depth function's is its first-layer fibre's)."""
        centres = [layer.fibre_centres() for layer in self.layers]
        if self.depth:
            centres.append(
                None if centres[0] is None else np.tile(centres[0], (self.depth.bins, 1))
            )
        return None if any(c is None for c in centres) else np.concatenate(centres)

    def describe(self) -> str:
        change = (
            f"forgetting λ = {self.forgetting:g}"
            if self.forgetting < 1.0
            else f"drift {self.drift_mm:g} mm per contact"
        )
        depth = depth_clause(self.depth, "its first layer", float(self.prior_var[-1] ** 0.5))
        return (
            " + ".join(layer.describe() for layer in self.layers)
            + f"; Bayesian recursive least squares on the orient's map-space miss −J⁻¹e, "
            f"measurement noise {self.noise_mm:g} mm, {change}{depth}."
        )

    def state(self) -> dict:
        return posterior_state(self, BAYES_STATE_VERSION)

    def load_state(self, state: dict) -> None:
        """Restore the posterior and count, or raise LearnerStateError and change nothing (a
        version 1 state holds the layers alone: the depth part starts at its prior)."""
        if version_of(state) == 1:
            shared = np.arange(self.n_shared)
            self.weights, self.covariance, self.updates = older_posterior(
                self, state, 1, shared, shared, np.diag(self.prior_var)
            )
        else:
            self.weights, self.covariance, self.updates = posterior_from(
                self, state, BAYES_STATE_VERSION
            )
        self._depth_reached = bool(self.covariance[: self.n_shared, self.n_shared :].any())


# The learners with a fine layer take two depth curves, not three: as close to the ball at 60-100 %
# of the shaft over seeds 0-9 (bench/depth_orient.py: rbf 3.0 mm median with two, 3.4 with
# three; polar 3.1, 3.2), and each curve grows the covariance updated at every contact.
FINE_DEPTH_BINS = 2
# The options every learner of this family passes on to BayesianLearner.
_BAYES_OPTIONS = frozenset(("noise_mm", "drift_mm", "forgetting", "depth_prior_mm"))
_BAYES = Capabilities(posterior=True, needs_orient_depth=True)


def _coarse(params: MapParams, prior_mm: float) -> GaussianLayer:
    """The paper's grid and blur as a coarse layer: it learns the broad, shared correction fast."""
    return GaussianLayer.grid(params.extent_mm, params.grid, params.sigma_mm, prior_mm**2)


def _rbf(
    params: MapParams,
    beta: float,
    orient_depth_mm: float,
    orient: OrientModel = OrientModel.POINT,
    fine_per_side: int = 24,
    fine_sigma_fraction: float = 0.6,
    coarse_prior_mm: float = 20.0,
    fine_prior_mm: float = 10.0,
    depth_bins: int = FINE_DEPTH_BINS,
    **bayes: Any,
) -> BayesianLearner:
    """The paper's grid as a coarse layer plus a fine grid (fine_per_side = 0: the coarse alone)."""
    layers: list[Layer] = [_coarse(params, coarse_prior_mm)]
    if fine_per_side > 0:
        spacing = 2.0 * params.extent_mm / fine_per_side
        layers.append(
            GaussianLayer.grid(
                params.extent_mm, fine_per_side, fine_sigma_fraction * spacing, fine_prior_mm**2
            )
        )
    depth = code_of(depth_bins)
    return BayesianLearner("rbf", layers, orient_depth_mm, orient, depth=depth, **bayes)


def _polar(
    params: MapParams,
    beta: float,
    orient_depth_mm: float,
    orient: OrientModel = OrientModel.POINT,
    rings: int = 12,
    sectors: int = 32,
    ring_sigma_fraction: float = 0.55,
    sector_sigma_fraction: float = 0.5,
    coarse_prior_mm: float = 20.0,
    polar_prior_mm: float = 10.0,
    depth_bins: int = FINE_DEPTH_BINS,
    **bayes: Any,
) -> BayesianLearner:
    radii = np.linspace(params.extent_mm / 18.0, 0.95 * params.extent_mm, rings)
    spacing = float(radii[1] - radii[0]) if rings > 1 else params.extent_mm
    polar = PolarLayer(
        radii, sectors, ring_sigma_fraction * spacing, sector_sigma_fraction, polar_prior_mm**2
    )
    layers: list[Layer] = [_coarse(params, coarse_prior_mm), polar]
    depth = code_of(depth_bins)
    return BayesianLearner("polar", layers, orient_depth_mm, orient, depth=depth, **bayes)


def _affine(
    params: MapParams,
    beta: float,
    orient_depth_mm: float,
    orient: OrientModel = OrientModel.POINT,
    prior_mm: float = 30.0,
    forgetting: float = 0.99,
    depth_bins: int = DEFAULT_DEPTH_BINS,
    **bayes: Any,
) -> BayesianLearner:
    layer = AffineLayer(params.extent_mm / 2.0, prior_mm**2)
    depth = code_of(depth_bins)
    return BayesianLearner(
        "affine", [layer], orient_depth_mm, orient, forgetting=forgetting, depth=depth, **bayes
    )


POLAR = LearnerKind(
    "polar",
    "A non-uniform layout: fibres on rings × sectors, long along the radial whisk arcs and fine "
    "near the centre, over the paper's grid as a coarse layer",
    _polar,
    _BAYES,
    defaults={"drift_mm": 0.1},
    passed_on=_BAYES_OPTIONS,
)
RBF = LearnerKind(
    "rbf",
    "Overlapping Gaussian radial basis functions of the estimate, coarse and fine",
    _rbf,
    _BAYES,
    defaults={"drift_mm": 0.1},
    passed_on=_BAYES_OPTIONS,
)
AFFINE = LearnerKind(
    "affine",
    "The classical answer: one affine transform of the estimate",
    _affine,
    _BAYES,
    passed_on=_BAYES_OPTIONS,
)
