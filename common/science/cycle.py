"""One calibration cycle, written once: for a contact, propose where to orient (the map's
estimate plus the learner's bias); from the orient's error, learn.

The offline experiment, the learner service, the demo's evaluation and the report's replay all
drive this object, so what the rig learns on the wire is what a replay of its records learns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import WhiskerArray
from bellabot.common.science.learners.base import Learner


@dataclass(frozen=True)
class Proposal:
    """What the cycle proposes for one contact (whisker 0-based; mm in the camera plane)."""

    whisker: int
    angle_deg: float
    estimate: np.ndarray
    features: np.ndarray
    bias: np.ndarray
    target: np.ndarray


class CalibrationCycle:
    """The map's belief and a learner, one contact at a time."""

    def __init__(self, belief: Belief | WhiskerArray, learner: Learner) -> None:
        self.assumed = belief.assumed() if isinstance(belief, Belief) else belief
        self.learner = learner

    def propose(
        self,
        whisker: int,
        angle_deg: float,
        estimate: np.ndarray | list[float] | None = None,
        fraction: float | None = None,
    ) -> Proposal:
        """The orient target for a contact on whisker (0-based) at angle_deg. `estimate` is the
        map's, when it was made elsewhere (the map service's, a record's); else the assumed tip.
        `fraction` is where along the shaft the contact was estimated (None: the tip), for the
        learners that model each shaft. A learner that cannot code the estimate raises
        ValueError."""
        if estimate is None:
            xy = self.assumed.assumed_tip(np.array(whisker), np.array(angle_deg))[:2]
        else:
            xy = np.asarray(estimate, dtype=float)
        features = self.learner.features(xy, whisker, angle_deg, fraction)
        bias = self.learner.bias(features)
        return Proposal(whisker, angle_deg, xy, features, bias, xy + bias)

    def learn(self, proposal: Proposal, error_mm: np.ndarray | list[float]) -> None:
        """One learning step from the orient's error for that proposal (mm, centre − ball)."""
        self.learner.learn(proposal.features, np.asarray(error_mm, dtype=float))
