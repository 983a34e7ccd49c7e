"""The cerebellar adaptive filter of the paper (eqs 1-4), and its versioned state file.

Bias z = (w_x·p, w_y·p) slides the map estimate; the camera's orient error e = (desired image
centre − observed ball), in mm, teaches it by the covariance rule Δw = −β e p'. With e defined this
way a ball seen to the right of centre gives e_x < 0, so w_x grows and the next orient aims further
right: learning reduces the error. This is the one place that sign convention lives.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Protocol

import numpy as np

from bellabot.common.persist import write_json_atomic
from bellabot.common.sensory_map import CoarseCoder

STATE_FORMAT = "bellabot-learner"
STATE_VERSION = 1


class LearnerStateError(ValueError):
    """A learner state file is unreadable, of another format or version, or of the wrong shape."""


class Learner(Protocol):
    """A map calibrator: a basis of features of the 2D estimate, and weights that turn features
    into the bias z. Every learner (the paper's filter and the alternatives) has this shape, so
    the offline experiment, the learner service and the comparisons treat them alike."""

    name: str
    weights: np.ndarray
    updates: int

    def features(
        self,
        xy: np.ndarray,
        whisker: np.ndarray | int | None = None,
        angle_deg: np.ndarray | float | None = None,
    ) -> np.ndarray:
        """Features of one estimate (shape (2,) → (k,)) or of many ((m, 2) → (m, k)). The
        0-based whisker index and whisk angle behind each estimate are for learners that model
        each whisker (the others ignore them)."""
        ...

    def bias(self, features: np.ndarray) -> np.ndarray: ...

    def learn(self, features: np.ndarray, error_mm: np.ndarray) -> None: ...

    def reset(self) -> None: ...

    def fibre_centres(self) -> np.ndarray | None:
        """Where each weight vector lives in the map (for figures), or None."""
        ...

    def state(self) -> dict: ...

    def load_state(self, state: dict) -> None: ...


class AdaptiveFilter:
    """The paper's filter: the map's coarse code as parallel fibres, weights for δx and δy from
    zero, covariance learning rule."""

    name = "paper"

    def __init__(self, coder: CoarseCoder, beta: float) -> None:
        if not 0.0 <= beta < 2.0:
            raise ValueError("beta must be in [0, 2) for the unit-norm fibre code to stay stable")
        self.coder = coder
        self.beta = beta
        self.weights = np.zeros((coder.n_fibres, 2))
        self.updates = 0

    @property
    def n_fibres(self) -> int:
        return self.weights.shape[0]

    def features(
        self,
        xy: np.ndarray,
        whisker: np.ndarray | int | None = None,
        angle_deg: np.ndarray | float | None = None,
    ) -> np.ndarray:
        xy = np.asarray(xy, dtype=float)
        return self.coder.encode(xy) if xy.ndim == 1 else self.coder.encode_many(xy)

    def fibre_centres(self) -> np.ndarray:
        return self.coder.cell_centres()

    def bias(self, p: np.ndarray) -> np.ndarray:
        """z = (Σ w_x p, Σ w_y p), eqs 1-2; p may be one fibre vector or a stack of them."""
        return p @ self.weights

    def learn(self, p: np.ndarray, error_mm: np.ndarray) -> None:
        """Δw_x = −β e_x p, Δw_y = −β e_y p (eqs 3-4).

        The step is formed as (2, n), e ⊗ p, and taken from the transposed weights: each axis is
        then one long run over the fibres, where np.outer(p, e) loops n times over two numbers
        (nearly 4× slower at 4096 fibres). The products and their rounding are the same."""
        step = np.multiply.outer(error_mm, p)
        step *= self.beta
        per_axis = self.weights.T
        per_axis -= step
        self.updates += 1

    def reset(self) -> None:
        self.weights[:] = 0.0
        self.updates = 0

    def state(self) -> dict:
        return {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "learner": self.name,
            "beta": self.beta,
            "updates": self.updates,
            "weights": self.weights.tolist(),
        }

    def load_state(self, state: dict) -> None:
        if state.get("format") != STATE_FORMAT:
            raise LearnerStateError(f"format: expected {STATE_FORMAT!r}")
        if state.get("version") != STATE_VERSION:
            raise LearnerStateError(
                f"version: expected {STATE_VERSION}, got {state.get('version')}"
            )
        if state.get("learner") != self.name:
            raise LearnerStateError(
                f"learner: expected {self.name!r}, got {state.get('learner')!r}"
            )
        weights = np.asarray(state.get("weights"), dtype=float)
        if weights.shape != self.weights.shape:
            raise LearnerStateError(
                f"weights: shape {weights.shape}, expected {self.weights.shape}"
            )
        self.weights = weights
        self.updates = int(state.get("updates", 0))


def save_state(path: Path, state: dict) -> None:
    """Checkpoint a learner's state atomically."""
    write_json_atomic(path, state)


def read_state(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise LearnerStateError(f"{path}: cannot read learner state: {exc}") from None
