"""What every map calibrator shares: the `Learner` protocol, and its versioned state (checked
field by field before anything is replaced, so a bad file changes nothing)."""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from bellabot.common.persist import read_regular_file_in, write_json_atomic

STATE_FORMAT = "bellabot-learner"
STATE_VERSION = 1
# The largest state file read or written (bytes) unless a service is told otherwise
# (LearnerConfig.state_max_bytes). At the default map the biggest learner, rbf (768 basis
# functions with its depth part, and their 768 × 768 covariance), writes 6.3 MB; polar 3.5 MB;
# the others < 0.1 MB.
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


@dataclass(frozen=True)
class Capabilities:
    """What a learner can do and what it needs, said by its registration (registry.LearnerKind),
    so that the services, the study and active placement ask it instead of testing its class."""

    # β is its learning rate (the LMS learners); the others size their steps otherwise.
    steps_by_beta: bool = False
    # It keeps a posterior over its weights: `touch_gains` scores candidate touches, and active
    # placement asks for the touch of largest gain (the others are placed for coverage).
    posterior: bool = False
    # It is built with the orient's fixed depth D (`orient_depth_mm`), the map's own assumption.
    needs_orient_depth: bool = False
    # It is built with the map's belief: the geometry the map believes in (`assumed`).
    needs_belief: bool = False
    # It fits each whisker of the head, not a field over the estimate: it knows which whisker
    # touched, may be told one was replaced (`whisker_replaced`) and counts the shafts it forgot.
    models_each_whisker: bool = False


# What a learner may be told of each estimate beside its position: one value for all of them,
# one per estimate, or None (not known; for the fraction along the shaft: at the tip).
Ids = np.ndarray | int | None
Values = np.ndarray | float | None


class Learner(Protocol):
    """A map calibrator: a basis of features of the 2D estimate, and weights that turn features
    into the bias z. Every learner (the paper's filter and the alternatives) has this shape, so
    the offline experiment, the learner service and the comparisons treat them alike."""

    name: str
    weights: np.ndarray
    updates: int

    def features(
        self, xy: np.ndarray, whisker: Ids = None, angle_deg: Values = None, fraction: Values = None
    ) -> np.ndarray:
        """Features of one estimate (shape (2,) → (k,)) or of many ((m, 2) → (m, k)). The
        0-based whisker index and whisk angle behind each estimate, and where along the shaft
        the contact was estimated to be (a fraction of the length; None: at the tip), are for
        learners that model each whisker (the others ignore them)."""
        ...

    def bias(self, features: np.ndarray) -> np.ndarray: ...

    def bias_with(self, features: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """bias() under other weights of this learner (`weights` shaped like its own), or under
        each of a stack of them ((t, *weights.shape) → (t, m, 2)), leaving its own untouched:
        the offline recorder evaluates the weights after many contacts in one call."""
        ...

    def learn(self, features: np.ndarray, error_mm: np.ndarray) -> None: ...

    def reset(self) -> None: ...

    def fibre_centres(self) -> np.ndarray | None:
        """Where each weight vector lives in the map (for figures), or None."""
        ...

    def state(self) -> dict: ...

    def load_state(self, state: dict) -> None: ...

    def describe(self) -> str:
        """What it is, in one sentence after its role (the compare report's "What is compared"),
        read off its own parts and settings."""
        ...


class PosteriorLearner(Learner, Protocol):
    """A learner with a posterior (`Capabilities.posterior`)."""

    def touch_gains(self, features: np.ndarray) -> np.ndarray:
        """Per row of features (m, k), a candidate touch: how much one contact there would
        shrink the summed predictive variance (mm²) of the targets at all m rows."""
        ...

    def touch_covariance(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The predictive covariance of the targets at the m rows, (m, d, m, d) with d the
        axes a contact observes apart, and one contact's noise (d, d): what a plan of several
        touches needs (common/science/active.py)."""
        ...


class WhiskerModel(Learner, Protocol):
    """A learner that models each whisker (`Capabilities.models_each_whisker`)."""

    # How many times it forgot a whisker's shaft (told, or surprised by a miss).
    forgotten: int

    def whisker_replaced(self, whisker: int) -> None:
        """Told that whisker (0-based) has a new shaft."""
        ...


class FieldLearner:
    """A learner whose bias is a field over the estimate (and, with depth, over the fraction
    along the shaft): which whisker touched, and at what whisk angle, it does not ask. Each
    such learner codes the estimates in `_code`."""

    def features(
        self, xy: np.ndarray, whisker: Ids = None, angle_deg: Values = None, fraction: Values = None
    ) -> np.ndarray:
        """Learner.features, from the estimate and the fraction alone."""
        return self._code(np.asarray(xy, dtype=float), fraction)

    def _code(self, xy: np.ndarray, fraction: Values) -> np.ndarray:
        """The features of one estimate ((2,) → (k,)) or of many ((m, 2) → (m, k))."""
        raise NotImplementedError


# Rank-one updates let rounding make a covariance drift from symmetric over long runs.
SYMMETRISE_EVERY = 100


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


def pack_array(array: np.ndarray) -> dict:
    return {
        "shape": list(array.shape),
        "float64": base64.b64encode(np.ascontiguousarray(array, dtype="<f8").tobytes()).decode(),
    }


def unpack_array(packed: Any, field: str) -> np.ndarray:
    try:
        raw = base64.b64decode(packed["float64"], validate=True)
        return np.frombuffer(raw, dtype="<f8").reshape(packed["shape"]).copy()
    except (KeyError, TypeError, ValueError) as exc:
        raise LearnerStateError(f"{field}: unreadable ({exc})") from None


def weights_state(learner: Learner, version: int, **extra: Any) -> dict:
    """A learner's weights and update count (after its own extra fields)."""
    return {
        "format": STATE_FORMAT,
        "version": version,
        "learner": learner.name,
        **extra,
        "updates": learner.updates,
        "weights": learner.weights.tolist(),
    }


def _checked_weights(learner: Learner, state: dict, version: int) -> np.ndarray:
    check_header(state, learner.name, version)
    return restored_array(state.get("weights"), learner.weights.shape, "weights", MAX_STATE_MM)


def version_of(state: object) -> object:
    """The version a state says it is (None if it is no JSON object)."""
    return state.get("version") if isinstance(state, dict) else None


def older_weights(learner: Learner, state: dict, version: int, rows: int) -> tuple[np.ndarray, int]:
    """The weights and count of an older version's state whose weights are this learner's
    first `rows` (the rest, added since, start from zero), or LearnerStateError."""
    check_header(state, learner.name, version)
    shape = (rows, *learner.weights.shape[1:])
    weights = np.zeros(learner.weights.shape)
    weights[:rows] = restored_array(state.get("weights"), shape, "weights", MAX_STATE_MM)
    return weights, restored_count(state, "updates")


def older_posterior(
    learner: Learner,
    state: dict,
    version: int,
    weight_rows: np.ndarray,
    covariance_rows: np.ndarray,
    prior: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, int]:
    """The weights, covariance and count of an older version's state whose weights are this
    learner's rows `weight_rows` and whose covariance is over its `covariance_rows`; what was
    added since starts at zero weight and its `prior`, uncorrelated with the rest."""
    check_header(state, learner.name, version)
    shape = (len(weight_rows), *learner.weights.shape[1:])
    weights = np.zeros(learner.weights.shape)
    weights[weight_rows] = restored_array(state.get("weights"), shape, "weights", MAX_STATE_MM)
    size = len(covariance_rows)
    covariance = prior.copy()
    covariance[covariance_rows, :] = 0.0
    covariance[:, covariance_rows] = 0.0
    covariance[np.ix_(covariance_rows, covariance_rows)] = covariance_from(state, (size, size))
    return weights, covariance, restored_count(state, "updates")


def weights_from(learner: Learner, state: dict, version: int) -> tuple[np.ndarray, int]:
    """The weights and update count of a state of this learner and version (header, then
    weights, then count checked), or LearnerStateError."""
    weights = _checked_weights(learner, state, version)
    return weights, restored_count(state, "updates")


def posterior_from(
    learner: Learner, state: dict, version: int
) -> tuple[np.ndarray, np.ndarray, int]:
    """The weights, covariance and update count of a state of this learner and version (in
    that order checked, after the header), or LearnerStateError."""
    weights = _checked_weights(learner, state, version)
    covariance = covariance_from(state, learner.covariance.shape)
    return weights, covariance, restored_count(state, "updates")


def posterior_state(learner: Learner, version: int, **extra: Any) -> dict:
    """A learner's weights with the covariance of their posterior (and its own extra fields)."""
    covariance = pack_array(learner.covariance)
    return {**weights_state(learner, version, **extra), "covariance": covariance}


def covariance_from(state: dict, shape: tuple[int, ...]) -> np.ndarray:
    """The posterior covariance (mm²): of this shape, finite, within MAX_STATE_MM², and no
    variance negative (the gain would then step away from the miss)."""
    covariance = restored_array(
        unpack_array(state.get("covariance"), "covariance"), shape, "covariance", MAX_STATE_MM**2
    )
    if np.any(np.diag(covariance) < 0.0):
        raise LearnerStateError("covariance: a negative variance on its diagonal")
    return covariance
