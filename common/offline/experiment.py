"""The offline calibration experiment: the paper's behaviour cycle simulated geometrically.

Each trial: the ball is placed so that one whisker touches it (protocol decides which), the
contact happens at a whisk angle within the sweep and somewhere near the tip of the *real* shaft,
the map writes a Gaussian at the *assumed* tip for the measured angle, the filter adds its bias,
the orient points the camera at the result at the fixed depth, and the camera's error (with noise)
teaches the filter.

The truth may change during a run (a replaced whisker, a slow droop): a `TruthSchedule` gives the
real head in force at each contact, and map error is always measured against that truth.

Map error, the figure reported per whisker: the RMS over whisk angles spanning the sweep of the
distance between the calibrated estimate (assumed tip + bias) and the map point whose orient would
centre the whisker's true tip, D·(x, y)/z of the real (possibly bent) tip. Group figures (all,
inner, outer) are the RMS of the per-whisker errors.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bellabot.common.science.geometry import WhiskerArray
from bellabot.common.science.learners.base import Learner
from bellabot.common.science.learners.paper import AdaptiveFilter
from bellabot.common.science.morph import (
    MorphParams,
    MorphType,
    assumed_array,
    seeded_assumed_array,
)
from bellabot.common.science.pointing import OrientModel, ideal_map_point, orient_error
from bellabot.common.science.sensory_map import CoarseCoder, MapParams


class Protocol(StrEnum):
    RANDOM = "random"
    TAPPING = "tapping"


class WorldParams(BaseModel):
    """How the emulated world deviates from the map's assumptions."""

    model_config = ConfigDict(extra="forbid")

    # Contacts land between these fractions of the real shaft's length (1 = tip).
    contact_fraction_min: float = Field(default=0.9, gt=0, le=1)
    contact_fraction_max: float = Field(default=1.0, gt=0, le=1)
    # Standard deviation of the camera's orient-error measurement, mm per axis.
    camera_noise_mm: float = Field(default=0.5, ge=0, le=50)
    # Whisk angles (spanning the sweep) over which map error is evaluated.
    eval_angles: int = Field(default=5, ge=1, le=101)
    # How the orient moves the head: the rig points the camera; "translate" is a control.
    orient: OrientModel = OrientModel.POINT
    # The ball's radius: the camera sees its centre, one radius off the shaft on the side the
    # whisker sweeps into it. 0 = the paper's small ball, seen where it touches; the emulator's
    # ball is 8 mm, and the map then learns to aim at its centre.
    ball_radius_mm: float = Field(default=0.0, ge=0, le=100)

    @model_validator(mode="after")
    def _ordered(self) -> WorldParams:
        if self.contact_fraction_min > self.contact_fraction_max:
            raise ValueError("contact_fraction_min must not exceed contact_fraction_max")
        return self


class ExperimentConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    morph: MorphType | None = MorphType.EXPAND_ROTATE
    protocol: Protocol = Protocol.RANDOM
    contacts: int = Field(default=300, ge=1, le=1_000_000)
    seed: int = 0
    # Learning rate β of eqs 3-4 (fraction of an error corrected at the contact's own spot).
    beta: float = Field(default=0.5, ge=0, lt=2)
    # Tapping: contacts on one whisker before the ball moves to another.
    taps: int = Field(default=15, ge=1, le=10_000)
    morph_params: MorphParams = MorphParams()
    map: MapParams = MapParams()
    world: WorldParams = WorldParams()


@dataclass(frozen=True)
class Placement:
    """Where the ball stands for a trial: which whisker touches it, at what angle and fraction."""

    whisker: int
    angle_deg: float
    fraction: float
    moved: bool


def placements(
    protocol: Protocol,
    contacts: int,
    array: WhiskerArray,
    world: WorldParams,
    taps: int,
    rng: np.random.Generator,
) -> Iterator[Placement]:
    """Ball placements per protocol: random = another whisker each cycle; tapping = the same
    spot for `taps` cycles, then another whisker (each whisker once per round, shuffled)."""
    sweep = array.whisk_range_deg
    previous = -1
    order: list[int] = []

    def new_spot(whisker: int) -> Placement:
        return Placement(
            whisker=whisker,
            angle_deg=float(rng.uniform(-sweep, sweep)),
            fraction=float(rng.uniform(world.contact_fraction_min, world.contact_fraction_max)),
            moved=True,
        )

    spot: Placement | None = None
    for trial in range(contacts):
        if protocol is Protocol.RANDOM:
            whisker = int(rng.integers(array.count - 1)) if array.count > 1 else 0
            if previous >= 0 and whisker >= previous and array.count > 1:
                whisker += 1
            spot = new_spot(whisker)
        elif trial % taps == 0 or spot is None:
            if not order:
                order = [int(w) for w in rng.permutation(array.count)]
                if order[0] == previous and len(order) > 1:
                    order[0], order[-1] = order[-1], order[0]
            spot = new_spot(order.pop(0))
        else:
            spot = Placement(spot.whisker, spot.angle_deg, spot.fraction, moved=False)
        previous = spot.whisker
        yield spot


def _evaluation_points(array: WhiskerArray, n_angles: int) -> tuple[np.ndarray, np.ndarray]:
    """(whisker index, whisk angle) pairs: every whisker at n_angles spanning the sweep."""
    sweep = array.whisk_range_deg
    angles = np.linspace(-sweep, sweep, n_angles) if n_angles > 1 else np.zeros(1)
    return np.repeat(np.arange(array.count), n_angles), np.tile(angles, array.count)


def truth_targets(truth: WhiskerArray, n_angles: int, world: WorldParams) -> np.ndarray:
    """Where each whisker's map estimate should be, at each evaluation angle: the map point whose
    orient centres the ball touching the whisker's real tip."""
    index, angle = _evaluation_points(truth, n_angles)
    ball = truth.ball_touching(index, truth.true_tip(index, angle), world.ball_radius_mm)
    return ideal_map_point(ball, truth.orient_depth_mm, world.orient)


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
        index, angle = _evaluation_points(truth, world.eval_angles)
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
        """Calibrated estimates, (whiskers, angles, 2)."""
        return (self.assumed_xy + learner.bias(self.fibres)).reshape(-1, self.n_angles, 2)

    def whisker_errors(self, estimates: np.ndarray) -> np.ndarray:
        """Per-whisker map error of estimates() against the truth."""
        miss = estimates - self.truth_xy.reshape(-1, self.n_angles, 2)
        return np.sqrt((miss**2).sum(axis=(1, 2)) / self.n_angles)

    def rms(self, whisker_errors: np.ndarray) -> dict[str, float]:
        squared = whisker_errors**2
        n_inner = int(self.inner.sum())
        n_outer = len(squared) - n_inner
        inner = float(squared[self.inner].sum())
        outer = float(squared.sum()) - inner
        return {
            "all": (inner + outer) ** 0.5 / len(squared) ** 0.5,
            "inner": (inner / n_inner) ** 0.5 if n_inner else 0.0,
            "outer": (outer / n_outer) ** 0.5 if n_outer else 0.0,
        }


@dataclass
class Trial:
    index: int
    whisker: int
    moved: bool
    error_mm: tuple[float, float]
    rms_mm: dict[str, float]
    # Per-whisker map error after this contact's update (index 0 = whisker 1).
    whisker_error_mm: np.ndarray | None = None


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

    @property
    def contacts_per_second(self) -> float:
        return len(self.trials) / self.seconds if self.seconds > 0 else float("inf")

    def summary(self, mode: str = "offline") -> dict:
        cfg = self.config
        return {
            "mode": mode,
            "morph": int(cfg.morph) if cfg.morph is not None else None,
            "protocol": cfg.protocol.value,
            "contacts": len(self.trials),
            "seed": cfg.seed,
            "beta": cfg.beta,
            "learner": self.learner_name,
            "fibres": int(self.final_weights.shape[0]),
            "rms_mm": {"initial": self.initial_rms, "final": self.final_rms},
            "whisker_error_mm": {
                "initial": [float(v) for v in self.initial_whisker_error],
                "final": [float(v) for v in self.final_whisker_error],
            },
            "map_error_definition": (
                "per whisker: RMS over whisk angles across the sweep of |assumed tip + bias - "
                "D*(x,y)/z of the true tip|; groups: RMS of per-whisker errors"
            ),
            "contacts_per_second": self.contacts_per_second,
        }


def believed_array(config: ExperimentConfig, truth: WhiskerArray) -> WhiskerArray:
    """The geometry the map believes in during `run_experiment(config, truth)`: the morph is the
    first thing drawn from the run's seed, so a learner built from this sees the run's map."""
    return seeded_assumed_array(truth, config.morph, config.morph_params, config.seed)


ProgressCallback = Callable[[int, int, float], None]
# The real head in force at contact n (0-based); returning the same object means "unchanged".
TruthSchedule = Callable[[int], WhiskerArray]


def run_experiment(
    config: ExperimentConfig,
    truth: WhiskerArray,
    learner: Learner | None = None,
    on_progress: ProgressCallback | None = None,
    progress_every: int = 50,
    truth_at: TruthSchedule | None = None,
) -> ExperimentResult:
    """Run the closed loop offline; `on_progress(done, total, current_rms_all)` now and then.

    `truth` is what the map's assumptions are built from; `truth_at`, if given, is the real head
    at each contact (contacts and map error follow it), so the world can change under the map.
    """
    rng = np.random.default_rng(config.seed)
    assumed = assumed_array(truth, config.morph, config.morph_params, rng)
    learner = learner or AdaptiveFilter(CoarseCoder.uniform(config.map), config.beta)
    real = truth_at(0) if truth_at else truth
    evaluator = Evaluator.build(real, assumed, learner, config.world)
    rest = config.world.eval_angles // 2
    depth = truth.orient_depth_mm
    noise = config.world.camera_noise_mm

    orient = config.world.orient
    estimates = evaluator.estimates(learner)
    initial_errors = evaluator.whisker_errors(estimates)
    trials: list[Trial] = []
    rest_estimates = [estimates[:, rest, :]]
    weights_history = [learner.weights.copy()]
    radius = config.world.ball_radius_mm
    started = time.perf_counter()
    spots = list(
        placements(config.protocol, config.contacts, truth, config.world, config.taps, rng)
    )
    noises = rng.normal(0.0, noise, (len(spots), 2))
    whiskers = np.array([s.whisker for s in spots])
    angles = np.array([s.angle_deg for s in spots])
    fractions = np.array([s.fraction for s in spots])
    # A fixed head: every contact's ball and estimate at once (a changing one: per contact).
    balls = real.ball_touching(whiskers, real.shaft_point(whiskers, angles, fractions), radius)
    guesses = assumed.assumed_tip(whiskers, angles)[:, :2]
    for index, spot in enumerate(spots):
        if truth_at is not None and (now := truth_at(index)) is not real:
            real = now
            evaluator.retarget(real)
            balls[index:] = real.ball_touching(
                whiskers[index:],
                real.shaft_point(whiskers[index:], angles[index:], fractions[index:]),
                radius,
            )
        estimate = guesses[index]
        fibres = learner.features(estimate, spot.whisker, spot.angle_deg)
        target = estimate + learner.bias(fibres)
        error = orient_error(target, depth, balls[index], orient) + noises[index]
        learner.learn(fibres, error)
        estimates = evaluator.estimates(learner)
        errors = evaluator.whisker_errors(estimates)
        trials.append(
            Trial(
                index,
                spot.whisker + 1,
                spot.moved,
                (error[0], error[1]),
                evaluator.rms(errors),
                errors,
            )
        )
        rest_estimates.append(estimates[:, rest, :])
        weights_history.append(learner.weights.copy())
        if on_progress and ((index + 1) % progress_every == 0 or index + 1 == config.contacts):
            on_progress(index + 1, config.contacts, trials[-1].rms_mm["all"])
    seconds = time.perf_counter() - started
    final_errors = evaluator.whisker_errors(evaluator.estimates(learner))
    return ExperimentResult(
        config=config,
        learner_name=learner.name,
        fibre_centres=learner.fibre_centres(),
        trials=trials,
        initial_whisker_error=initial_errors,
        final_whisker_error=final_errors,
        initial_rms=evaluator.rms(initial_errors),
        final_rms=evaluator.rms(final_errors),
        rest_estimates=np.array(rest_estimates),
        truth_rest_xy=evaluator.truth_xy.reshape(-1, evaluator.n_angles, 2)[:, rest, :],
        weights_history=np.array(weights_history),
        final_weights=learner.weights.copy(),
        seconds=seconds,
    )
