"""Normalised LMS on the paper's cells ("nlms"): the paper's step, scaled by the fibres' power,
on a code whose cells take the Gaussian's exact mass (β is its learning rate too)."""

from __future__ import annotations

import math

import numpy as np

from bellabot.common.science.learners.base import weights_from, weights_state
from bellabot.common.science.sensory_map import ERF, CoarseCoder

NLMS_STATE_VERSION = 1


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
        mass_x = np.diff(ERF((self.coder.x_edges[None, :] - xy[:, :1]) / scale).astype(float))
        mass_y = np.diff(ERF((self.coder.y_edges[None, :] - xy[:, 1:]) / scale).astype(float))
        return (mass_y[:, :, None] * 0.5 * mass_x[:, None, :] * 0.5).reshape(len(xy), -1)

    def features(
        self,
        xy: np.ndarray,
        whisker: np.ndarray | int | None = None,
        angle_deg: np.ndarray | float | None = None,
        fraction: np.ndarray | float | None = None,
    ) -> np.ndarray:
        xy = np.asarray(xy, dtype=float)
        return self._masses(xy[None, :])[0] if xy.ndim == 1 else self._masses(xy)

    def bias(self, features: np.ndarray) -> np.ndarray:
        return features @ self.weights

    def bias_with(self, features: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """bias() under other weights, or under each of a stack of them ((t, n, 2) → (t, m, 2))."""
        return features @ weights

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
        return weights_state(self, NLMS_STATE_VERSION, beta=self.beta)

    def load_state(self, state: dict) -> None:
        """Restore weights and count, or raise LearnerStateError and change nothing."""
        self.weights, self.updates = weights_from(self, state, NLMS_STATE_VERSION)
