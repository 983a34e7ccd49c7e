"""Where the emulator stands the next ball: per the run's training protocol, which the
orchestrator announces on its state (`ctl start --protocol`), and per the sim's own config until
one is announced. Random and tapping balls are placed when a trial ends, for whichever comes
next; an active run's trial asks for its own ball on its state while it waits (where the learner
said, or anywhere for a frozen trial). Pure logic (no sockets, no zenoh)."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from bellabot.common.offline.experiment import (
    Placement,
    PlannedPhases,
    TrainingProtocol,
    evaluation_protocol,
    placements,
)
from bellabot.common.science.geometry import WhiskerArray
from bellabot.common.science.world import World
from bellabot.common.wire.messages import Phase, RunPhase, StateMsg, TrialMsg, whisker_index

logger = logging.getLogger("bellabot.sim")

# An emulator runs for ever: placements are drawn lazily from a sequence this long.
ENDLESS = 10**9
# Fractions along the shaft tried for an asked ball before standing it where a neighbour meets
# it first (each try is one first-protraction check, a few milliseconds).
ASKED_BALL_TRIES = 8
# Trials that meet a failed ball before it is left behind for the next. A training ball: twice
# (offline no trial fails; met once more, the rig meets the offline run's balls in step from
# there). A frozen ball: until a trial succeeds on it, up to this many, so that the k-th
# successful frozen trial of each phase meets the k-th frozen ball and after − before pairs the
# same ball; a ball no trial can meet (never seen, say) does not hold the run for ever.
TRAINING_ATTEMPTS = 2
FROZEN_ATTEMPTS = 4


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
        planned: PlannedPhases | None = None,
    ) -> None:
        """`planned`: the placements of a run planned ahead (`run_phases`), each handed out to
        the phase it was planned for while the rule stays the sim's own (the trials' records say
        which phase the run is in); the seed's sequence gives any more."""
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
        # The latest ball drawn for the run: a press of the radial routine interrupts the run
        # without drawing, and this ball stands again after each press, and after a failure.
        self._drawn: Placement | None = None
        # Whether the latest asked ball found no spot its whisker meets first (it stands anyway).
        self.unreachable = False
        self._planned = planned
        # Per phase of the run: its successful trials, and its balls left behind.
        self._met: Counter[RunPhase] = Counter()
        self._left: Counter[RunPhase] = Counter()
        # Failed trials in a row on the latest ball drawn.
        self._failures = 0
        self._spots: Iterator[Placement] = self._sequence(own)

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

    def trial_ended(self, record: TrialMsg) -> None:
        """A trial of the run ended (not a press of the radial routine): its ball is met, failed
        once more, or left behind (TRAINING_ATTEMPTS, FROZEN_ATTEMPTS)."""
        if record.ok:
            self._met[record.run_phase] += 1
            self._failures = 0
            return
        self._failures += 1
        attempts = TRAINING_ATTEMPTS if record.run_phase == "train" else FROZEN_ATTEMPTS
        if self._failures >= attempts:
            self._left[record.run_phase] += 1
            self._failures = 0

    def next(self) -> Placement:
        """The ball the next trial meets: the failed one again, else the plan's next for the
        phase the run is in, else the protocol's sequence's next."""
        self._follow_rule()
        self._fresh = True
        return self._next_spot()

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
            standing = self._standing
            spot = standing if fresh and standing is not None else self._next_spot()
            return replace(spot, moved=False) if spot is standing else spot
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
        """The run's latest ball, to stand again once a press of the radial routine is done
        (None before any was drawn): the run's sequence goes on where it was."""
        if self._drawn is None:
            return None
        self._fresh = True
        return self._take(self._drawn)

    def _next_spot(self) -> Placement:
        if self._failures and self._drawn is not None:
            return self._take(self._drawn)
        planned = self._planned_next()
        return self._take(planned) if planned is not None else next(self._spots)

    def _planned_next(self) -> Placement | None:
        """The plan's next ball for the phase the run is in (the first whose successful trials
        fall short), past those met and left behind; None past the plan."""
        plan = self._planned
        if plan is None:
            return None
        phases: list[tuple[RunPhase, list[Placement], int]] = [
            ("eval-before", plan.before, len(plan.before)),
            ("train", plan.training, plan.training_contacts),
            ("eval-after", plan.after, len(plan.after)),
        ]
        for phase, spots, target in phases:
            if self._met[phase] < target:
                index = self._met[phase] + self._left[phase]
                return spots[index] if index < len(spots) else None
        return None

    def _take(self, spot: Placement) -> Placement:
        self._standing = self._drawn = spot
        return spot

    def _follow_rule(self) -> None:
        rule = placement_rule(self.own, self.announced)
        if rule != self.rule:
            logger.info("ball placement now follows the run's protocol: %s", rule)
            self.rule = rule
            self._spots = self._sequence(rule)
            self._planned = None

    def _sequence(self, rule: PlacementRule) -> Iterator[Placement]:
        """The protocol's balls drawn ahead (an active run's unnamed ones are random)."""
        protocol = evaluation_protocol(rule.protocol)
        spots = placements(protocol, ENDLESS, self._truth, self._world, rule.taps, self._rng)
        return (self._take(spot) for spot in spots)
