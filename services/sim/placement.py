"""Where the emulator stands the next ball: per the run's training protocol, which the
orchestrator announces on its state (`ctl start --protocol`), and per the sim's own config until
one is announced. Random and tapping balls are placed when a trial ends, for whichever comes
next; an active run's trial asks for its own ball on its state while it waits (where the learner
said, or anywhere for a frozen trial). Pure logic (no sockets, no zenoh)."""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from bellabot.common.offline.experiment import (
    Placement,
    TrainingProtocol,
    evaluation_protocol,
    placements,
)
from bellabot.common.science.geometry import WhiskerArray
from bellabot.common.science.world import World
from bellabot.common.wire.messages import Phase, StateMsg, whisker_index

logger = logging.getLogger("bellabot.sim")

# An emulator runs for ever: placements are drawn lazily from a sequence this long.
ENDLESS = 10**9
# Fractions along the shaft tried for an asked ball before standing it where a neighbour meets
# it first (each try is one first-protraction check, a few milliseconds).
ASKED_BALL_TRIES = 8


@dataclass(frozen=True)
class PlacementRule:
    """A protocol and its taps (random places another whisker every time: no taps)."""

    protocol: TrainingProtocol
    taps: int

    @classmethod
    def of(cls, protocol: TrainingProtocol | str, taps: int) -> PlacementRule:
        protocol = TrainingProtocol(protocol)
        return cls(protocol, taps if protocol is TrainingProtocol.TAPPING else 1)

    def __str__(self) -> str:
        if self.protocol is TrainingProtocol.TAPPING:
            return f"tapping ({self.taps} contacts per ball position)"
        return self.protocol.value


def placement_rule(own: PlacementRule, announced: StateMsg | None) -> PlacementRule:
    """The rule the next ball follows: the run's, once the orchestrator has announced one (its
    taps, or the sim's if it gave none); until then the sim's own."""
    if announced is None or announced.protocol is None:
        return own
    taps = announced.taps if announced.taps is not None else own.taps
    return PlacementRule.of(announced.protocol, taps)


class BallPlacer:
    """The next placement under the rule in force. While the rule stays the sim's own, the
    sequence is exactly the one its seed always gave; a new rule starts that protocol afresh
    from the same random stream."""

    def __init__(
        self,
        own: PlacementRule,
        truth: WhiskerArray,
        world: World,
        seed: int,
        planned: Sequence[Placement] = (),
    ) -> None:
        """`planned`: the placements of a run planned ahead (`run_placements`), handed out
        first while the rule stays the sim's own; the seed's sequence follows them."""
        self.own = own
        self.rule = own
        self.announced: StateMsg | None = None
        self._truth = truth
        self._world = world
        self._rng = np.random.default_rng(seed)
        # The ball standing, and whether a trial has met it yet (an active run's first frozen
        # trial meets the ball placed at start, as the offline run's first frozen contact).
        self._standing: Placement | None = None
        self._fresh = False
        # The latest ball drawn from the sequence: a press of the radial routine interrupts the
        # sequence without drawing from it, and this ball stands again after each press (and
        # once after a failed trial).
        self._drawn: Placement | None = None
        # Whether the latest asked ball found no spot its whisker meets first (it stands anyway).
        self.unreachable = False
        self._spots: Iterator[Placement] = itertools.chain(
            (self._take(spot) for spot in planned), self._sequence(own)
        )

    def follow(self, state: StateMsg) -> None:
        """The orchestrator's latest state: its run's protocol rules the next placement."""
        self.announced = state

    def at_trial_end(self) -> bool:
        """Whether a ball is placed when a trial ends (an active run's trials ask for theirs)."""
        return placement_rule(self.own, self.announced).protocol is not TrainingProtocol.ACTIVE

    def asks(self, state: StateMsg) -> bool:
        """Whether this state asks for a ball now: a trial waiting for the ball it names (an
        active run's, or a press of the radial routine), or any trial of an active run."""
        if state.phase is not Phase.WAIT_BALL:
            return False
        active = placement_rule(self.own, state).protocol is TrainingProtocol.ACTIVE
        return active or state.placement is not None

    def next(self) -> Placement:
        """The next ball of the protocol's sequence."""
        self._follow_rule()
        self._fresh = True
        return next(self._spots)

    def asked(self, state: StateMsg, first_met: Callable[[Placement], int | None]) -> Placement:
        """The ball a waiting trial asks for: at the touch its state names, somewhere in the
        world's contact fractions where the asked whisker meets it before any neighbour does
        (`first_met`, up to ASKED_BALL_TRIES draws, as an operator slides the ball along the
        shaft); a press of the radial routine: at the rod's radius. For an active run's frozen
        trial (no touch named): the next of the random sequence, or the ball already standing
        if no trial has met it yet (`moved` False: leave it where it is). `unreachable` says
        whether no draw suited."""
        self._follow_rule()
        asked, fresh = state.placement, self._fresh
        self._fresh = False
        self.unreachable = False
        if asked is not None and asked.whisker > self._truth.count:
            logger.warning("no whisker %d to place a ball for: placing one anywhere", asked.whisker)
            asked = None
        if asked is None:
            if fresh and self._standing is not None:
                spot = self._standing
                return Placement(spot.whisker, spot.angle_deg, spot.fraction, moved=False)
            return self._take(next(self._spots))
        whisker = whisker_index(asked.whisker)
        if asked.radius_mm is not None:
            fraction = min(asked.radius_mm / float(self._truth.lengths[whisker]), 1.0)
            self._standing = Placement(whisker, asked.angle_deg, fraction, True)
            return self._standing
        world = self._world
        for _ in range(ASKED_BALL_TRIES):
            fraction = self._rng.uniform(world.contact_fraction_min, world.contact_fraction_max)
            self._standing = Placement(whisker, asked.angle_deg, float(fraction), True)
            if first_met(self._standing) == whisker:
                return self._standing
        logger.info(
            "no ball for whisker %d at %+.1f° that it meets first: placing it anyway (said)",
            asked.whisker,
            asked.angle_deg,
        )
        self.unreachable = True
        return self._standing

    def drawn_again(self) -> Placement | None:
        """The sequence's latest ball, to stand again once a press of the radial routine is
        done, or for a failed trial's retry (None before any was drawn): the run's sequence
        goes on where it was."""
        if self._drawn is None:
            return None
        self._fresh = True
        return self._take(self._drawn)

    def _take(self, spot: Placement) -> Placement:
        self._standing = self._drawn = spot
        return spot

    def _follow_rule(self) -> None:
        rule = placement_rule(self.own, self.announced)
        if rule != self.rule:
            logger.info("ball placement now follows the run's protocol: %s", rule)
            self.rule = rule
            self._spots = self._sequence(rule)

    def _sequence(self, rule: PlacementRule) -> Iterator[Placement]:
        """The protocol's balls drawn ahead (an active run's unnamed ones are random)."""
        protocol = evaluation_protocol(rule.protocol)
        spots = placements(protocol, ENDLESS, self._truth, self._world, rule.taps, self._rng)
        return (self._take(spot) for spot in spots)
