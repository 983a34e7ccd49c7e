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

from bellabot.common.persist import read_regular_file_in, write_json_atomic
from bellabot.common.sensory_map import CoarseCoder

STATE_FORMAT = "bellabot-learner"
STATE_VERSION = 1
# The largest state file read or written (bytes) unless a service is told otherwise
# (LearnerConfig.state_max_bytes). At the default map the biggest learner, rbf (640 basis
# functions and their 640 × 640 covariance), writes 4.4 MB; polar 2.2 MB; the others < 0.1 MB.
STATE_MAX_BYTES = 16 * 2**20
# The largest magnitude a restored weight may have (mm: bias per unit feature); a covariance
# entry (mm²) may reach its square. It is the wire's bound on every mm (messages.Vec2): weights
# beyond it could only make biases that no message may carry. Trained weights stay near 100 mm,
# and covariances below the geometry learner's prior (3,500 mm²), on all four morphs.
MAX_STATE_MM = 1e4
# How much of a bad value a refusal quotes (a state file may hold megabytes in one field).
_QUOTE_CHARS = 40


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
        """Restore weights and count, or raise LearnerStateError and change nothing."""
        check_header(state, self.name, STATE_VERSION)
        weights = restored_array(state.get("weights"), self.weights.shape, "weights", MAX_STATE_MM)
        updates = restored_count(state, "updates")
        self.weights, self.updates = weights, updates


def _quoted(value: object) -> str:
    text = repr(value)
    return text if len(text) <= _QUOTE_CHARS else f"{text[:_QUOTE_CHARS]}…"


def check_header(state: object, name: str, version: int) -> dict:
    """The state, if it is a JSON object of this format, version and learner."""
    if not isinstance(state, dict):
        raise LearnerStateError(f"state: not a JSON object but {type(state).__name__}")
    if state.get("format") != STATE_FORMAT:
        raise LearnerStateError(f"format: expected {STATE_FORMAT!r}")
    if state.get("version") != version:
        raise LearnerStateError(f"version: expected {version}, got {_quoted(state.get('version'))}")
    if state.get("learner") != name:
        raise LearnerStateError(f"learner: expected {name!r}, got {_quoted(state.get('learner'))}")
    return state


def restored_array(value: object, shape: tuple[int, ...], field: str, bound: float) -> np.ndarray:
    """A fresh array of `value`, if it has this shape and every entry is finite and within
    ±bound: a state that would poison every bias is refused before anything is replaced."""
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise LearnerStateError(f"{field}: not an array of numbers") from None
    if array.shape != shape:
        raise LearnerStateError(f"{field}: shape {array.shape}, expected {shape}")
    if not np.isfinite(array).all():
        raise LearnerStateError(f"{field}: not finite (NaN or infinite entries)")
    if np.abs(array).max(initial=0.0) > bound:
        raise LearnerStateError(f"{field}: an entry beyond ±{bound:g}")
    return array


def restored_count(state: dict, field: str) -> int:
    """A count of the state (absent: 0): a whole number that fits every message's Seq."""
    value = state.get(field, 0)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**63:
        raise LearnerStateError(f"{field}: expected a count ≥ 0, got {_quoted(value)}")
    return value


def save_state(path: Path, state: dict) -> None:
    """Checkpoint a learner's state atomically."""
    write_json_atomic(path, state)


def parse_state(raw: bytes) -> dict:
    """The JSON object in a state file's bytes (its fields are checked by `load_state`)."""
    try:
        state = json.loads(raw)
    except (ValueError, RecursionError) as exc:
        raise LearnerStateError(f"not JSON: {exc}") from None
    if not isinstance(state, dict):
        raise LearnerStateError(f"not a JSON object but {type(state).__name__}")
    return state


def read_state(path: Path, max_bytes: int = STATE_MAX_BYTES) -> dict:
    """A state file's JSON object: a regular file (no link, FIFO or device), at most max_bytes."""
    try:
        raw = read_regular_file_in(path.parent, path.name, max_bytes)
    except OSError as exc:
        raise LearnerStateError(f"{path}: cannot read learner state: {exc.strerror}") from None
    try:
        return parse_state(raw)
    except LearnerStateError as exc:
        raise LearnerStateError(f"{path}: {exc}") from None
