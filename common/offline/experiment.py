"""The offline calibration experiment: the paper's behaviour cycle simulated geometrically.

Each trial: the ball is placed so that one whisker touches it (protocol decides which), the
contact happens at a whisk angle within the sweep and somewhere near the tip of the *real* shaft,
the map writes a Gaussian at the *assumed* tip for the measured angle, the filter adds its bias,
the orient points the camera at the result at the fixed depth, and the camera's error (with noise)
teaches the filter.

The truth may change during a run (a replaced whisker, a slow droop): a `TruthSchedule` gives the
real head in force at each contact, and map error is always measured against that truth (by the
run recorder, `bellabot.common.offline.recorder`, which defines it).

The run's seed draws the placements, then the camera noise (`run_stream`); a random morph draws
from a stream of its own, so the ball plan needs no map (an emulator places the same balls). The
map is `Belief.of(nominal, morph, morph_params, seed)`, as the map service's is.
The map is built from the nominal head (the array file: what the lab believes); the real head is
that one (`head = "default"`) or one drawn from the seed about it (`"drawn"`, common/heads), which
only the world sees.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from bellabot.common.heads.drawn import HeadDraw, HeadKind, head_truth
from bellabot.common.heads.sensing import CAMERA_MISS_STREAM
from bellabot.common.offline.radial import RadialSession
from bellabot.common.offline.recorder import (
    ContactPlace,
    ExperimentResult,
    FrozenContact,
    FrozenPhase,
    OrientErrors,
    RunRecorder,
)
from bellabot.common.offline.recorder import Evaluator as Evaluator
from bellabot.common.offline.recorder import Trial as Trial
from bellabot.common.offline.run_config import ExperimentConfig as ExperimentConfig
from bellabot.common.offline.run_config import TrainingProtocol as TrainingProtocol
from bellabot.common.offline.run_config import WorldParams as WorldParams
from bellabot.common.offline.sensing import sensed_experiment
from bellabot.common.science.active import ActivePlacement
from bellabot.common.science.belief import Belief
from bellabot.common.science.cycle import CalibrationCycle
from bellabot.common.science.geometry import WhiskerArray
from bellabot.common.science.learners import DEFAULT_LEARNER, make_learner
from bellabot.common.science.learners.base import Learner
from bellabot.common.science.world import World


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
    world: World,
    taps: int,
    rng: np.random.Generator,
) -> Iterator[Placement]:
    """Ball placements per protocol: random = another whisker each cycle; tapping = the same
    spot for `taps` cycles, then another whisker (each whisker once per round, shuffled). Touch
    angles are drawn over the world's placement range, fractions over its contact fractions."""
    if protocol is TrainingProtocol.ACTIVE:
        raise ValueError("active placements depend on the learner: they cannot be drawn ahead")
    sweep = world.placement_range_deg(array.whisk_range_deg)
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


# The frozen contacts' placements and noise come from streams of their own (one per frozen
# phase, `frozen_stream`), so that asking for them changes nothing of the training run.
_FROZEN_STREAM = 0xF2053
# Active placement's tie-breaks and shaft fractions: a stream of its own as well.
_ACTIVE_STREAM = 0xAC71E
# The training's phase in the camera's stream of misses (the frozen phases are FrozenWhen's).
_TRAINING_PHASE = 2


# The paper's two protocols: its claims are about these.
PAPER_PROTOCOLS = (TrainingProtocol.RANDOM, TrainingProtocol.TAPPING)


def evaluation_protocol(protocol: TrainingProtocol) -> TrainingProtocol:
    """The protocol of the frozen contacts: the run's, except that an active run is evaluated
    on random placements (what the learner asks for must not choose its own test)."""
    return TrainingProtocol.RANDOM if protocol is TrainingProtocol.ACTIVE else protocol


class FrozenWhen(IntEnum):
    """The frozen phases, before the training and after it, and the perfect map's contacts
    (the camera's floor): all stand at the same placements, each with camera noise of its own."""

    BEFORE = 0
    AFTER = 1
    FLOOR = 2


def run_stream(seed: int) -> np.random.Generator:
    """The run's own random stream: the training's ball plan, then its camera noise (the map's
    morph draws apart, `belief.morph_stream`)."""
    return np.random.default_rng(seed)


def frozen_stream(seed: int, when: FrozenWhen) -> np.random.Generator:
    """The random stream of one frozen phase: the before-phase's holds the placements and then
    its camera noise; the others' hold their camera noise alone."""
    return np.random.default_rng([_FROZEN_STREAM, seed, int(when)])


def built_head(
    config: ExperimentConfig, nominal: WhiskerArray
) -> tuple[WhiskerArray, HeadDraw | None]:
    """The real head of a run about the nominal one, and its draw (None: the nominal itself)."""
    if config.head is HeadKind.DEFAULT:
        return nominal, None
    spec, draw = head_truth(config.head, nominal.spec, config.seed)
    return WhiskerArray.from_spec(spec), draw


def frozen_draws(
    config: ExperimentConfig, head: WhiskerArray, when: FrozenWhen
) -> tuple[list[Placement], np.ndarray]:
    """The frozen placements (the same for every phase, in the same order: the difference
    after − before is then paired, placement for placement) and this phase's camera noise."""
    stream = frozen_stream(config.seed, FrozenWhen.BEFORE)
    protocol = evaluation_protocol(config.protocol)
    spots = list(
        placements(protocol, config.eval_contacts, head, config.world, config.taps, stream)
    )
    if when is not FrozenWhen.BEFORE:
        stream = frozen_stream(config.seed, when)
    return spots, stream.normal(0.0, config.world.camera_noise_mm, (len(spots), 2))


@dataclass(frozen=True)
class PlannedPhases:
    """A run's placements phase by phase, in the order the rig meets them: the frozen contacts
    before the training, the training's, the frozen contacts after (the same as before); and
    how many training trials succeed (an active run asks for its training balls as it goes)."""

    before: list[Placement]
    training: list[Placement]
    after: list[Placement]
    training_contacts: int

    def in_order(self) -> list[Placement]:
        return self.before + self.training + self.after


def run_phases(config: ExperimentConfig, nominal: WhiskerArray) -> PlannedPhases:
    """A run's placements, drawn exactly as `run_experiment` draws them: an emulator given the
    run's settings places the same balls, so the rig can be compared with the offline experiment
    contact for contact rather than seed for seed. An active run's training placements are asked
    of the learner as it goes: its training phase plans none. `nominal` is the array the map is
    built from (placements depend on its whisker count and whisk range only, which a drawn head
    keeps; no map is built)."""
    frozen, _ = frozen_draws(config, nominal, FrozenWhen.BEFORE)
    if config.protocol is TrainingProtocol.ACTIVE:
        return PlannedPhases(frozen, [], list(frozen), config.contacts)
    stream = run_stream(config.seed)
    drawn = placements(config.protocol, config.contacts, nominal, config.world, config.taps, stream)
    return PlannedPhases(frozen, list(drawn), list(frozen), config.contacts)


def run_placements(config: ExperimentConfig, nominal: WhiskerArray) -> list[Placement]:
    """A run's placements in the order the rig meets them (`run_phases`, one after another)."""
    return run_phases(config, nominal).in_order()


def _balls(head: WhiskerArray, world: World, spots: list[Placement]) -> np.ndarray:
    """The ball's centre for each placement: touching the real shaft from the sweep side."""
    whiskers = np.array([s.whisker for s in spots])
    angles = np.array([s.angle_deg for s in spots])
    fractions = np.array([s.fraction for s in spots])
    points = head.shaft_point(whiskers, angles, fractions)
    return head.ball_touching(whiskers, points, world.ball_radius_mm)


def _reading(
    world: WorldParams, target: np.ndarray, depth_mm: float, ball: np.ndarray, noise: np.ndarray
) -> tuple[float, float] | None:
    """The camera's error e after orienting at the target, with its noise (None: not seen)."""
    error = world.observe(target, depth_mm, ball)
    return None if error is None else (float(error[0] + noise[0]), float(error[1] + noise[1]))


def true_place(head: WhiskerArray, spot: Placement) -> ContactPlace:
    """A placement's angle and real radius (the fraction of the real shaft's length, in mm)."""
    return ContactPlace(spot.angle_deg, spot.fraction * float(head.lengths[spot.whisker]))


def radial_estimate(
    radial: RadialSession, spot: Placement
) -> tuple[np.ndarray, float, ContactPlace]:
    """The map's estimate at the radial estimate's point, its fraction, and where it was."""
    estimate, along = radial.map_estimate(spot.whisker, spot.angle_deg, spot.fraction)
    assert radial.latest_radii_mm is not None
    return estimate, along, ContactPlace(spot.angle_deg, *radial.latest_radii_mm)


def frozen_phase(
    config: ExperimentConfig,
    head: WhiskerArray,
    cycle: CalibrationCycle,
    depth_mm: float,
    when: FrozenWhen,
    radial: RadialSession | None = None,
) -> FrozenPhase:
    """The `config.eval_contacts` frozen placements with learning off: the orient error e the
    camera reports for each (the map's estimate at the estimated radius when `radial` is
    given, else at the assumed tip)."""
    world = config.world
    spots, noises = frozen_draws(config, head, when)
    missed = camera_misses(world, config.seed, len(spots), when)
    contacts = []
    for spot, ball, noise, miss in zip(
        spots, _balls(head, world, spots), noises, missed, strict=True
    ):
        estimate, along, place = (
            radial_estimate(radial, spot) if radial else (None, None, true_place(head, spot))
        )
        proposal = cycle.propose(spot.whisker, spot.angle_deg, estimate, along)
        error = None if miss else _reading(world, proposal.target, depth_mm, ball, noise)
        contacts.append(FrozenContact(spot.whisker + 1, error, place))
    return FrozenPhase(tuple(contacts))


def frozen_balls(config: ExperimentConfig, head: WhiskerArray) -> np.ndarray:
    """The frozen placements' balls (head frame at contact: touching the real shaft)."""
    spots, _ = frozen_draws(config, head, FrozenWhen.BEFORE)
    return _balls(head, config.world, spots) if spots else np.empty((0, 3))


def camera_floor(config: ExperimentConfig, head: WhiskerArray, depth_mm: float) -> np.ndarray:
    """|e| of a perfect map at the frozen placements, each seen one: every orient aimed at the
    ideal map point of its ball (the truth as the belief), so only the camera's own error is
    left (its noise, drawn from a stream of its own)."""
    world = config.world
    _, noises = frozen_draws(config, head, FrozenWhen.FLOOR)
    balls = frozen_balls(config, head)
    targets = world.ideal_map_point(balls, depth_mm)
    readings = [
        _reading(world, target, depth_mm, ball, noise)
        for target, ball, noise in zip(targets, balls, noises, strict=True)
    ]
    return np.array([float(np.hypot(*e)) for e in readings if e is not None])


def camera_misses(world: WorldParams, seed: int, count: int, phase: int) -> np.ndarray:
    """Which of a phase's `count` views the camera's detector misses (none at a zero rate; the
    phase's own stream, so the misses move no other draw)."""
    if world.camera_miss_rate <= 0:
        return np.zeros(count, dtype=bool)
    rng = np.random.default_rng([CAMERA_MISS_STREAM, seed, phase])
    return rng.random(count) < world.camera_miss_rate


def _chosen_spot(chooser: ActivePlacement, world: World) -> Placement:
    """The touch the learner asks for, met somewhere in the world's contact fractions (where
    along the shaft a ball is met is not the learner's to choose)."""
    whisker, angle = chooser.choose()
    fraction = float(chooser.rng.uniform(world.contact_fraction_min, world.contact_fraction_max))
    return Placement(whisker=whisker, angle_deg=angle, fraction=fraction, moved=True)


def run_learner(name: str, config: ExperimentConfig, nominal: WhiskerArray, **options) -> Learner:
    """The named learner as a run of this config builds it: on the map's belief (its assumed
    head and orient depth), as the map service's is."""
    belief = Belief.of(nominal.spec, config.morph, config.morph_params, config.seed)
    return make_learner(
        name,
        config.map,
        config.beta,
        orient_depth_mm=belief.depth_mm,
        assumed=belief.assumed(),
        **options,
    )


def run_experiment(
    config: ExperimentConfig,
    nominal: WhiskerArray,
    learner: Learner | None = None,
    on_progress: ProgressCallback | None = None,
    progress_every: int = 50,
    truth_at: TruthSchedule | None = None,
) -> ExperimentResult:
    """Run the closed loop offline; `on_progress(done, total, current_rms_all)` now and then.

    `nominal` is what the map's assumptions are built from; the real head is `built_head`'s
    (the nominal, or drawn about it); `truth_at`, if given, is the real head at each contact
    (contacts and map error follow it), so the world can change under the map. A trial whose
    ball the oriented camera cannot see teaches nothing and is counted unseen.
    """
    belief = Belief.of(nominal.spec, config.morph, config.morph_params, config.seed)
    rng = run_stream(config.seed)
    learner = learner or make_learner(DEFAULT_LEARNER, config.map, config.beta)
    cycle = CalibrationCycle(belief, learner)
    truth, draw = built_head(config, nominal)
    if draw is not None:
        config = sensed_experiment(config, draw.sensing)
    real = truth_at(0) if truth_at else truth
    recorder = RunRecorder(config, real, belief, learner)
    depth = belief.depth_mm
    world = config.world
    frozen = config.eval_contacts > 0
    radial = None
    if config.radial:
        radial = RadialSession.start(real, belief, config.radial_world, config.seed)
        radial.run_routine(config.radial_routine)
    before = frozen_phase(config, real, cycle, depth, FrozenWhen.BEFORE, radial) if frozen else None
    started = time.perf_counter()
    active = config.protocol is TrainingProtocol.ACTIVE
    chooser = None
    if active:
        sweep = world.placement_range_deg(truth.whisk_range_deg)
        chooser = ActivePlacement(
            cycle, sweep, np.random.default_rng([_ACTIVE_STREAM, config.seed]), config.criterion
        )
    spots = (
        []
        if active
        else list(placements(config.protocol, config.contacts, truth, world, config.taps, rng))
    )
    noises = rng.normal(0.0, world.camera_noise_mm, (config.contacts, 2))
    missed = camera_misses(world, config.seed, config.contacts, _TRAINING_PHASE)

    def estimate_of(spot: Placement) -> tuple[np.ndarray, float | None, ContactPlace]:
        """The map's estimate for a placement (the assumed tip, or the radial estimate's
        point), and where the contact was."""
        if radial is None:
            return belief.estimate(spot.whisker, spot.angle_deg), None, true_place(real, spot)
        return radial_estimate(radial, spot)

    # Every drawn contact's ball and estimate at once for the head at the start; a contact after
    # the head changed has its ball placed on the head then in force, when it comes.
    balls = _balls(real, world, spots) if spots else np.empty((0, 3))
    first_head = real
    whiskers = np.array([s.whisker for s in spots], dtype=int)
    angles = np.array([s.angle_deg for s in spots])
    alongs: list[float | None] = [None] * len(spots)
    radial_places: list[ContactPlace] = []
    if radial is None:
        guesses = cycle.assumed.assumed_tip(whiskers, angles)[:, :2]
    else:
        estimated = [estimate_of(s) for s in spots]
        guesses = np.array([xy for xy, _, _ in estimated])
        alongs = [along for _, along, _ in estimated]
        radial_places = [place for _, _, place in estimated]
    unseen = 0
    for index in range(config.contacts):
        if truth_at is not None and (now := truth_at(index)) is not real:
            real = now
            recorder.retarget(real)
        if chooser is not None:
            spot = _chosen_spot(chooser, world)
            ball = _balls(real, world, [spot])[0]
            guess, along, place = estimate_of(spot)
        else:
            spot = spots[index]
            ball = balls[index] if real is first_head else _balls(real, world, [spot])[0]
            guess, along = guesses[index], alongs[index]
            place = radial_places[index] if radial_places else true_place(real, spot)
        proposal = cycle.propose(spot.whisker, spot.angle_deg, guess, along)
        error = world.observe(proposal.target, depth, ball)
        if error is None or missed[index]:
            unseen += 1
        else:
            error = error + noises[index]
            cycle.learn(proposal, error)
            recorder.defer_record(spot.whisker + 1, spot.moved, error, place)
        if on_progress and ((index + 1) % progress_every == 0 or index + 1 == config.contacts):
            on_progress(index + 1, config.contacts, recorder.latest_rms()["all"])
    recorder.evaluate_pending()
    seconds = time.perf_counter() - started
    orient = None
    if before is not None:
        after = frozen_phase(config, real, cycle, depth, FrozenWhen.AFTER, radial)
        floor = camera_floor(config, real, depth)
        orient = OrientErrors(config.eval_contacts, before, after, floor)
    radial_summary = radial.summary() if radial else None
    return recorder.result(
        seconds, unseen=unseen, orient_error=orient, radial=radial_summary, head_draw=draw
    )
