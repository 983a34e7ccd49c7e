"""The offline calibration experiment: the paper's behaviour cycle simulated geometrically.

Each trial: the ball is placed so that one whisker touches it (protocol decides which), the
contact happens at a whisk angle within the sweep and somewhere near the tip of the *real* shaft,
the map writes a Gaussian at the *assumed* tip for the measured angle, the filter adds its bias,
the orient points the camera at the result at the fixed depth, and the camera's error (with noise)
teaches the filter.

The truth may change during a run (a replaced whisker, a slow droop): a `TruthSchedule` gives the
real head in force at each contact, and map error is always measured against that truth (by the
run recorder, `bellabot.common.offline.recorder`, which defines it).

The run's seed draws the map's morph first (`belief_and_stream`), then the placements, then the
camera noise: the map is `Belief.of(truth, morph, morph_params, seed)`, as the map service's is.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from bellabot.common.offline.recorder import Evaluator as Evaluator
from bellabot.common.offline.recorder import ExperimentResult, RunRecorder
from bellabot.common.offline.recorder import Trial as Trial
from bellabot.common.science.belief import belief_and_stream
from bellabot.common.science.cycle import CalibrationCycle
from bellabot.common.science.geometry import WhiskerArray
from bellabot.common.science.learners.base import Learner
from bellabot.common.science.learners.paper import AdaptiveFilter
from bellabot.common.science.morph import MorphParams, MorphType
from bellabot.common.science.pointing import OrientModel, orient_error
from bellabot.common.science.sensory_map import CoarseCoder, MapParams


class TrainingProtocol(StrEnum):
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
    protocol: TrainingProtocol = TrainingProtocol.RANDOM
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
    protocol: TrainingProtocol,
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
        if protocol is TrainingProtocol.RANDOM:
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
    belief, rng = belief_and_stream(truth.spec, config.morph, config.morph_params, config.seed)
    learner = learner or AdaptiveFilter(CoarseCoder.uniform(config.map), config.beta)
    cycle = CalibrationCycle(belief, learner)
    real = truth_at(0) if truth_at else truth
    recorder = RunRecorder(config, real, belief, learner)
    depth = belief.depth_mm
    noise = config.world.camera_noise_mm
    orient = config.world.orient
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
    guesses = cycle.assumed.assumed_tip(whiskers, angles)[:, :2]
    for index, spot in enumerate(spots):
        if truth_at is not None and (now := truth_at(index)) is not real:
            real = now
            recorder.retarget(real)
            balls[index:] = real.ball_touching(
                whiskers[index:],
                real.shaft_point(whiskers[index:], angles[index:], fractions[index:]),
                radius,
            )
        proposal = cycle.propose(spot.whisker, spot.angle_deg, guesses[index])
        error = orient_error(proposal.target, depth, balls[index], orient) + noises[index]
        cycle.learn(proposal, error)
        trial = recorder.record(spot.whisker + 1, spot.moved, error)
        if on_progress and ((index + 1) % progress_every == 0 or index + 1 == config.contacts):
            on_progress(index + 1, config.contacts, trial.rms_mm["all"])
    return recorder.result(time.perf_counter() - started)
