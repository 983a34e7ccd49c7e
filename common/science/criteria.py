"""How an active run chooses its touches, as a command line names it: light enough for a CLI's
start (the choosing itself, common/science/active.py, needs numpy)."""

from __future__ import annotations

from enum import StrEnum


class PlacementCriterion(StrEnum):
    """How an active run chooses its touches (common/science/active.py)."""

    # Two well-separated angles per whisker, then the touch a plan of several touches can least
    # do without (a learner without a posterior: coverage).
    PLAN = "plan"
    # The single touch of largest expected gain, each whisker once first (the first criterion).
    GREEDY = "greedy"
    # A uniformly random touch of the same grid, each whisker once first (a control).
    GRID_RANDOM = "grid_random"
    # The touch farthest from every touched estimate (what a point estimate can say).
    COVERAGE = "coverage"
