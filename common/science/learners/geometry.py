"""The geometry learner ("geometry"): no correction field at all, but the few numbers of the
head the map got wrong, re-identified per whisker (an in-plane base offset and a shaft bend) by an
extended Kalman filter on the orient's map-space miss, the head plate's shared mounting errors
coupling the bases in its prior; a whisker whose miss is improbable is forgotten and re-fitted.
On top of that geometry, per whisker, a small residual over depth along the shaft and whisk
angle takes up what a real head has and the model has not (turned axes, lengths off nominal, a
base's depth, a curvature that is not quadratic)."""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from bellabot.common.science.geometry import WhiskerArray, rotate
from bellabot.common.science.learners.base import (
    SYMMETRISE_EVERY,
    Capabilities,
    Ids,
    LearnerStateError,
    Values,
    older_posterior,
    posterior_from,
    posterior_state,
    restored_count,
    version_of,
)
from bellabot.common.science.learners.registry import LearnerKind
from bellabot.common.science.pointing import OrientModel, Vec3, map_miss
from bellabot.common.science.sensory_map import MapParams

# 2: each whisker gained its residual (version 1's, the geometry alone, still load).
GEOMETRY_STATE_VERSION = 2
# The residual's terms per whisker, in d, the depth from the tip ((1 − fraction) /
# RESIDUAL_DEPTH: 1 at 60 % of the shaft), and â, the whisk angle over the whisk range: d, â·d,
# d². Each vanishes at the tip, where the base offset and the bend already shape each whisker's
# arc (terms of the angle alone traded off against the bend there and slowed its fit).
RESIDUAL_TERMS = 3
RESIDUAL_DEPTH = 0.4
# How many contacts' worth its starting measurement noise weighs, the most one contact may add
# to it (a miss beyond 3σ per axis counts as 3σ, so a gross first miss cannot swamp it), and the
# bounds that keep the learned noise variance sane (mm²).
_NOISE_PRIOR_CONTACTS = 10
_NOISE_CAP = 9.0
_NOISE_VAR_BOUNDS = (1.0, 30.0**2)


def _inverse_2x2(matrix: np.ndarray) -> np.ndarray:
    """The inverse of a 2 × 2 matrix in closed form (an innovation covariance, positive definite
    by its measurement noise): np.linalg.solve's LAPACK call costs more than the arithmetic."""
    (a, b), (c, d) = matrix.tolist()
    det = a * d - b * c
    return np.array([[d / det, -b / det], [-c / det, a / det]])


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

    The model is wrong on a real head (its axes turned, its lengths off nominal, its bases off
    in depth, its shafts curved otherwise than quadratically), so each whisker also has a
    residual r(a, f) = Σ ψₖ(a, f) cₖ added to the target, linear in a few smooth terms of
    depth along the shaft and whisk angle that vanish at the tip (RESIDUAL_TERMS), its prior
    small (`residual_prior_mm`) so that the geometry explains what it can first;
    residual_prior_mm = 0: none. Tip estimates (no fraction) never move it.

    The weights are ((2 + K) · whiskers, 2), K = RESIDUAL_TERMS (0 without a residual): rows 2w
    and 2w + 1 hold whisker w's δb and (u, v), rows 2·whiskers + K·w + k its residual's
    coefficient cₖ. The covariance is over the weights flattened: the geometry's first, so
    that while no contact has reached the residuals a tip contact updates that block alone.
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
        residual_prior_mm: float = 3.0,
    ) -> None:
        if residual_prior_mm < 0:
            raise ValueError("residual_prior_mm must not be negative (0: no residual)")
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
        # The same, per whisker as plain floats, for the one whisker of a contact.
        self._axes = [tuple(row) for row in assumed.axes.tolist()]
        self._rests = [tuple(row) for row in assumed.rests.tolist()]
        self._bases = [tuple(row) for row in assumed.bases.tolist()]
        self._lengths = assumed.lengths.tolist()
        self._bend_axes = self.bend_axes.tolist()
        self.assumed = assumed
        self.orient = orient
        self.head_prior_mm = head_prior_mm
        self.base_prior_mm = base_prior_mm
        self.bend_prior_mm = bend_prior_mm
        self.noise_mm = noise_mm
        self.drift_mm = drift_mm
        self.depth_mm = assumed.orient_depth_mm
        self.count = assumed.count
        self.residual_prior_mm = residual_prior_mm
        self.residual_terms = RESIDUAL_TERMS if residual_prior_mm > 0 else 0
        # Parameters of the geometry (δb and bend per whisker), then of the residuals (K
        # coefficients of x and y per whisker), and each whisker's own of both.
        self.n_geometry = 4 * self.count
        per_residual = 2 * self.residual_terms
        self.per_whisker = 4 + per_residual
        self._parameters = [
            np.concatenate(
                [
                    np.arange(4 * w, 4 * w + 4),
                    self.n_geometry + np.arange(per_residual * w, per_residual * (w + 1)),
                ]
            )
            for w in range(self.count)
        ]
        self._angle_scale = 1.0 / assumed.whisk_range_deg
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
        size = self.per_whisker * self.count
        base_rows = (4 * np.arange(self.count)[:, None] + np.arange(2)[None, :]).ravel()
        prior = np.zeros((size, size))
        for mode in modes:
            flat = mode.ravel()
            prior[np.ix_(base_rows, base_rows)] += head_var * np.outer(flat, flat)
        prior[base_rows, base_rows] += base_var
        prior[self.bend_rows, self.bend_rows] = self.bend_var
        residual = np.arange(self.n_geometry, size)
        prior[residual, residual] = self.residual_prior_mm**2
        return prior

    def _bend_rows(self, whisker: int | None = None) -> np.ndarray:
        whiskers = np.arange(self.count) if whisker is None else np.array([whisker])
        return (4 * whiskers[:, None] + 2 + np.arange(2)[None, :]).ravel()

    def reset(self) -> None:
        self.weights = np.zeros((self.per_whisker // 2 * self.count, 2))
        self.covariance = self.prior.copy()
        # Whether any contact has reached the residuals (before one, they are uncorrelated
        # with the geometry and a tip contact, which cannot reach them, leaves them alone).
        self._residual_reached = False
        self.noise_var = self.noise_mm**2
        self.updates = 0
        self.forgotten = 0

    def features(
        self, xy: np.ndarray, whisker: Ids = None, angle_deg: Values = None, fraction: Values = None
    ) -> np.ndarray:
        """(whisker, whisk angle, x, y, fraction) per estimate: the bias is a function of all
        five (the fraction along the shaft where the contact was estimated; 1, the tip, when
        not given)."""
        if whisker is None or angle_deg is None:
            raise ValueError(
                "the geometry learner needs the whisker and whisk angle of each estimate"
            )
        xy = np.asarray(xy, dtype=float)
        out_of_range = f"whisker index out of range: the array has {self.count} whiskers"
        off_shaft = "fraction along the shaft must be in (0, 1]"
        if xy.ndim == 1 and np.ndim(whisker) == 0 and np.ndim(angle_deg) == 0:
            # One estimate (one per contact): plain floats, the same checks.
            index = float(whisker)
            if not (0 <= index < self.count and index == round(index)):
                raise ValueError(out_of_range)
            along = 1.0 if fraction is None else float(fraction)
            if not 0.0 < along <= 1.0:
                raise ValueError(off_shaft)
            return np.array([index, float(angle_deg), float(xy[0]), float(xy[1]), along])
        rows = xy[None, :] if xy.ndim == 1 else xy
        whiskers = np.broadcast_to(np.asarray(whisker, dtype=float), (len(rows),))
        angles = np.broadcast_to(np.asarray(angle_deg, dtype=float), (len(rows),))
        if np.any((whiskers < 0) | (whiskers >= self.count) | (whiskers != np.round(whiskers))):
            raise ValueError(out_of_range)
        along = np.broadcast_to(
            np.asarray(1.0 if fraction is None else fraction, dtype=float), (len(rows),)
        )
        if not np.all((along > 0.0) & (along <= 1.0)):
            raise ValueError(off_shaft)
        encoded = np.column_stack([whiskers, angles, rows, along])
        return encoded[0] if xy.ndim == 1 else encoded

    def _whisked(self, whisker: int, angle_deg: float) -> Callable[[Vec3], Vec3]:
        """Rodrigues rotation of one whisker's whisk by angle_deg (as `rotate`), for plain-float
        3-vectors: one contact's geometry is a few dozen numbers, where NumPy's per-call cost
        outweighs the arithmetic many times over."""
        ax, ay, az = self._axes[whisker]
        cos, sin = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))

        def whisked(vector: Vec3) -> Vec3:
            vx, vy, vz = vector
            along = (ax * vx + ay * vy + az * vz) * (1.0 - cos)
            return (
                vx * cos + (ay * vz - az * vy) * sin + ax * along,
                vy * cos + (az * vx - ax * vz) * sin + ay * along,
                vz * cos + (ax * vy - ay * vx) * sin + az * along,
            )

        return whisked

    def _tip(
        self, whisker: int, angle_deg: float, fraction: float = 1.0
    ) -> tuple[Vec3, Callable[[Vec3], Vec3]]:
        """One whisker's corrected shaft point at `fraction` (1: the tip) under the current
        weights (as `_corrected_tips`), and the whisk that carries its shaft. The bend grows
        with the square of the fraction, as the real shaft's (geometry.shaft_point)."""
        dbx, dby, u, v = self.weights[: 2 * self.count].reshape(self.count, 4)[whisker].tolist()
        whisked = self._whisked(whisker, angle_deg)
        reach = fraction * self._lengths[whisker]
        curl = fraction * fraction
        (e1x, e2x), (e1y, e2y), (e1z, e2z) = self._bend_axes[whisker]
        rx, ry, rz = self._rests[whisker]
        shaft = (
            reach * rx + curl * (e1x * u + e2x * v),
            reach * ry + curl * (e1y * u + e2y * v),
            reach * rz + curl * (e1z * u + e2z * v),
        )
        bx, by, bz = self._bases[whisker]
        tx, ty, tz = whisked(shaft)
        return ((bx + tx) + dbx, (by + ty) + dby, bz + tz), whisked

    def _tip_and_turned(
        self, whisker: int, angle_deg: float, fraction: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """One whisker's corrected shaft point at `fraction` (3,), and ∂point/∂(bend u, v)
        (3, 2), under the current weights."""
        tip, whisked = self._tip(whisker, angle_deg, fraction)
        (e1x, e2x), (e1y, e2y), (e1z, e2z) = self._bend_axes[whisker]
        turned = (whisked((e1x, e1y, e1z)), whisked((e2x, e2y, e2z)))
        return np.array(tip), fraction * fraction * np.array(turned).T

    def _observed(
        self, whisker: int, angle_deg: float, fraction: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """The corrected shaft point at `fraction` (3,), and ∂target/∂(δb, bend, residual)
        (2, 4 + 2K): how the orient target there moves with the whisker's parameters."""
        tip, turned = self._tip_and_turned(whisker, angle_deg, fraction)
        projection = self._projection(tip)
        if not self.residual_terms:
            return tip, np.hstack([projection[:, :2], projection @ turned])
        observation = np.zeros((2, self.per_whisker))
        observation[:, :2] = projection[:, :2]
        observation[:, 2:4] = projection @ turned
        # Each coefficient moves the target by its term, in its own axis.
        terms = self._residual_terms(angle_deg, fraction)
        observation[0, 4::2] = terms
        observation[1, 5::2] = terms
        return tip, observation

    def _residual_terms(
        self, angle_deg: np.ndarray | float, fraction: np.ndarray | float
    ) -> np.ndarray:
        """ψ(a, f), the residual's terms (RESIDUAL_TERMS): (K,) for one contact, (m, K) for
        many."""
        terms = self._terms(np.asarray(angle_deg), np.asarray(fraction))
        return np.stack(terms, axis=-1)

    def _terms(self, angle_deg: Any, fraction: Any) -> tuple[Any, ...]:
        """The residual's terms (RESIDUAL_TERMS) of floats or of arrays alike: d, â·d, d²."""
        depth = (1.0 - fraction) / RESIDUAL_DEPTH
        return depth, angle_deg * self._angle_scale * depth, depth * depth

    def _residual_at(self, whisker: int, angle_deg: float, fraction: float) -> tuple[float, float]:
        """One whisker's residual (mm, x and y) at this angle and fraction, in plain floats
        (per contact); none at the tip, where every term vanishes."""
        if not self.residual_terms or fraction == 1.0:
            return 0.0, 0.0
        first = 2 * self.count + self.residual_terms * whisker
        terms = self._terms(angle_deg, fraction)
        rows = self.weights[first : first + self.residual_terms].tolist()
        x = sum(term * cx for term, (cx, _) in zip(terms, rows, strict=True))
        y = sum(term * cy for term, (_, cy) in zip(terms, rows, strict=True))
        return x, y

    def _corrected_tips(
        self, index: np.ndarray, radians: np.ndarray, theta: np.ndarray, fractions: np.ndarray
    ) -> np.ndarray:
        """Shaft points (..., m, 3) of whiskers `index` at whisk angles `radians` and fractions
        along the shaft (1: the tips) under parameters theta (..., m, 4): (δb, bend) per row,
        for one set of weights or a stack of them."""
        axes = self.assumed.axes[index]
        reach = fractions * self.assumed.lengths[index]
        straight = reach[:, None] * self.assumed.rests[index]
        # Written out (two products and a sum), the same arithmetic for every row whatever
        # the stack's size: a contact's figures must not depend on what it was evaluated with.
        bend_axes = self.bend_axes[index]
        curl = (fractions * fractions)[:, None]
        bend = curl * (bend_axes[..., 0] * theta[..., 2:3] + bend_axes[..., 1] * theta[..., 3:4])
        tips = self.assumed.bases[index] + rotate(straight + bend, axes, radians)
        tips[..., :2] += theta[..., :2]
        return tips

    def _targets(self, tips: np.ndarray) -> np.ndarray:
        if self.orient is OrientModel.TRANSLATE:
            return tips[..., :2].copy()
        return self.depth_mm * tips[..., :2] / tips[..., 2:3]

    def bias(self, features: np.ndarray) -> np.ndarray:
        if features.ndim > 1:
            return self.bias_with(features, self.weights)
        whisker, angle_deg, x, y, fraction = features.tolist()
        tip, _ = self._tip(int(whisker), angle_deg, fraction)
        if self.orient is OrientModel.TRANSLATE:
            target = (tip[0], tip[1])
        else:
            target = (self.depth_mm * tip[0] / tip[2], self.depth_mm * tip[1] / tip[2])
        if not self.residual_terms:
            return np.array([target[0] - x, target[1] - y])
        rx, ry = self._residual_at(int(whisker), angle_deg, fraction)
        return np.array([(target[0] + rx) - x, (target[1] + ry) - y])

    def bias_with(self, features: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """bias() under other weights, or under each of a stack of them ((t, 2·whiskers, 2) →
        (t, m, 2)), in one vectorised evaluation."""
        rows = features[None, :] if features.ndim == 1 else features
        index = rows[:, 0].astype(int)
        stack = weights.shape[:-2]
        geometry = weights[..., : 2 * self.count, :].reshape(*stack, self.count, 4)
        theta = geometry[..., index, :]
        tips = self._corrected_tips(index, np.radians(rows[:, 1]), theta, rows[:, 4])
        bias = self._targets(tips) - rows[:, 2:4]
        if self.residual_terms and np.any(rows[:, 4] < 1.0):
            terms = self._residual_terms(rows[:, 1], rows[:, 4])
            residuals = weights[..., 2 * self.count :, :]
            coefficients = residuals.reshape(*stack, self.count, self.residual_terms, 2)[
                ..., index, :, :
            ]
            bias = bias + np.einsum("mk,...mkc->...mc", terms, coefficients)
        return bias[..., 0, :] if features.ndim == 1 else bias

    def _projection(self, tip: np.ndarray) -> np.ndarray:
        """∂target/∂tip: (2, 3)."""
        if self.orient is OrientModel.TRANSLATE:
            return np.eye(3)[:2]
        x, y, z = tip
        return (self.depth_mm / z) * np.array([[1.0, 0.0, -x / z], [0.0, 1.0, -y / z]])

    def learn(self, features: np.ndarray, error_mm: np.ndarray) -> None:
        """One EKF update from this orient's miss (after forgetting the bend, if surprised)."""
        whisker = int(features[0])
        angle_deg, fraction = float(features[1]), float(features[4])
        tip, observation = self._observed(whisker, angle_deg, fraction)
        target = self._targets(tip)
        if self.residual_terms:
            target = target + np.array(self._residual_at(whisker, angle_deg, fraction))
        miss = map_miss(target, error_mm, self.depth_mm, self.orient)
        self.updates += 1
        self.covariance[self.bend_rows, self.bend_rows] += self.drift_var
        if miss is None:
            return
        if self._residual_reached or (self.residual_terms and fraction < 1.0):
            self._residual_reached = bool(self.residual_terms)
            columns: slice | np.ndarray = self._parameters[whisker]
            covariance, weights = self.covariance, self.weights
        else:
            # The geometry's block alone: the residuals' rows of spread would all be zero.
            columns = slice(4 * whisker, 4 * whisker + 4)
            observation = observation[:, :4]
            covariance = self.covariance[: self.n_geometry, : self.n_geometry]
            weights = self.weights[: 2 * self.count]
        spread, innovation = self._spread(covariance, columns, observation)
        distance = float(miss @ _inverse_2x2(innovation) @ miss)
        self._track_noise(miss)
        if self.surprise is not None and distance > self.surprise:
            self._forget(whisker)
            spread, innovation = self._spread(covariance, columns, observation)
        gain = spread @ _inverse_2x2(innovation).T
        weights += (gain @ miss).reshape(weights.shape)
        covariance -= gain @ spread.T
        if self.updates % SYMMETRISE_EVERY == 0:
            self.covariance = 0.5 * (self.covariance + self.covariance.T)

    def touch_gains(self, features: np.ndarray) -> np.ndarray:
        """Per row of features (m, 5), a candidate touch: how much one contact there would
        shrink the summed predictive variance (mm²) of the orient targets at all m rows, under
        the current posterior (the whole covariance: a touch teaches the other whiskers through
        the head plate's shared modes). Active placement asks for the largest; the variance at
        the touch alone would keep asking for the angle whose target moves most."""
        jacobians, covariance = self._linearised(features)
        count, size = jacobians.shape[0], jacobians.shape[2]
        covariance = covariance.reshape(count, size, size * count)
        # Cross-covariance of every target (a, p) with every candidate's observation (b, s),
        # as batched matrix products: J_a · P[a, b] · J_bᵀ, stacked per candidate b.
        left = (jacobians @ covariance).reshape(2 * count, count, size).transpose(1, 0, 2)
        shared = left @ jacobians.transpose(0, 2, 1)  # (b, 2m, 2)
        own = shared[np.arange(count)[:, None], 2 * np.arange(count)[:, None] + np.arange(2)]
        # Planned with the nominal noise, not the learned one: early misses are the model's
        # error, and an inflated noise would make every touch look alike but for its lever.
        inverse = np.linalg.inv(own + self.noise_mm**2 * np.eye(2))
        return np.sum((shared @ inverse) * shared, axis=(1, 2))

    def touch_covariance(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The predictive covariance of the orient targets at every row of features (m, 5),
        (m, 2, m, 2), linearised at the current mean, and one contact's nominal noise (2, 2)."""
        jacobians, covariance = self._linearised(features)
        count, size = jacobians.shape[0], jacobians.shape[2]
        blocks = covariance.reshape(count, size, count, size)
        predictive = np.einsum("aps,asbt,bqt->apbq", jacobians, blocks, jacobians, optimize=True)
        return predictive, self.noise_mm**2 * np.eye(2)

    def _linearised(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each row's observation Jacobian at the current mean (m, 2, k) and the covariance of
        the k parameters of each row's whisker, (m k, m k)."""
        rows = np.atleast_2d(features)
        # At the tip no residual moves a target: the geometry's parameters alone, exactly.
        size = self.per_whisker if np.any(rows[:, 4] < 1.0) else 4
        jacobians = np.empty((len(rows), 2, size))
        for row, (whisker, angle_deg, _x, _y, fraction) in enumerate(rows.tolist()):
            jacobians[row] = self._observed(int(whisker), angle_deg, fraction)[1][:, :size]
        columns = np.concatenate([self._parameters[int(w)][:size] for w in rows[:, 0]])
        return jacobians, self.covariance[np.ix_(columns, columns)]

    def _spread(
        self, covariance: np.ndarray, columns: slice | np.ndarray, observation: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        spread = covariance[:, columns] @ observation.T
        return spread, observation @ spread[columns] + self.noise_var * np.eye(2)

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
        """The whisker's shaft is new: its bend and residual back to the prior, uncorrelated
        with the rest."""
        rows = self._parameters[whisker][2:]
        self.covariance[rows, :] = 0.0
        self.covariance[:, rows] = 0.0
        self.covariance[rows, rows] = self.prior[rows, rows]
        self.forgotten += 1

    def fibre_centres(self) -> None:
        """Its weights are each whisker's geometry: they have no place on the map."""
        return None

    def describe(self) -> str:
        return (
            f"per whisker an in-plane offset of its base (prior σ {self.base_prior_mm:g} mm) and "
            f"the bend of its shaft ⊥ its rest direction (prior σ {self.bend_prior_mm:g} mm), the "
            "bases coupled through the head's shared mounting errors (shift, rotation, scale, "
            f"radial offset; prior σ {self.head_prior_mm:g} mm); an extended Kalman filter on the "
            "orient's map-space miss −J⁻¹e predicting D·(x, y)/z of the corrected tip, "
            f"measurement noise from {self.noise_mm:g} mm learned online ({self.noise_memory} "
            f"contacts' memory), bend drift {self.drift_mm:g} mm per contact; a miss with d² > "
            f"{self.surprise:g} (χ², 2 dof) makes it forget that whisker's bend"
            + (
                f"; per whisker a residual over depth d along the shaft and whisk angle â (d, "
                f"â·d, d², each zero at the tip; prior σ {self.residual_prior_mm:g} mm) "
                "added to the target, for what a real head has and the model has not."
                if self.residual_terms
                else "."
            )
        )

    def state(self) -> dict:
        return posterior_state(
            self, GEOMETRY_STATE_VERSION, forgotten=self.forgotten, noise_var=self.noise_var
        )

    def load_state(self, state: dict) -> None:
        """Restore the posterior, counts and noise, or raise LearnerStateError and change
        nothing (a version 1 state holds the geometry alone: the residuals start at their
        prior)."""
        if version_of(state) == 1:
            weights, covariance, updates = older_posterior(
                self,
                state,
                1,
                np.arange(2 * self.count),
                np.arange(self.n_geometry),
                self.prior,
            )
        else:
            weights, covariance, updates = posterior_from(self, state, GEOMETRY_STATE_VERSION)
        forgotten = restored_count(state, "forgotten")
        noise_var = self._noise_var_from(state)
        self.weights, self.covariance, self.noise_var = weights, covariance, noise_var
        self.updates, self.forgotten = updates, forgotten
        self._residual_reached = bool(covariance[: self.n_geometry, self.n_geometry :].any())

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


def _build(params: MapParams, beta: float, assumed: WhiskerArray, **tuning: Any) -> GeometryLearner:
    """The learner's own defaults apply: its options are its constructor's."""
    return GeometryLearner(assumed, **tuning)


GEOMETRY = LearnerKind(
    "geometry",
    "A model of the head instead of a basis: the map's own geometry, re-identified",
    _build,
    Capabilities(posterior=True, needs_belief=True, models_each_whisker=True),
    passed_on=frozenset(inspect.signature(GeometryLearner).parameters),
)
