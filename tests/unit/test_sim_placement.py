"""The emulator places the next ball per the run's protocol, which the orchestrator announces on
its state; until it has announced one, per the sim's own config. As pure logic, no sockets."""

from __future__ import annotations

import itertools
from typing import get_args

import numpy as np

from bellabot.common.offline.experiment import (
    RIG_PROTOCOLS,
    TrainingProtocol,
    WorldParams,
    placements,
)
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.wire.messages import Phase, StateMsg, TrainingProtocolName
from bellabot.services.sim.placement import BallPlacer, PlacementRule, placement_rule

TRUTH = WhiskerArray.from_spec(load_array_spec())
RANDOM = PlacementRule.of(TrainingProtocol.RANDOM, 15)
SEED = 3


def state(protocol: str | None, taps: int | None) -> StateMsg:
    return StateMsg(
        phase=Phase.RESET,
        trial=1,
        contacts_target=10,
        contacts_done=1,
        failed_trials=0,
        t_ns=1,
        protocol=protocol,
        taps=taps,
    )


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
    assert set(get_args(TrainingProtocolName)) == {protocol.value for protocol in RIG_PROTOCOLS}
