"""Active placement: the next touch (whisker, whisk angle) where a contact is expected to teach
the map most.

A learner with a posterior (its registration says so: `Capabilities.posterior`) gives the
predictive covariance of its orient targets at every candidate touch (`touch_covariance`,
linearised at its current mean). The shipped criterion, `plan`, first gives every whisker two
well-separated angles (what separates a base offset from a bend, and what a posterior
linearised at the prior cannot see it needs), then plans the next `PLAN_HORIZON` touches jointly
on that covariance (each planned touch's update is fantasised: for a linear-Gaussian model it
does not depend on what the contact will say) and asks for the planned touch the rest of the
plan can least do without; it plans again after every contact, linearised there. `greedy` asks
for the single touch of largest gain (`touch_gains`), `grid_random` for a random one, both each
whisker once first. A learner without a posterior (the paper's filter, NLMS) gets the touch
whose map estimate is farthest from every estimate it has learned from: coverage, the best a
point estimate can say. On a rig, a touch another whisker met first is not asked for again.
Pure: no zenoh, no emulator. Why this design: docs/active-placement.md.
"""

from __future__ import annotations

import numpy as np

from bellabot.common.science.criteria import PlacementCriterion
from bellabot.common.science.cycle import CalibrationCycle
from bellabot.common.science.learners import posterior_of

# Candidate whisk angles per whisker, spanning the placement range.
CANDIDATE_ANGLES = 5
# Touches the plan chooses together once every whisker has its two design touches.
PLAN_HORIZON = 4
# A whisker's design touches are at least this fraction of the placement span apart.
DESIGN_SPREAD = 0.5
# Scores this close to the best (relative) are ties, broken at random.
TIE = 1e-9
# Whisk angles this close (°) name the same candidate (a touch named back over the wire).
SAME_ANGLE_DEG = 1e-6


class ActivePlacement:
    """Chooses each next touch among every whisker × CANDIDATE_ANGLES angles of the range."""

    def __init__(
        self,
        cycle: CalibrationCycle,
        placement_range_deg: float,
        rng: np.random.Generator,
        criterion: PlacementCriterion = PlacementCriterion.PLAN,
    ) -> None:
        self.cycle = cycle
        self.rng = rng
        self.criterion = criterion
        count = cycle.assumed.count
        angles = np.linspace(-placement_range_deg, placement_range_deg, CANDIDATE_ANGLES)
        self.whiskers = np.repeat(np.arange(count), len(angles))
        self.angles = np.tile(angles, count)
        self.estimates = cycle.assumed.assumed_tip(self.whiskers, self.angles)[:, :2]
        self.design_span_deg = DESIGN_SPREAD * 2.0 * placement_range_deg
        # Of the touches so far, only what the choice needs, so a run of any length keeps the
        # same: each candidate's distance to the nearest touched estimate, and each whisker's
        # lowest and highest touched angle (none yet: +inf, -inf).
        self.nearest_touch_mm = np.full(len(self.whiskers), np.inf)
        self.lowest_deg = np.full(count, np.inf)
        self.highest_deg = np.full(count, -np.inf)
        # On a rig: the touch last asked for, and the touches the rig could not give (another
        # whisker met their ball first), which are not asked for again.
        self.asked: int | None = None
        self.refused = np.zeros(len(self.whiskers), dtype=bool)

    @property
    def met(self) -> np.ndarray:
        """Which whiskers have been touched."""
        return np.isfinite(self.lowest_deg)

    @property
    def scoring(self) -> PlacementCriterion:
        """The criterion in force: a learner without a posterior can only be given coverage."""
        if self.criterion is PlacementCriterion.GRID_RANDOM:
            return self.criterion
        if posterior_of(self.cycle.learner) is None:
            return PlacementCriterion.COVERAGE
        return self.criterion

    def allowed(self) -> np.ndarray:
        """The candidates the criterion may ask for now. Until every whisker has been touched,
        only untouched ones (a posterior linearised at the prior is too sure of what the first
        touches taught); then, for the plan, each whisker's second design touch (an angle far
        enough from its first) before any other."""
        open_ = ~self.refused
        fresh = open_ & ~self.met[self.whiskers]
        if fresh.any():
            return fresh
        if self.scoring is PlacementCriterion.PLAN:
            spreading = open_ & self._spreading()
            if spreading.any():
                return spreading
        return open_ if open_.any() else np.ones(len(self.whiskers), dtype=bool)

    def _spreading(self) -> np.ndarray:
        """The candidates that would give a whisker short of its design span that span."""
        whiskers = self.whiskers
        reach = np.maximum(self.highest_deg[whiskers], self.angles)
        reach -= np.minimum(self.lowest_deg[whiskers], self.angles)
        short = self.highest_deg - self.lowest_deg < self.design_span_deg - TIE
        return short[whiskers] & (reach >= self.design_span_deg - TIE)

    def _most_moved(self, allowed: np.ndarray, bias: np.ndarray) -> np.ndarray:
        """Of the allowed candidates, those of the whisker whose learned correction (|bias|
        summed over its candidates, mm; every whisker has as many) is largest: the one its
        first touch moved most, where the posterior linearised before that touch is most
        wrong."""
        moved = np.bincount(self.whiskers, weights=np.hypot(bias[:, 0], bias[:, 1]))
        open_whiskers = np.unique(self.whiskers[allowed])
        first = open_whiskers[int(np.argmax(moved[open_whiskers]))]
        return allowed & (self.whiskers == first)

    def scores(self) -> np.ndarray:
        """How much each candidate is expected to teach on its own (larger is better): its gain
        (mm² of summed predictive variance) or, for coverage, its distance to the touches."""
        learner = posterior_of(self.cycle.learner)
        if learner is not None and self.scoring is not PlacementCriterion.COVERAGE:
            features = learner.features(self.estimates, self.whiskers, self.angles)
            return np.asarray(learner.touch_gains(features), dtype=float)
        if not self.met.any():
            return np.zeros(len(self.whiskers))
        return self.nearest_touch_mm.copy()

    def best(self) -> tuple[int, float]:
        """The candidate to ask for next (its index) and its own score; ties broken at
        random."""
        allowed = self.allowed()
        scoring = self.scoring
        if scoring is PlacementCriterion.GRID_RANDOM:
            pick = int(self.rng.choice(np.flatnonzero(allowed)))
            return pick, 0.0
        learner = posterior_of(self.cycle.learner)
        if scoring is PlacementCriterion.PLAN and learner is not None:
            features = learner.features(self.estimates, self.whiskers, self.angles)
            if (allowed & self._spreading()).any():
                allowed = self._most_moved(allowed, np.asarray(learner.bias(features)))
            predictive, noise = learner.touch_covariance(features)
            pick, gain = planned_touch(predictive, noise, allowed, PLAN_HORIZON, self.rng)
            return pick, gain
        scores = np.where(allowed, self.scores(), -np.inf)
        pick = _tied_best(scores, self.rng)
        return pick, float(scores[pick])

    def offered(self, pick: int) -> None:
        """The candidate a rig was asked to give (the learner service's answer to a query)."""
        self.asked = pick

    def choose(self) -> tuple[int, float]:
        """The next touch, (0-based whisker, whisk angle °), taken as met where asked (offline,
        a ball is always met by the whisker it was placed for)."""
        pick, _ = self.best()
        whisker, angle = int(self.whiskers[pick]), float(self.angles[pick])
        self._touch(self.estimates[pick], whisker, angle)
        return whisker, angle

    def refuse(self, whisker: int, angle_deg: float) -> bool:
        """A touch (0-based whisker) the rig says it cannot give, before any contact: never
        asked for again. False if it is no candidate."""
        match = np.flatnonzero(
            (self.whiskers == whisker) & (np.abs(self.angles - angle_deg) <= SAME_ANGLE_DEG)
        )
        if not len(match):
            return False
        self.refused[match] = True
        if self.asked is not None and self.asked in match:
            self.asked = None
        return True

    def touched_at(self, whisker: int, angle_deg: float) -> None:
        """A contact the learner learned from (0-based whisker): on a rig, the whisker that met
        the ball, wherever it was asked for. Another whisker than the one asked for: the
        touch asked for is refused from then on."""
        if self.asked is not None and int(self.whiskers[self.asked]) != whisker:
            self.refused[self.asked] = True
        self.asked = None
        self._touch(self.cycle.assumed.assumed_tip(whisker, angle_deg)[:2], whisker, angle_deg)

    def _touch(self, estimate: np.ndarray, whisker: int, angle_deg: float) -> None:
        gaps = np.linalg.norm(self.estimates - estimate, axis=1)
        np.minimum(self.nearest_touch_mm, gaps, out=self.nearest_touch_mm)
        self.lowest_deg[whisker] = min(self.lowest_deg[whisker], angle_deg)
        self.highest_deg[whisker] = max(self.highest_deg[whisker], angle_deg)

    @property
    def chosen_by(self) -> str:
        """How the learner's candidates are scored: "variance" or "coverage"."""
        return "variance" if self.scoring is not PlacementCriterion.COVERAGE else "coverage"


def planned_touch(
    predictive: np.ndarray,
    noise: np.ndarray,
    allowed: np.ndarray,
    horizon: int,
    rng: np.random.Generator,
) -> tuple[int, float]:
    """Plan `horizon` touches among the allowed candidates (`touch_plan`) and name the one the
    others can least do without, with its own gain now (mm², both axes).

    `predictive`: the targets' predictive covariance at the m candidates, (m, d, m, d);
    `noise`: one contact's (d, d)."""
    count, axes = predictive.shape[:2]
    flat = predictive.reshape(count * axes, count * axes)
    plan, needs = touch_plan(flat, noise, allowed, horizon, rng)
    pick = plan[int(np.argmax(needs))]
    # A learner whose axes share one covariance (d = 1) removes its variance from both.
    return pick, 2.0 / axes * float(gains_of(flat, noise)[pick])


def touch_plan(
    covariance: np.ndarray,
    noise: np.ndarray,
    allowed: np.ndarray,
    horizon: int,
    rng: np.random.Generator,
) -> tuple[list[int], list[float]]:
    """`horizon` allowed candidates chosen for the predictive variance they remove together
    from the flat (m d, m d) covariance: greedily on fantasised updates, then each exchanged
    for the candidate that adds most given the rest, where that adds more (one pass of
    Fedorov's exchange); and each one's need, what it adds given the rest."""

    def gains_after(plan: list[int]) -> np.ndarray:
        """Each candidate's gain after the plan's touches; -inf where not allowed or planned."""
        gains = np.where(allowed, gains_of(conditioned(covariance, noise, plan), noise), -np.inf)
        gains[plan] = -np.inf
        return gains

    plan: list[int] = []
    for _ in range(min(horizon, int(allowed.sum()))):
        plan.append(_tied_best(gains_after(plan), rng))
    needs, swapped = [], False
    for slot in range(len(plan)):
        gains = gains_after(_without(plan, slot))
        challenger = _tied_best(gains, rng)
        if gains[challenger] > gains[plan[slot]] * (1.0 + TIE):
            plan[slot], swapped = challenger, True
        needs.append(float(gains[plan[slot]]))
    if swapped:
        needs = [float(gains_after(_without(plan, slot))[t]) for slot, t in enumerate(plan)]
    return plan, needs


def _without(plan: list[int], slot: int) -> list[int]:
    return plan[:slot] + plan[slot + 1 :]


def gains_of(covariance: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Per candidate, the summed predictive variance (per axis observed) one contact there
    removes from the targets at every candidate: trace(C_b (C_bb + R)⁻¹ C_bᵀ), for the flat
    (m d, m d) covariance and one contact's (d, d) noise."""
    axes = noise.shape[0]
    count = covariance.shape[0] // axes
    cross = covariance.reshape(count * axes, count, axes).transpose(1, 0, 2)
    blocks = covariance.reshape(count, axes, count, axes)
    own = blocks[np.arange(count), :, np.arange(count), :]
    inverse = np.linalg.inv(own + noise)
    return np.sum((cross @ inverse) * cross, axis=(1, 2))


def conditioned(covariance: np.ndarray, noise: np.ndarray, touches: list[int]) -> np.ndarray:
    """The covariance after one contact at each of the touches (whatever they will say)."""
    if not touches:
        return covariance
    axes = noise.shape[0]
    rows = (np.asarray(touches)[:, None] * axes + np.arange(axes)).ravel()
    cross = covariance[:, rows]
    joint = covariance[np.ix_(rows, rows)] + np.kron(np.eye(len(touches)), noise)
    return covariance - cross @ np.linalg.solve(joint, cross.T)


def _tied_best(scores: np.ndarray, rng: np.random.Generator) -> int:
    top = scores.max()
    tied = np.flatnonzero(scores >= top - TIE * max(abs(top), 1.0))
    return int(tied[rng.integers(len(tied))])
