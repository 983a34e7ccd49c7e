"""Following a run contact by contact, and its result: the one run recorder.

The offline experiment, the demo's evaluation and the report's replay each drive a `RunRecorder`
with the learner as it stands after every contact, so the three measure map error the same way.

Map error, the figure reported per whisker (docs/calibration.md, "What the map error measures"):
the RMS, over whisk angles spanning the range the protocol places balls in (the world's
placement range), of the distance between the calibrated estimate (assumed tip + bias) and the
map point whose orient, made from the recoiled pose as the rig makes it, centres the ball that
touches the whisker's real (possibly bent) tip: the ball's centre is one radius off the tip on
the sweep side, and the target is `World.ideal_map_point` of it. Group figures (all, inner,
outer) are the RMS of the per-whisker errors.

The orient error (`OrientErrors`) is what a lab can measure without any ground truth: |e| of
the camera over frozen contacts (learning off) before the training and after it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bellabot.common.heads.drawn import HeadDraw, head_summary
from bellabot.common.offline.bootstrap import bootstrap_median_ci
from bellabot.common.offline.run_config import ExperimentConfig, WorldParams
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import WhiskerArray
from bellabot.common.science.learners import learner_kind
from bellabot.common.science.learners.base import Learner
from bellabot.common.science.world import World

# Deferred contacts evaluated together at most this many at a time (bounds the memory one
# evaluation takes, while keeping the per-contact cost of evaluating low).
_EVALUATE_EVERY = 256


def _evaluation_points(
    array: WhiskerArray, n_angles: int, world: World
) -> tuple[np.ndarray, np.ndarray]:
    """(whisker index, whisk angle) pairs: every whisker at n_angles spanning the placement
    range."""
    angles = world.placement_angles(array.whisk_range_deg, n_angles)
    return np.repeat(np.arange(array.count), n_angles), np.tile(angles, array.count)


def truth_targets(truth: WhiskerArray, n_angles: int, world: World) -> np.ndarray:
    """Where each whisker's map estimate should be, at each evaluation angle: the map point whose
    orient (from the recoiled pose) centres the ball touching the whisker's real tip."""
    index, angle = _evaluation_points(truth, n_angles, world)
    ball = truth.ball_touching(index, truth.true_tip(index, angle), world.ball_radius_mm)
    return world.ideal_map_point(ball, truth.orient_depth_mm)


@dataclass
class Evaluator:
    """Map error per whisker against the truth, on a fixed set of whisk angles (precomputed)."""

    assumed_xy: np.ndarray
    fibres: np.ndarray
    truth_xy: np.ndarray
    inner: np.ndarray
    n_angles: int
    world: WorldParams

    @classmethod
    def build(
        cls, truth: WhiskerArray, assumed: WhiskerArray, learner: Learner, world: WorldParams
    ) -> Evaluator:
        index, angle = _evaluation_points(truth, world.eval_angles, world)
        assumed_xy = assumed.assumed_tip(index, angle)[:, :2]
        truth_xy = truth_targets(truth, world.eval_angles, world)
        return cls(
            assumed_xy,
            learner.features(assumed_xy, index, angle),
            truth_xy,
            truth.inner,
            world.eval_angles,
            world,
        )

    def retarget(self, truth: WhiskerArray) -> None:
        """Measure against another truth from now on (the real head changed mid-run)."""
        self.truth_xy = truth_targets(truth, self.n_angles, self.world)

    def estimates(self, learner: Learner) -> np.ndarray:
        """Calibrated estimates under the learner's weights now, (whiskers, angles, 2)."""
        return self.estimates_under(learner, learner.weights[None])[0]

    def estimates_under(self, learner: Learner, weights: np.ndarray) -> np.ndarray:
        """Calibrated estimates under each of a stack of the learner's weights (its weights
        after successive contacts), (stack, whiskers, angles, 2): one evaluation for them all."""
        biases = learner.bias_with(self.fibres, weights)
        return (self.assumed_xy + biases).reshape(len(weights), -1, self.n_angles, 2)

    def whisker_errors(self, estimates: np.ndarray) -> np.ndarray:
        """Per-whisker map error of estimates() (or of a stack of them) against the truth."""
        miss = estimates - self.truth_xy.reshape(-1, self.n_angles, 2)
        squared = (miss**2).reshape(*miss.shape[:-2], -1)
        # Summed term by term rather than by .sum(), whose order may differ between one
        # estimate and a stack: a trial's figures must not depend on what it was batched with.
        total = squared[..., 0].copy()
        for term in range(1, squared.shape[-1]):
            total += squared[..., term]
        return np.sqrt(total / self.n_angles)

    def rms(self, whisker_errors: np.ndarray) -> dict[str, float]:
        return self.rms_each(whisker_errors[None])[0]

    def rms_each(self, whisker_errors: np.ndarray) -> list[dict[str, float]]:
        """rms() of each row of a stack of per-whisker errors, (stack, whiskers)."""
        inner_whiskers = np.flatnonzero(self.inner).tolist()
        n_inner = len(inner_whiskers)
        n_outer = whisker_errors.shape[1] - n_inner
        count = whisker_errors.shape[1] ** 0.5
        rows = []
        # Summed in plain floats, row by row: NumPy may order a reduction differently for one
        # row and for many, and a trial's figures must not depend on what it was batched with.
        for squared in (whisker_errors**2).tolist():
            inner = sum([squared[i] for i in inner_whiskers])
            outer = sum(squared) - inner
            rows.append(
                {
                    "all": (inner + outer) ** 0.5 / count,
                    "inner": (inner / n_inner) ** 0.5 if n_inner else 0.0,
                    "outer": (outer / n_outer) ** 0.5 if n_outer else 0.0,
                }
            )
        return rows


@dataclass(frozen=True)
class ContactPlace:
    """Where a contact was: the placement's whisk angle, the true radius along the real shaft
    and the radial estimate's (mm from the base; None where not known)."""

    angle_deg: float | None = None
    radius_true_mm: float | None = None
    radius_est_mm: float | None = None


@dataclass
class Trial:
    index: int
    whisker: int
    moved: bool
    error_mm: tuple[float, float]
    rms_mm: dict[str, float]
    # Per-whisker map error after this contact's update (index 0 = whisker 1).
    whisker_error_mm: np.ndarray | None = None
    # Where the ball stood, and the contact along the shaft.
    place: ContactPlace = ContactPlace()


@dataclass(frozen=True)
class FrozenContact:
    """One frozen contact (learning off): its whisker (1-based), where it was, and the camera's
    error e (None: the camera did not see the ball)."""

    whisker: int
    error_mm: tuple[float, float] | None
    place: ContactPlace = ContactPlace()

    @property
    def magnitude_mm(self) -> float | None:
        return None if self.error_mm is None else float(np.hypot(*self.error_mm))


@dataclass(frozen=True)
class FrozenPhase:
    """Frozen contacts (learning off) in the order they were met; on the rig, the successful
    trials (a failed trial's ball is stood again), `failed` counting the others."""

    contacts: tuple[FrozenContact, ...]
    failed: int = 0

    @property
    def errors_mm(self) -> np.ndarray:
        """|e| of each contact the camera saw."""
        seen = [c.magnitude_mm for c in self.contacts if c.error_mm is not None]
        return np.array(seen, dtype=float)

    @property
    def whiskers(self) -> list[int]:
        """1-based, one per frozen contact, seen or not."""
        return [c.whisker for c in self.contacts]

    @property
    def unseen(self) -> int:
        return self.failed + sum(c.error_mm is None for c in self.contacts)

    def stats(self) -> dict[str, float | None]:
        """Median and RMS of |e| (mm); None when the camera saw none."""
        errors = self.errors_mm
        if not len(errors):
            return {"median": None, "rms": None}
        return {"median": float(np.median(errors)), "rms": float(np.sqrt(np.mean(errors**2)))}


# Placements the phases can stand apart on the rig (balls left behind before or during a phase).
MAX_PLACEMENTS_APART = 50


def aligned(before: FrozenPhase, after: FrozenPhase) -> list[tuple[int, int]]:
    """The (before, after) indices of the contacts that stand at the same placement. Offline
    the k-th of each. On the rig a frozen ball that fails every attempt is left behind (the sim's
    FROZEN_ATTEMPTS), so either phase may skip placements on the way: the two sequences of
    whiskers are aligned as the longest common subsequence within MAX_PLACEMENTS_APART of each
    other."""
    first, second = before.whiskers, after.whiskers
    if first == second:
        return [(i, i) for i in range(len(first))]
    band = MAX_PLACEMENTS_APART
    rows, cols = len(first), len(second)
    # longest[i][j]: the longest alignment of first[i:] with second[j:] (within the band).
    longest = np.zeros((rows + 1, cols + 1), dtype=np.int32)
    for i in range(rows - 1, -1, -1):
        for j in range(min(cols - 1, i + band), max(-1, i - band - 1), -1):
            if first[i] == second[j]:
                longest[i, j] = longest[i + 1, j + 1] + 1
            else:
                longest[i, j] = max(longest[i + 1, j], longest[i, j + 1])
    pairs, i, j = [], 0, 0
    while i < rows and j < cols:
        if first[i] == second[j] and longest[i, j] == longest[i + 1, j + 1] + 1:
            pairs.append((i, j))
            i, j = i + 1, j + 1
        elif longest[i + 1, j] >= longest[i, j + 1]:
            i += 1
        else:
            j += 1
    return pairs


def paired_differences(before: FrozenPhase, after: FrozenPhase) -> tuple[list[float], int]:
    """|e| after − before per placement (`aligned`), over the pairs seen in both phases; and
    how many placements dropped their pair."""
    differences = []
    for i, j in aligned(before, after):
        b, a = before.contacts[i].magnitude_mm, after.contacts[j].magnitude_mm
        if a is not None and b is not None:
            differences.append(a - b)
    placements = max(len(before.contacts), len(after.contacts))
    return differences, placements - len(differences)


def spread(values: np.ndarray) -> dict[str, float | int | None]:
    """Median and 90th percentile of |e| (mm), and how many."""
    if not len(values):
        return {"median": None, "p90": None, "n": 0}
    return {
        "median": float(np.median(values)),
        "p90": float(np.percentile(values, 90)),
        "n": len(values),
    }


@dataclass(frozen=True)
class OrientErrors:
    """The orient error a lab can measure: `n` frozen contacts before training, `n` after, at
    the same placements; and the camera's floor, |e| of a perfect map at them (None: not
    measured)."""

    n: int
    before: FrozenPhase
    after: FrozenPhase
    camera_floor_mm: np.ndarray | None = None

    @property
    def whiskers(self) -> tuple[list[int], list[int]]:
        return self.before.whiskers, self.after.whiskers

    def paired(self) -> dict:
        """The paired difference after − before: its median and bootstrap 95 % interval."""
        differences, dropped = paired_differences(self.before, self.after)
        median = float(np.median(differences)) if differences else None
        return {
            "pairs": len(differences),
            "dropped": dropped,
            "median": median,
            "ci95": list(bootstrap_median_ci(differences)) if differences else None,
        }

    def summary(self) -> dict:
        floor = self.camera_floor_mm
        return {
            "before": self.before.stats(),
            "after": self.after.stats(),
            "n": self.n,
            "unseen": {"before": self.before.unseen, "after": self.after.unseen},
            "paired": self.paired(),
            "camera_floor_mm": spread(floor) if floor is not None else None,
        }


@dataclass
class ExperimentResult:
    config: ExperimentConfig
    learner_name: str
    fibre_centres: np.ndarray | None
    trials: list[Trial]
    initial_whisker_error: np.ndarray
    final_whisker_error: np.ndarray
    initial_rms: dict[str, float]
    final_rms: dict[str, float]
    rest_estimates: np.ndarray
    truth_rest_xy: np.ndarray
    weights_history: np.ndarray
    final_weights: np.ndarray
    seconds: float
    # What the run's map believed (None: a result made before beliefs were recorded).
    belief: Belief | None = None
    # Trials whose ball the oriented camera could not see: they taught nothing.
    unseen: int = 0
    # Frozen contacts before and after training (None: none were asked for).
    orient_error: OrientErrors | None = None
    # The radial estimate's error against the real radius (None: the estimate was off).
    radial: dict | None = None
    # The real head's draw (None: the nominal head itself ran).
    head_draw: HeadDraw | None = None

    @property
    def contacts_per_second(self) -> float:
        return len(self.trials) / self.seconds if self.seconds > 0 else float("inf")

    def summary(self, mode: str = "offline") -> dict:
        cfg = self.config
        steps_by_beta = learner_kind(self.learner_name).capabilities.steps_by_beta
        return {
            "mode": mode,
            "morph": int(cfg.morph) if cfg.morph is not None else None,
            "protocol": cfg.protocol.value,
            "contacts": len(self.trials),
            "seed": cfg.seed,
            "head": head_summary(self.head_draw),
            # The learning rate, for the learners that use it (None for the others).
            "beta": cfg.beta if steps_by_beta else None,
            "learner": self.learner_name,
            "fibres": int(self.final_weights.shape[0]),
            "rms_mm": {"initial": self.initial_rms, "final": self.final_rms},
            "whisker_error_mm": {
                "initial": [float(v) for v in self.initial_whisker_error],
                "final": [float(v) for v in self.final_whisker_error],
            },
            "map_error_definition": (
                "per whisker: RMS over whisk angles across the placement range of |assumed tip "
                "+ bias - the map point whose orient from the recoiled pose centres the ball "
                "touching the true tip|; groups: RMS of per-whisker errors"
            ),
            "orient_error_mm": self.orient_error.summary() if self.orient_error else None,
            "radial": cfg.radial,
            "radial_error_mm": self.radial,
            "unseen_trials": self.unseen,
            "world": cfg.world.model_dump(mode="json"),
            "contacts_per_second": self.contacts_per_second,
        }


class RunRecorder:
    """A run followed contact by contact: map error against the truth in force, the estimates
    at rest and the weights, after each contact's learning step; then its ExperimentResult.

    `record` evaluates the map at once; `defer_record` only keeps the weights, and the map is
    evaluated for many contacts in one go when their trials are read (`trials`, `latest_rms`,
    `result`) or the truth changes: the same figures, at a fraction of the cost per contact.
    `learner` is the run's own learner (the recorder reads it, never changes it)."""

    def __init__(
        self, config: ExperimentConfig, truth: WhiskerArray, belief: Belief, learner: Learner
    ) -> None:
        self.config = config
        self.belief = belief
        self.learner = learner
        self.evaluator = Evaluator.build(truth, belief.assumed(), learner, config.world)
        self.rest = config.world.eval_angles // 2
        estimates = self.evaluator.estimates(learner)
        self.initial = self.evaluator.whisker_errors(estimates)
        self._trials: list[Trial] = []
        # Contacts recorded but not yet evaluated: (whisker, moved, error, place), their weights are
        # the last len(_pending) of weights_history.
        self._pending: list[tuple[int, bool, tuple[float, float], ContactPlace]] = []
        self.rest_estimates = [estimates[:, self.rest, :]]
        self.weights_history = [learner.weights.copy()]

    @property
    def inner(self) -> np.ndarray:
        return self.evaluator.inner

    @property
    def trials(self) -> list[Trial]:
        """Every contact's trial so far, evaluated."""
        self.evaluate_pending()
        return self._trials

    def retarget(self, truth: WhiskerArray) -> None:
        """The real head changed: measure against this one from now on."""
        self.evaluate_pending()
        self.evaluator.retarget(truth)

    def latest_rms(self) -> dict[str, float]:
        """The map error (all / inner / outer) after the latest contact, or before any."""
        if self.trials:
            return self._trials[-1].rms_mm
        return self.evaluator.rms(self.initial)

    def record(
        self,
        whisker: int,
        moved: bool,
        error_mm: Sequence[float],
        place: ContactPlace = ContactPlace(),
    ) -> Trial:
        """After a contact on whisker (1-based id) and its learning step from error_mm."""
        self.defer_record(whisker, moved, error_mm, place)
        return self.trials[-1]

    def defer_record(
        self,
        whisker: int,
        moved: bool,
        error_mm: Sequence[float],
        place: ContactPlace = ContactPlace(),
    ) -> None:
        """record(), its evaluation left until the trials are read."""
        self._pending.append((whisker, moved, (error_mm[0], error_mm[1]), place))
        self.weights_history.append(self.learner.weights.copy())
        if len(self._pending) >= _EVALUATE_EVERY:
            self.evaluate_pending()

    def evaluate_pending(self) -> None:
        """Evaluate the map for every contact recorded but not yet evaluated."""
        if not self._pending:
            return
        weights = np.array(self.weights_history[-len(self._pending) :])
        estimates = self.evaluator.estimates_under(self.learner, weights)
        errors = self.evaluator.whisker_errors(estimates)
        figures = self.evaluator.rms_each(errors)
        for (whisker, moved, error, place), rms, whisker_errors in zip(
            self._pending, figures, errors, strict=True
        ):
            self._trials.append(
                Trial(len(self._trials), whisker, moved, error, rms, whisker_errors, place)
            )
        self.rest_estimates.extend(estimates[:, :, self.rest, :])
        self._pending.clear()

    def result(
        self,
        seconds: float,
        unseen: int = 0,
        orient_error: OrientErrors | None = None,
        radial: dict | None = None,
        head_draw: HeadDraw | None = None,
    ) -> ExperimentResult:
        self.evaluate_pending()
        final = self.evaluator.whisker_errors(self.evaluator.estimates(self.learner))
        n_angles = self.evaluator.n_angles
        return ExperimentResult(
            config=self.config,
            learner_name=self.learner.name,
            fibre_centres=self.learner.fibre_centres(),
            trials=self.trials,
            initial_whisker_error=self.initial,
            final_whisker_error=final,
            initial_rms=self.evaluator.rms(self.initial),
            final_rms=self.evaluator.rms(final),
            rest_estimates=np.array(self.rest_estimates),
            truth_rest_xy=self.evaluator.truth_xy.reshape(-1, n_angles, 2)[:, self.rest, :],
            weights_history=np.array(self.weights_history),
            final_weights=self.learner.weights.copy(),
            seconds=seconds,
            belief=self.belief,
            unseen=unseen,
            orient_error=orient_error,
            radial=radial,
            head_draw=head_draw,
        )
