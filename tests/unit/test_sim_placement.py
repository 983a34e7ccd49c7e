"""The emulator places the next ball per the run's protocol, which the orchestrator announces on
its state; until it has announced one, per the sim's own config. As pure logic, and one world
step of an emulator never started (no sockets)."""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Generic, TypeVar, get_args

import numpy as np
import pytest
from support import unserved_sim_config, wait_until

from bellabot.common.offline.experiment import (
    ExperimentConfig,
    Placement,
    TrainingProtocol,
    WorldParams,
    placements,
    run_phases,
)
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.wire.messages import (
    BallPlacedMsg,
    BallReadyMsg,
    Phase,
    PlacementMsg,
    RunPhase,
    StateMsg,
    TrainingProtocolName,
    TrialMsg,
)
from bellabot.services.sim.placement import (
    ASKED_BALL_TRIES,
    FROZEN_ATTEMPTS,
    BallPlacer,
    PlacementRule,
    placement_rule,
)
from bellabot.services.sim.rig import RigSim, RunPlan

TRUTH = WhiskerArray.from_spec(load_array_spec())
RANDOM = PlacementRule.of(TrainingProtocol.RANDOM, 15)
SEED = 3
MessageT = TypeVar("MessageT")


def state(
    protocol: str | None,
    taps: int | None,
    phase: Phase = Phase.RESET,
    placement: PlacementMsg | None = None,
    trial: int = 1,
) -> StateMsg:
    return StateMsg(
        phase=phase,
        trial=trial,
        contacts_target=10,
        contacts_done=1,
        failed_trials=0,
        t_ns=1,
        protocol=protocol,
        taps=taps,
        placement=placement,
    )


def met_as_asked(spot: Placement) -> int:
    """A world where the asked whisker always meets its ball first."""
    return spot.whisker


def whiskers(placer: BallPlacer, count: int) -> list[int]:
    return [placer.next().whisker for _ in range(count)]


def test_the_rule_is_the_sims_own_until_a_run_announces_one() -> None:
    assert placement_rule(RANDOM, None) == RANDOM
    assert placement_rule(RANDOM, state(None, None)) == RANDOM, "an orchestrator from before"
    tapping = placement_rule(RANDOM, state("tapping", 6))
    assert (tapping.protocol, tapping.taps) == (TrainingProtocol.TAPPING, 6)


def test_random_is_one_rule_whatever_the_taps() -> None:
    assert placement_rule(RANDOM, state("random", 4)) == RANDOM


def test_the_next_ball_follows_the_announced_tapping() -> None:
    placer = BallPlacer(RANDOM, TRUTH, WorldParams(), SEED)
    placer.next()  # the first ball is placed before any run
    placer.follow(state("tapping", 4))
    taps = whiskers(placer, 12)
    rounds = [taps[i : i + 4] for i in range(0, 12, 4)]
    assert all(len(set(spot)) == 1 for spot in rounds), taps
    assert len({spot[0] for spot in rounds}) == 3, "each position another whisker"


def test_the_next_ball_follows_a_run_back_to_random() -> None:
    placer = BallPlacer(PlacementRule.of(TrainingProtocol.TAPPING, 50), TRUTH, WorldParams(), SEED)
    placer.follow(state("random", 15))
    sequence = whiskers(placer, 20)
    assert all(a != b for a, b in itertools.pairwise(sequence)), sequence


def test_a_run_with_the_sims_own_protocol_places_as_before() -> None:
    """The demo gives sim and orchestrator the same protocol: the same balls for the same seed."""
    own = PlacementRule.of(TrainingProtocol.TAPPING, 5)
    placer = BallPlacer(own, TRUTH, WorldParams(), SEED)
    first = placer.next()
    placer.follow(state("tapping", 5))
    ours = [first, *(placer.next() for _ in range(29))]
    spots = placements(
        TrainingProtocol.TAPPING, 30, TRUTH, WorldParams(), 5, np.random.default_rng(SEED)
    )
    assert ours == list(spots)


def test_the_wire_names_every_protocol_the_rig_places() -> None:
    assert set(get_args(TrainingProtocolName)) == {protocol.value for protocol in TrainingProtocol}


ACTIVE = PlacementRule.of(TrainingProtocol.ACTIVE, 15)


def asking(touch: tuple[int, float] | None, trial: int = 1) -> StateMsg:
    placement = (
        None
        if touch is None
        else PlacementMsg(whisker=touch[0], angle_deg=touch[1], chosen_by="variance", gain=1.0)
    )
    return state("active", 15, Phase.WAIT_BALL, placement, trial)


def test_an_active_run_asks_for_each_ball_while_its_trial_waits() -> None:
    placer = BallPlacer(RANDOM, TRUTH, WorldParams(), SEED)
    assert placer.at_trial_end(), "random: the next ball goes up when a trial ends"
    assert not placer.asks(state("random", 15, Phase.WAIT_BALL)), "random never asks"
    placer.follow(state("active", 15))
    assert not placer.at_trial_end(), "active: a trial's end places nothing"
    assert not placer.asks(state("active", 15, Phase.RESET)), "only a trial waiting for a ball"
    assert placer.asks(asking((7, 4.0)))


def test_an_active_trial_gets_its_ball_at_the_touch_it_named() -> None:
    world = WorldParams()
    placer = BallPlacer(ACTIVE, TRUTH, world, SEED)
    placer.next()  # the ball the sim stands at start
    for trial, (whisker, angle) in enumerate([(7, 4.0), (1, -9.5), (20, 12.0)], start=1):
        spot = placer.asked(asking((whisker, angle), trial), met_as_asked)
        assert (spot.whisker, spot.angle_deg, spot.moved) == (whisker - 1, angle, True)
        assert world.contact_fraction_min <= spot.fraction <= world.contact_fraction_max


def test_an_asked_ball_goes_where_its_whisker_meets_it_before_any_neighbour() -> None:
    """A ball that a neighbour would meet first is moved along the asked shaft until the asked
    whisker meets it first; one no fraction suits still stands (the trial says who met it)."""
    world = WorldParams()
    placer = BallPlacer(ACTIVE, TRUTH, world, SEED)
    tried: list[float] = []

    def neighbour_first_twice(spot: Placement) -> int:
        tried.append(spot.fraction)
        return spot.whisker if len(tried) > 2 else spot.whisker + 1

    spot = placer.asked(asking((7, 4.0)), neighbour_first_twice)
    assert len(set(tried)) == 3 and spot.fraction == tried[-1]
    assert (spot.whisker, spot.angle_deg) == (6, 4.0)
    assert not placer.unreachable
    tried.clear()
    spot = placer.asked(asking((7, 4.0), 2), lambda spot: tried.append(spot.fraction) or None)
    assert len(tried) == ASKED_BALL_TRIES and spot.whisker == 6
    assert placer.unreachable, "no fraction suits: said, as an operator says it"


def test_an_active_runs_frozen_balls_are_the_offline_runs() -> None:
    """The demo plans an active run ahead: its frozen trials meet the offline run's balls,
    the first one the ball standing since the start, and a training ball between them is the
    learner's."""
    config = ExperimentConfig(contacts=1, eval_contacts=3, seed=SEED, protocol="active")
    planned = run_phases(config, TRUTH)
    assert not planned.training, "the frozen ones only: the training's are asked for"
    placer = BallPlacer(ACTIVE, TRUTH, config.world, SEED, planned)

    def trial(number: int, touch: tuple[int, float] | None, run_phase: RunPhase) -> Placement:
        spot = placer.asked(asking(touch, number), met_as_asked)
        placer.trial_ended(TrialMsg(trial=number, ok=True, run_phase=run_phase))
        return spot

    standing = placer.next()
    before = [trial(number, None, "eval-before") for number in (1, 2, 3)]
    assert not before[0].moved and before[0].whisker == standing.whisker
    training = trial(4, (4, 2.0), "train")
    after = [trial(number, None, "eval-after") for number in (5, 6, 7)]
    frozen = planned.before + planned.after
    assert [s.whisker for s in before + after] == [s.whisker for s in frozen]
    assert [s.angle_deg for s in before + after] == [s.angle_deg for s in frozen]
    assert (training.whisker, training.angle_deg) == (3, 2.0)


def test_a_named_whisker_the_head_lacks_gets_a_ball_anywhere() -> None:
    placer = BallPlacer(ACTIVE, TRUTH, WorldParams(), SEED)
    spot = placer.asked(asking((TRUTH.count + 1, 0.0)), met_as_asked)
    assert spot.moved and 0 <= spot.whisker < TRUTH.count


def test_a_radial_press_stands_the_rod_at_its_radius_whatever_the_protocol() -> None:
    placer = BallPlacer(RANDOM, TRUTH, WorldParams(), SEED)
    length = float(TRUTH.lengths[4])
    press = PlacementMsg(
        whisker=5, angle_deg=0.0, chosen_by="routine", gain=0.0, radius_mm=0.6 * length
    )
    waiting = state(None, None, Phase.WAIT_BALL, press)
    assert placer.asks(waiting), "a named ball is placed for any run"
    spot = placer.asked(waiting, met_as_asked)
    assert (spot.whisker, spot.angle_deg, spot.moved) == (4, 0.0, True)
    assert spot.fraction == pytest.approx(0.6)
    assert not placer.asks(state(None, None, Phase.WAIT_BALL)), "random names no ball"


def test_the_routines_presses_leave_the_runs_sequence_where_it_was() -> None:
    """The demo runs the radial routine before its training: the presses are named balls, and
    after each the sequence's ball stands again, so the training meets the planned balls."""
    config = ExperimentConfig(contacts=4, seed=SEED)
    planned = run_phases(config, TRUTH)
    placer = BallPlacer(RANDOM, TRUTH, config.world, SEED, planned)
    first = placer.next()
    press = PlacementMsg(whisker=3, angle_deg=0.0, chosen_by="routine", gain=0.0, radius_mm=66.0)
    for trial in range(1, 4):
        placer.asked(state(None, None, Phase.WAIT_BALL, press, trial), met_as_asked)
        assert placer.drawn_again() == first
    met = [first]
    for trial in range(4, 7):
        placer.trial_ended(TrialMsg(trial=trial, ok=True))
        met.append(placer.next())
    assert met == planned.training


class Kept(Generic[MessageT]):
    """An outlet keeping what the sim says (of the balls it placed, or stood for a trial)."""

    def __init__(self) -> None:
        self.placed: list[MessageT] = []

    def put(self, message: MessageT) -> MessageT:
        self.placed.append(message)
        return message


@contextmanager
def unstarted_sim(plan: RunPlan | None = None) -> Iterator[tuple[RigSim, Kept[BallPlacedMsg]]]:
    """An emulator never started (no sockets served), stepped by hand; what it places kept."""
    sim = RigSim(unserved_sim_config(plan=plan), TRUTH)
    kept: Kept[BallPlacedMsg] = Kept()
    sim.ball_out = kept  # type: ignore[assignment]
    try:
        yield sim, kept
    finally:
        sim.close()


def test_a_press_asked_in_the_step_its_last_one_ended_gets_its_rod() -> None:
    """The last press's record and the next press's ask reach the world thread in one step:
    the run's ball stands again first, the asked rod last (it was the other way round, and
    the next press met the run's ball)."""
    with unstarted_sim() as (sim, kept):
        sim.on_trial(TrialMsg(trial=1, ok=True))  # the run's ball, drawn when a trial ends
        sim.step(0.002)
        assert kept.placed[-1].trial is None
        sim.on_trial(TrialMsg(trial=2, ok=True, run_phase="radial-calibration"))
        press = PlacementMsg(
            whisker=5, angle_deg=0.0, chosen_by="routine", gain=0.0, radius_mm=66.0
        )
        sim.on_state(state(None, None, Phase.WAIT_BALL, press, trial=3))
        sim.step(0.002)
        last = kept.placed[-1]
        assert (last.whisker, last.trial) == (5, 3), kept.placed


def test_the_sim_says_which_asked_ball_it_stood_and_whether_its_whisker_meets_it_first() -> None:
    """An inner whisker fully protracted stands behind the outer ring: no spot on its shaft may
    be met before a neighbour's. The emulator stands the ball anyway but says so on
    `sim/ball_ready`, naming the touch it was asked for, as the operator's `ctl
    ball-unreachable` does; a touch it can give is said to be reachable."""
    with unstarted_sim() as (sim, _):
        ready: Kept[BallReadyMsg] = Kept()
        sim.ready_out = ready  # type: ignore[assignment]
        sim.world.first_met = lambda spot: (spot.whisker + 1) % TRUTH.count  # type: ignore[method-assign]
        sim.on_state(asking((6, 12.0), trial=4))
        sim.step(0.002)
        sim.world.first_met = met_as_asked  # type: ignore[method-assign]
        sim.on_state(asking((13, -6.0), trial=4))
        sim.step(0.002)
    said = [(r.trial, r.unreachable, r.placement) for r in ready.placed]
    assert [(trial, unreachable) for trial, unreachable, _ in said] == [(4, True), (4, False)]
    assert [(p.whisker, p.angle_deg) for _, _, p in said if p is not None] == [
        (6, 12.0),
        (13, -6.0),
    ]


def test_a_failed_trials_ball_is_met_once_more_then_the_sequence_goes_on() -> None:
    """Offline no trial fails, so a rig that moved on after a failure would meet the offline
    run's balls one trial late from there on; a ball that fails twice is left behind."""
    with unstarted_sim() as (sim, kept):
        outcomes = [True, False, True, False, False, True]
        for trial, ok in enumerate(outcomes, start=1):
            sim.on_trial(TrialMsg(trial=trial, ok=ok))
            sim.step(0.002)
        whiskers = [ball.whisker for ball in kept.placed]
        drawn = BallPlacer(RANDOM, TRUTH, sim.config.world.placing(), sim.config.seed + 1)
        sequence = [drawn.next().whisker + 1 for _ in range(4)]
        assert whiskers == [
            sequence[0],  # trial 1 ok: the next
            sequence[0],  # trial 2 failed: the same again
            sequence[1],  # its retry ok: the next
            sequence[1],  # trial 4 failed: the same again
            sequence[2],  # its retry failed too: move on
            sequence[3],
        ], (whiskers, sequence)


def balls_met(plan: RunPlan, trials: list[tuple[RunPhase, bool]]) -> list[tuple[int, float, float]]:
    """The ball each trial of a planned run meets (whisker, angle, fraction), the trials'
    records as given: the ball the emulator stood as it started, then the one each trial's end
    stood for the next."""
    stood: list[Placement] = []
    with unstarted_sim(plan) as (sim, _):
        stand = sim._stand

        def kept_standing(placement: Placement, *args: object) -> None:
            stood.append(placement)
            stand(placement, *args)

        sim._stand = kept_standing  # type: ignore[method-assign]
        sim._place_next_ball()  # as `start` does
        for trial, (run_phase, ok) in enumerate(trials, start=1):
            sim.on_trial(TrialMsg(trial=trial, ok=ok, run_phase=run_phase))
            sim.step(0.002)
    return [(s.whisker, s.angle_deg, s.fraction) for s in stood][: len(trials)]


def test_a_training_ball_left_behind_leaves_the_frozen_balls_where_they_were() -> None:
    """The orchestrator trains until `contacts` trials succeed: a training ball left behind (it
    failed twice) asks one ball more of the training. That was the plan's next ball, the first
    frozen one after the training: the eval-after trials met frozen balls 2, 3, ... and a new
    one, and the run's paired before/after orient error paired different balls (a demo in a
    full suite run, an orient refused twice at a singularity)."""
    trials: list[tuple[RunPhase, bool]] = [("eval-before", True)] * 3
    trials += [("train", ok) for ok in (True, False, False, True, True)]
    trials += [("eval-after", True)] * 3
    met = balls_met(RunPlan(contacts=3, eval_contacts=3), trials)
    assert met[8:] == met[:3], "the frozen balls after the training shifted"
    assert met[3] != met[4] == met[5] != met[6] != met[7], "a failed ball is met once more"


def test_a_frozen_ball_is_met_again_until_a_trial_succeeds_on_it() -> None:
    """The k-th successful frozen trial of each phase meets the k-th frozen ball, so after −
    before pairs the same ball: a failed frozen ball stands again (up to FROZEN_ATTEMPTS
    trials), not only once as a training ball does."""
    outcomes = [False] * (FROZEN_ATTEMPTS - 1) + [True, True]
    trials: list[tuple[RunPhase, bool]] = [("eval-before", ok) for ok in outcomes]
    trials += [("train", True)] * 2 + [("eval-after", True)] * 2
    met = balls_met(RunPlan(contacts=2, eval_contacts=2), trials)
    firsts = met[:FROZEN_ATTEMPTS]
    assert firsts == [met[0]] * FROZEN_ATTEMPTS, "the failed frozen ball stands again"
    before = [met[FROZEN_ATTEMPTS - 1], met[FROZEN_ATTEMPTS]]
    assert met[-2:] == before != met[-4:-2]


def test_a_frozen_ball_failed_every_attempt_is_left_behind_for_the_next() -> None:
    """A frozen ball no trial can meet (the camera never sees it, say) does not hold the run for
    ever: after FROZEN_ATTEMPTS failures the next frozen ball stands."""
    trials: list[tuple[RunPhase, bool]] = [("eval-before", False)] * FROZEN_ATTEMPTS
    trials += [("eval-before", True)]
    met = balls_met(RunPlan(contacts=2, eval_contacts=2), trials)
    assert met[:FROZEN_ATTEMPTS] == [met[0]] * FROZEN_ATTEMPTS
    assert met[FROZEN_ATTEMPTS] != met[0]


def test_a_late_world_step_stands_the_head_where_the_arm_was_at_its_own_time() -> None:
    """A world thread kept from the CPU catches up by stepping late: each step stands the head
    where the arm was at the step's own time, so the head sweeps its path 2 ms at a time and
    the whisker the path meets first is met first. (It stood the head where the arm is now: a
    catch-up jumped the head ahead in one step, and two whiskers met the ball in it.)"""
    with unstarted_sim() as (sim, _):
        start, quat, _ = sim.arm.pose()
        # Taken before the move starts: a thread kept from the CPU between the two (this tier
        # runs beside the rig's) would otherwise put every step later into the move than 2 ms
        # apart from its start (one such run ended 8.4 mm along, not within 6).
        began = time.monotonic()
        sim.arm.start_linear_move(start + np.array([0.0, 0.0, -20.0]), quat)
        times = [began + 0.002 * (i + 1) for i in range(25)]
        assert wait_until(lambda: time.monotonic() > times[-1] + 0.05, 5.0)
        heads = []
        for at in times:
            sim.step(0.002, at)
            heads.append(sim.world.head_position.copy())
        np.testing.assert_allclose(heads, [sim.arm.pose_at(at)[0] for at in times], atol=1e-9)
        speed_mm_s = sim.arm.config.default_tcp_speed_mm_s
        assert np.linalg.norm(np.diff(heads, axis=0), axis=1).max() <= speed_mm_s * 0.002 * 1.001
        assert np.linalg.norm(heads[-1] - start) < speed_mm_s * 0.06
