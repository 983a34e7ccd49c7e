"""Map calibrators beside the paper's filter, and the registry that builds any of them by name.

Every learner follows the `Learner` protocol of `bellabot.common.learner`: features of the map's
2D estimate, a bias z = features · weights added to the estimate before the orient, and learning
from the camera's orient error e = image centre − ball (mm at the fixed depth D).

Two families:

- **LMS on the paper's cells** ("paper", "nlms"): the step is −β e p, straight from the error.
- **Bayesian regression** ("rbf", "polar", "affine"): the camera error is first turned into the
  map-space miss of the orient, −J⁻¹e, with J = ∂e/∂target the Jacobian of the orient the rig
  really made (it pointed the camera at (target, D); the ball appeared at −e in the image, which
  fixes the ball's ray and so J). Off the optical axis the orient's gain falls (to ~0.45 for the
  outer circle), so the raw error understates the miss; this undoes that. The weights are then
  the posterior mean of a linear-Gaussian model fitted to those misses (recursive least squares,
  i.e. a Kalman filter on the weights): the step comes from the posterior covariance, so it is
  large where the map has seen little and small where it has averaged many contacts. β is not
  used by this family.

The learners never see the truth: only the estimate, their own orient target, the camera error
and the orient's fixed depth D, which is the map's own assumption.
"""

from __future__ import annotations

import base64
import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from bellabot.common.geometry import WhiskerArray, rotate
from bellabot.common.learner import (
    MAX_STATE_MM,
    STATE_FORMAT,
    AdaptiveFilter,
    Learner,
    LearnerStateError,
    check_header,
    restored_array,
    restored_count,
)
from bellabot.common.sensory_map import CoarseCoder, MapParams
from bellabot.common.world import OrientModel, orient_error, pointing_rotation

LEARNER_NAMES: tuple[str, ...] = ("paper", "polar", "rbf", "nlms", "affine", "geometry")
DEFAULT_LEARNER = "paper"
# The learners whose step is the learning rate β (the others size it from a posterior).
LMS_LEARNERS = frozenset(("paper", "nlms"))
BAYES_STATE_VERSION = 1
GEOMETRY_STATE_VERSION = 1
NLMS_STATE_VERSION = 1

_ERF = np.frompyfunc(math.erf, 1, 1)
# Finite-difference step for the orient's Jacobian (mm in the map; the orient is smooth).
_JACOBIAN_STEP_MM = 0.5
# Rank-one updates let rounding make the covariance drift from symmetric over long runs.
_SYMMETRISE_EVERY = 100
# Geometry learner: how many contacts' worth its starting measurement noise weighs, the most
# one contact may add to it (a miss beyond 3σ per axis counts as 3σ, so a gross first miss
# cannot swamp it), and the bounds that keep the learned noise variance sane (mm²).
_NOISE_PRIOR_CONTACTS = 10
_NOISE_CAP = 9.0
_NOISE_VAR_BOUNDS = (1.0, 30.0**2)


class UnknownLearnerError(ValueError):
    """A learner name (or option) the registry does not know."""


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


def map_miss(
    target_xy: np.ndarray, error_mm: np.ndarray, depth_mm: float, orient: OrientModel
) -> np.ndarray | None:
    """How far the orient target should have moved to cancel the error: −J⁻¹e, or None if the
    error says nothing usable (the ball's ray points behind the head).

    Pointing: the camera looked at (target, D) and saw the ball at −e (mm at D), so the ball lies
    on the ray R(target)·(−e, D); J = ∂e/∂target is taken by differences with the ball on that
    ray. Linearising (rather than moving the target onto the ray) keeps the average over many
    contacts where the camera's error averages to zero, which stays nearer the tip when contacts
    land far down the shaft. The step never exceeds the move onto the ray, which bounds it where
    J is nearly singular (far off the optical axis). Translating: e is already the miss, negated.
    """
    error_mm = np.asarray(error_mm, dtype=float)
    if orient is OrientModel.TRANSLATE:
        return -error_mm
    ray = pointing_rotation(target_xy, depth_mm) @ np.array([-error_mm[0], -error_mm[1], depth_mm])
    if ray[2] <= 0.0:
        return None
    onto_ray = depth_mm * ray[:2] / ray[2] - target_xy
    jacobian = np.empty((2, 2))
    for axis in range(2):
        nudged = np.array(target_xy, dtype=float)
        nudged[axis] += _JACOBIAN_STEP_MM
        jacobian[:, axis] = (orient_error(nudged, depth_mm, ray) - error_mm) / _JACOBIAN_STEP_MM
    linear = -np.linalg.lstsq(jacobian, error_mm, rcond=None)[0]
    limit = float(np.linalg.norm(onto_ray))
    length = float(np.linalg.norm(linear))
    return linear if length <= limit else linear * (limit / length)


def _pack(array: np.ndarray) -> dict:
    return {
        "shape": list(array.shape),
        "float64": base64.b64encode(np.ascontiguousarray(array, dtype="<f8").tobytes()).decode(),
    }


def _unpack(packed: Any, field: str) -> np.ndarray:
    try:
        raw = base64.b64decode(packed["float64"], validate=True)
        return np.frombuffer(raw, dtype="<f8").reshape(packed["shape"]).copy()
    except (KeyError, TypeError, ValueError) as exc:
        raise LearnerStateError(f"{field}: unreadable ({exc})") from None


def _posterior_state(
    learner: BayesianLearner | GeometryLearner, version: int, **extra: Any
) -> dict:
    """A learner's weights with the covariance of their posterior (and its own extra fields)."""
    return {
        "format": STATE_FORMAT,
        "version": version,
        "learner": learner.name,
        "updates": learner.updates,
        **extra,
        "weights": learner.weights.tolist(),
        "covariance": _pack(learner.covariance),
    }


def _covariance_from(state: dict, shape: tuple[int, ...]) -> np.ndarray:
    """The posterior covariance (mm²): of this shape, finite, within MAX_STATE_MM², and no
    variance negative (the gain would then step away from the miss)."""
    covariance = restored_array(
        _unpack(state.get("covariance"), "covariance"), shape, "covariance", MAX_STATE_MM**2
    )
    if np.any(np.diag(covariance) < 0.0):
        raise LearnerStateError("covariance: a negative variance on its diagonal")
    return covariance


class NlmsFilter:
    """Normalised LMS on the paper's cells: the fibres are the Gaussian's raw mass per cell (not
    unit-normalised) and the step is β/(ε + |p|²), so the fraction β of the error is corrected at
    the contact's own spot whatever the input's power (it falls near the map's edge)."""

    name = "nlms"

    def __init__(self, coder: CoarseCoder, beta: float, epsilon: float = 1e-6) -> None:
        if not 0.0 <= beta < 2.0:
            raise ValueError("beta must be in [0, 2) for normalised LMS to stay stable")
        self.coder = coder
        self.beta = beta
        self.epsilon = epsilon
        self.weights = np.zeros((coder.n_fibres, 2))
        self.updates = 0

    def _masses(self, xy: np.ndarray) -> np.ndarray:
        scale = self.coder.sigma_mm * math.sqrt(2.0)
        mass_x = np.diff(_ERF((self.coder.x_edges[None, :] - xy[:, :1]) / scale).astype(float))
        mass_y = np.diff(_ERF((self.coder.y_edges[None, :] - xy[:, 1:]) / scale).astype(float))
        return (mass_y[:, :, None] * 0.5 * mass_x[:, None, :] * 0.5).reshape(len(xy), -1)

    def features(
        self,
        xy: np.ndarray,
        whisker: np.ndarray | int | None = None,
        angle_deg: np.ndarray | float | None = None,
    ) -> np.ndarray:
        xy = np.asarray(xy, dtype=float)
        return self._masses(xy[None, :])[0] if xy.ndim == 1 else self._masses(xy)

    def bias(self, features: np.ndarray) -> np.ndarray:
        return features @ self.weights

    def learn(self, features: np.ndarray, error_mm: np.ndarray) -> None:
        """Δw = −β e p / (ε + |p|²): the paper's rule with the step normalised by input power."""
        step = self.beta / (self.epsilon + float(features @ features))
        self.weights -= step * np.outer(features, error_mm)
        self.updates += 1

    def reset(self) -> None:
        self.weights[:] = 0.0
        self.updates = 0

    def fibre_centres(self) -> np.ndarray:
        return self.coder.cell_centres()

    def state(self) -> dict:
        return {
            "format": STATE_FORMAT,
            "version": NLMS_STATE_VERSION,
            "learner": self.name,
            "beta": self.beta,
            "updates": self.updates,
            "weights": self.weights.tolist(),
        }

    def load_state(self, state: dict) -> None:
        """Restore weights and count, or raise LearnerStateError and change nothing."""
        check_header(state, self.name, NLMS_STATE_VERSION)
        weights = restored_array(state.get("weights"), self.weights.shape, "weights", MAX_STATE_MM)
        updates = restored_count(state, "updates")
        self.weights, self.updates = weights, updates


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
    ) -> np.ndarray:
        xy = np.asarray(xy, dtype=float)
        rows = xy[None, :] if xy.ndim == 1 else xy
        encoded = np.concatenate([layer.encode(rows) for layer in self.layers] + [rows], axis=1)
        return encoded[0] if xy.ndim == 1 else encoded

    def bias(self, features: np.ndarray) -> np.ndarray:
        return features[..., : self.n_basis] @ self.weights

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
        if self.updates % _SYMMETRISE_EVERY == 0:
            self.covariance = 0.5 * (self.covariance + self.covariance.T)

    def fibre_centres(self) -> np.ndarray | None:
        centres = [layer.fibre_centres() for layer in self.layers]
        return None if any(c is None for c in centres) else np.concatenate(centres)

    def state(self) -> dict:
        return _posterior_state(self, BAYES_STATE_VERSION)

    def load_state(self, state: dict) -> None:
        """Restore the posterior and count, or raise LearnerStateError and change nothing."""
        check_header(state, self.name, BAYES_STATE_VERSION)
        weights = restored_array(state.get("weights"), self.weights.shape, "weights", MAX_STATE_MM)
        covariance = _covariance_from(state, self.covariance.shape)
        updates = restored_count(state, "updates")
        self.weights, self.covariance, self.updates = weights, covariance, updates


class GeometryLearner:
    """Re-identifies the geometry the map believes in: per whisker, an in-plane offset of its
    base and the bend of its shaft, fitted to the orient's misses by an extended Kalman filter.

    The map's estimate is the (x, y) of the tip of a straight whisker on its assumed base. This
    learner predicts the orient target as the ideal map point of its corrected tip instead,
    D·(x, y)/z when pointing (so even before any contact it undoes the difference between the
    tip's (x, y) and the point a camera looking at depth D must aim at), and the bias is that
    target minus the estimate. Per whisker w the parameters are the base offset δb (x, y; depth
    is machined) and the bend (u, v) of the tip ⊥ its rest direction, which whisks with the
    shaft: tip(a) = base + δb + R(a)·(L·rest + u·e1 + v·e2).

    The prior couples the base offsets of all whiskers through the errors a whole head plate is
    mounted with (a shift, a rotation, a scale and a radial offset of every base), so one
    whisker's contact teaches the others; each whisker keeps an offset and a bend of its own.

    A replaced or knocked whisker shows as an orient miss its posterior finds improbable
    (Mahalanobis d² above `surprise`, χ² with 2 degrees of freedom): the learner then forgets
    that whisker's bend (back to the prior) before learning from the contact, so one touch
    re-fits the new shaft. The measurement noise that scales the test is learned from the misses,
    so a rig with more scatter raises the bar instead of raising false alarms.

    The weights are (2 · whiskers, 2): rows 2w and 2w + 1 hold whisker w's δb and (u, v).
    """

    name = "geometry"

    def __init__(
        self,
        assumed: WhiskerArray,
        orient: OrientModel = OrientModel.POINT,
        head_prior_mm: float = 30.0,
        base_prior_mm: float = 20.0,
        bend_prior_mm: float = 15.0,
        noise_mm: float = 3.0,
        drift_mm: float = 0.1,
        surprise: float | None = 16.0,
        noise_memory: int = 100,
    ) -> None:
        for label, value in (
            ("head_prior_mm", head_prior_mm),
            ("base_prior_mm", base_prior_mm),
            ("bend_prior_mm", bend_prior_mm),
            ("noise_mm", noise_mm),
        ):
            if value <= 0:
                raise ValueError(f"{label} must be positive")
        if drift_mm < 0:
            raise ValueError("drift_mm must not be negative")
        if surprise is not None and surprise <= 0:
            raise ValueError("surprise must be positive (or None: never forget)")
        if noise_memory < 0:
            raise ValueError("noise_memory must not be negative (0: keep noise_mm)")
        first = np.cross(assumed.axes, assumed.rests)
        norms = np.linalg.norm(first, axis=1, keepdims=True)
        if np.any(norms < 1e-6):
            raise ValueError("a whisker whisks about its own shaft: its bend has no plane")
        self.bend_axes = np.stack([first / norms, np.cross(assumed.rests, first / norms)], axis=2)
        self.assumed = assumed
        self.orient = orient
        self.head_prior_mm = head_prior_mm
        self.base_prior_mm = base_prior_mm
        self.bend_prior_mm = bend_prior_mm
        self.noise_mm = noise_mm
        self.drift_mm = drift_mm
        self.depth_mm = assumed.orient_depth_mm
        self.count = assumed.count
        self.noise_memory = noise_memory
        self.drift_var = drift_mm**2
        self.bend_var = bend_prior_mm**2
        self.surprise = surprise
        self.bend_rows = self._bend_rows()
        self.prior = self._prior(head_prior_mm**2, base_prior_mm**2)
        self.reset()

    def _prior(self, head_var: float, base_var: float) -> np.ndarray:
        bases = self.assumed.bases[:, :2]
        radius = np.linalg.norm(bases, axis=1, keepdims=True)
        scale = float(radius.mean()) or 1.0
        modes = [
            np.tile([1.0, 0.0], (self.count, 1)),
            np.tile([0.0, 1.0], (self.count, 1)),
            np.column_stack([-bases[:, 1], bases[:, 0]]) / scale,
            bases / scale,
            np.divide(bases, radius, out=np.zeros_like(bases), where=radius > 1e-9),
        ]
        base_rows = (4 * np.arange(self.count)[:, None] + np.arange(2)[None, :]).ravel()
        prior = np.zeros((4 * self.count, 4 * self.count))
        for mode in modes:
            flat = mode.ravel()
            prior[np.ix_(base_rows, base_rows)] += head_var * np.outer(flat, flat)
        prior[base_rows, base_rows] += base_var
        prior[self.bend_rows, self.bend_rows] = self.bend_var
        return prior

    def _bend_rows(self, whisker: int | None = None) -> np.ndarray:
        whiskers = np.arange(self.count) if whisker is None else np.array([whisker])
        return (4 * whiskers[:, None] + 2 + np.arange(2)[None, :]).ravel()

    def reset(self) -> None:
        self.weights = np.zeros((2 * self.count, 2))
        self.covariance = self.prior.copy()
        self.noise_var = self.noise_mm**2
        self.updates = 0
        self.forgotten = 0

    def features(
        self,
        xy: np.ndarray,
        whisker: np.ndarray | int | None = None,
        angle_deg: np.ndarray | float | None = None,
    ) -> np.ndarray:
        """(whisker, whisk angle, x, y) per estimate: the bias is a function of all four."""
        if whisker is None or angle_deg is None:
            raise ValueError(
                "the geometry learner needs the whisker and whisk angle of each estimate"
            )
        xy = np.asarray(xy, dtype=float)
        rows = xy[None, :] if xy.ndim == 1 else xy
        whiskers = np.broadcast_to(np.asarray(whisker, dtype=float), (len(rows),))
        angles = np.broadcast_to(np.asarray(angle_deg, dtype=float), (len(rows),))
        if np.any((whiskers < 0) | (whiskers >= self.count) | (whiskers != np.round(whiskers))):
            raise ValueError(f"whisker index out of range: the array has {self.count} whiskers")
        encoded = np.column_stack([whiskers, angles, rows])
        return encoded[0] if xy.ndim == 1 else encoded

    def _tips(self, index: np.ndarray, angle_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Corrected tips (m, 3), and ∂tip/∂(bend u, v) (m, 3, 2), under the current weights."""
        theta = self.weights.reshape(self.count, 4)[index]
        radians = np.radians(angle_deg)
        axes = self.assumed.axes[index]
        bend_axes = self.bend_axes[index]
        straight = self.assumed.lengths[index][:, None] * self.assumed.rests[index]
        bend = np.einsum("mij,mj->mi", bend_axes, theta[:, 2:])
        tips = self.assumed.bases[index] + rotate(straight + bend, axes, radians)
        tips[:, :2] += theta[:, :2]
        turned = np.stack([rotate(bend_axes[:, :, k], axes, radians) for k in range(2)], axis=2)
        return tips, turned

    def _targets(self, tips: np.ndarray) -> np.ndarray:
        if self.orient is OrientModel.TRANSLATE:
            return tips[:, :2].copy()
        return self.depth_mm * tips[:, :2] / tips[:, 2:3]

    def bias(self, features: np.ndarray) -> np.ndarray:
        rows = features[None, :] if features.ndim == 1 else features
        tips, _ = self._tips(rows[:, 0].astype(int), rows[:, 1])
        bias = self._targets(tips) - rows[:, 2:4]
        return bias[0] if features.ndim == 1 else bias

    def _projection(self, tip: np.ndarray) -> np.ndarray:
        """∂target/∂tip: (2, 3)."""
        if self.orient is OrientModel.TRANSLATE:
            return np.eye(3)[:2]
        x, y, z = tip
        return (self.depth_mm / z) * np.array([[1.0, 0.0, -x / z], [0.0, 1.0, -y / z]])

    def learn(self, features: np.ndarray, error_mm: np.ndarray) -> None:
        """One EKF update from this orient's miss (after forgetting the bend, if surprised)."""
        whisker = int(features[0])
        tips, turned = self._tips(np.array([whisker]), np.array([features[1]]))
        target = self._targets(tips)[0]
        miss = map_miss(target, error_mm, self.depth_mm, self.orient)
        self.updates += 1
        self.covariance[self.bend_rows, self.bend_rows] += self.drift_var
        if miss is None:
            return
        rows = np.arange(4 * whisker, 4 * whisker + 4)
        projection = self._projection(tips[0])
        observation = np.hstack([projection[:, :2], projection @ turned[0]])
        spread, innovation = self._spread(rows, observation)
        distance = float(miss @ np.linalg.solve(innovation, miss))
        self._track_noise(miss)
        if self.surprise is not None and distance > self.surprise:
            self._forget(whisker)
            spread, innovation = self._spread(rows, observation)
        gain = np.linalg.solve(innovation, spread.T).T
        self.weights += (gain @ miss).reshape(self.weights.shape)
        self.covariance -= gain @ spread.T
        if self.updates % _SYMMETRISE_EVERY == 0:
            self.covariance = 0.5 * (self.covariance + self.covariance.T)

    def _spread(self, rows: np.ndarray, observation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        spread = self.covariance[:, rows] @ observation.T
        return spread, observation @ spread[rows] + self.noise_var * np.eye(2)

    def _track_noise(self, miss: np.ndarray) -> None:
        """Learn the scatter of the misses (per axis, over the last `noise_memory` contacts),
        each miss capped at 3σ of the noise so far, so that neither a replaced whisker nor the
        gross misses of the first contacts inflate it.

        The mean square of the misses themselves, the model's own uncertainty included: a
        conservative noise (subtracting the predicted part, as adaptive Kalman filters do,
        let it fall below the misfit the model cannot express, and false alarms followed)."""
        if self.noise_memory <= 0:
            return
        squared = min(float(miss @ miss) / 2.0, _NOISE_CAP * self.noise_var)
        rate = max(1.0 / (self.updates + _NOISE_PRIOR_CONTACTS), 1.0 / self.noise_memory)
        estimate = (1.0 - rate) * self.noise_var + rate * squared
        self.noise_var = float(np.clip(estimate, *_NOISE_VAR_BOUNDS))

    def whisker_replaced(self, whisker: int) -> None:
        """Told that whisker (0-based) has a new shaft: forget its bend now, so that its next
        touch re-fits it whatever that touch's miss looks like."""
        if not 0 <= whisker < self.count:
            raise ValueError(f"whisker index out of range: the array has {self.count} whiskers")
        self._forget(whisker)

    def _forget(self, whisker: int) -> None:
        """The whisker's shaft is new: its bend back to the prior, uncorrelated with the rest."""
        rows = self._bend_rows(whisker)
        self.covariance[rows, :] = 0.0
        self.covariance[:, rows] = 0.0
        self.covariance[rows, rows] = self.bend_var
        self.forgotten += 1

    def fibre_centres(self) -> None:
        """Its weights are each whisker's geometry: they have no place on the map."""
        return None

    def state(self) -> dict:
        return _posterior_state(
            self, GEOMETRY_STATE_VERSION, forgotten=self.forgotten, noise_var=self.noise_var
        )

    def load_state(self, state: dict) -> None:
        """Restore the posterior, counts and noise, or raise LearnerStateError and change
        nothing."""
        check_header(state, self.name, GEOMETRY_STATE_VERSION)
        weights = restored_array(state.get("weights"), self.weights.shape, "weights", MAX_STATE_MM)
        covariance = _covariance_from(state, self.covariance.shape)
        updates = restored_count(state, "updates")
        forgotten = restored_count(state, "forgotten")
        noise_var = self._noise_var_from(state)
        self.weights, self.covariance, self.noise_var = weights, covariance, noise_var
        self.updates, self.forgotten = updates, forgotten

    def _noise_var_from(self, state: dict) -> float:
        """The learned noise variance (absent: the starting one), within the bounds learning
        keeps it in (widened to the starting one, which `noise_memory` = 0 keeps)."""
        start = self.noise_mm**2
        low, high = min(_NOISE_VAR_BOUNDS[0], start), max(_NOISE_VAR_BOUNDS[1], start)
        value = state.get("noise_var", start)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise LearnerStateError("noise_var: not a number")
        if not low <= value <= high:
            raise LearnerStateError(f"noise_var: {value:g} outside [{low:g}, {high:g}] mm²")
        return float(value)


def _paper(params: MapParams, beta: float) -> AdaptiveFilter:
    return AdaptiveFilter(CoarseCoder.uniform(params), beta)


def _nlms(params: MapParams, beta: float, epsilon: float = 1e-6) -> NlmsFilter:
    return NlmsFilter(CoarseCoder.uniform(params), beta, epsilon)


def _coarse(params: MapParams, prior_mm: float) -> GaussianLayer:
    """The paper's grid and blur as a coarse layer: it learns the broad, shared correction fast."""
    return GaussianLayer.grid(params.extent_mm, params.grid, params.sigma_mm, prior_mm**2)


def _rbf(
    params: MapParams,
    depth_mm: float,
    orient: OrientModel = OrientModel.POINT,
    fine_per_side: int = 24,
    fine_sigma_fraction: float = 0.6,
    coarse_prior_mm: float = 20.0,
    fine_prior_mm: float = 10.0,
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
    return BayesianLearner("rbf", layers, depth_mm, orient, **bayes)


def _polar(
    params: MapParams,
    depth_mm: float,
    orient: OrientModel = OrientModel.POINT,
    rings: int = 12,
    sectors: int = 32,
    ring_sigma_fraction: float = 0.55,
    sector_sigma_fraction: float = 0.5,
    coarse_prior_mm: float = 20.0,
    polar_prior_mm: float = 10.0,
    **bayes: Any,
) -> BayesianLearner:
    radii = np.linspace(params.extent_mm / 18.0, 0.95 * params.extent_mm, rings)
    spacing = float(radii[1] - radii[0]) if rings > 1 else params.extent_mm
    polar = PolarLayer(
        radii, sectors, ring_sigma_fraction * spacing, sector_sigma_fraction, polar_prior_mm**2
    )
    layers: list[Layer] = [_coarse(params, coarse_prior_mm), polar]
    return BayesianLearner("polar", layers, depth_mm, orient, **bayes)


def _affine(
    params: MapParams,
    depth_mm: float,
    orient: OrientModel = OrientModel.POINT,
    prior_mm: float = 30.0,
    forgetting: float = 0.99,
    **bayes: Any,
) -> BayesianLearner:
    layer = AffineLayer(params.extent_mm / 2.0, prior_mm**2)
    return BayesianLearner("affine", [layer], depth_mm, orient, forgetting=forgetting, **bayes)


def _geometry(
    params: MapParams, beta: float, assumed: WhiskerArray | None = None, **tuning: Any
) -> GeometryLearner:
    """The learner's own defaults apply: its options are its constructor's (`learner_options`)."""
    if assumed is None:
        raise ValueError("learner 'geometry' needs the geometry the map believes in (assumed)")
    return GeometryLearner(assumed, **tuning)


_BAYES_DEFAULTS: dict[str, dict[str, Any]] = {
    "rbf": {"drift_mm": 0.1},
    "polar": {"drift_mm": 0.1},
    "affine": {},
}
_BAYES_OPTIONS = frozenset(("noise_mm", "drift_mm", "forgetting"))
# Every learner accepts these, so a caller may pass the same options whatever the name.
_SHARED_OPTIONS = frozenset(("orient_depth_mm", "orient", "assumed"))

_BUILDERS: dict[str, Callable[..., Learner]] = {
    "paper": _paper,
    "polar": _polar,
    "rbf": _rbf,
    "nlms": _nlms,
    "affine": _affine,
    "geometry": _geometry,
}


def learner_options(name: str) -> frozenset[str]:
    """The options `make_learner(name, ...)` accepts."""
    if name not in _BUILDERS:
        raise UnknownLearnerError(
            f"unknown learner {name!r}; expected one of {', '.join(LEARNER_NAMES)}"
        )
    own = set(inspect.signature(_BUILDERS[name]).parameters) - {"params", "beta", "bayes", "tuning"}
    if name == "geometry":
        extra = frozenset(inspect.signature(GeometryLearner).parameters)
    else:
        extra = _BAYES_OPTIONS if name in _BAYES_DEFAULTS else frozenset()
    return frozenset(own | extra | _SHARED_OPTIONS)


def make_learner(name: str, map_params: MapParams, beta: float, **options: Any) -> Learner:
    """Build a learner by name (one of LEARNER_NAMES).

    β is the LMS learning rate of "paper" and "nlms"; the Bayesian learners ("rbf", "polar",
    "affine") size their steps from their posterior instead and need `orient_depth_mm` (the
    orient's fixed depth D of the whisker array) and optionally `orient` (OrientModel); the LMS
    learners accept and ignore both. "geometry" needs `assumed`, the WhiskerArray the map
    believes in (every learner accepts it; only this one uses it). Other options tune one
    learner (see `learner_options`).
    """
    unknown = sorted(set(options) - learner_options(name))
    if unknown:
        raise UnknownLearnerError(f"learner {name!r} takes no option {unknown[0]!r}")
    if not 0.0 <= beta < 2.0:
        raise ValueError("beta must be in [0, 2)")
    depth = options.pop("orient_depth_mm", None)
    if name == "geometry":
        return _BUILDERS[name](map_params, beta, **options)
    options.pop("assumed", None)
    if name not in _BAYES_DEFAULTS:
        options.pop("orient", None)
        return _BUILDERS[name](map_params, beta, **options)
    if depth is None:
        raise ValueError(f"learner {name!r} needs orient_depth_mm (the orient's fixed depth)")
    return _BUILDERS[name](map_params, float(depth), **{**_BAYES_DEFAULTS[name], **options})
