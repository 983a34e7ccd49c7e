"""The active-placement study's rules (services/study/active.py), on figures made up for the
purpose: its plan loads, its metrics are the plan's, and each rule says held only where it
holds for every posterior learner."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from bellabot.services.study.active import (
    ACTIVE,
    RANDOM,
    ActivePlan,
    RunMetrics,
    contacts_to_reach,
    early_mean,
    filled,
    judge_ratios,
    judge_rig,
    plan_cells,
    rig_figures,
)

pytestmark = pytest.mark.unit

STUDY = Path(__file__).resolve().parents[2] / "studies" / "active-placement"


def shipped_plan() -> ActivePlan:
    return ActivePlan.model_validate(tomllib.loads((STUDY / "plan.toml").read_text()))


def test_the_committed_plan_loads_and_names_every_run_it_needs() -> None:
    plan = shipped_plan()
    cells = plan_cells(plan)
    posterior = len(plan.learners.posterior) * len(plan.criteria.compare)
    point = len(plan.learners.point) * 2
    runs = plan.seeds.offline.count * len(plan.runs.morphs) * 2
    assert len(cells) == (posterior + point) * runs
    assert len(set(cells)) == len(cells)


def test_a_contact_the_camera_missed_keeps_the_error_before_it() -> None:
    np.testing.assert_array_equal(filled([5.0, None, 3.0, None]), [5.0, 5.0, 3.0, 3.0])


def test_the_reach_is_the_first_contact_at_or_below_the_target_else_one_past_the_run() -> None:
    curve = np.array([9.0, 7.0, 4.0, 5.0, 3.0])
    assert contacts_to_reach(curve, 4.0) == 3
    assert contacts_to_reach(curve, 1.0) == 6
    assert early_mean(np.arange(100.0)) == pytest.approx(24.5)


def table(ratio_by_learner: dict[str, float]) -> dict:
    """Runs on three seeds where active's early mean is the given ratio of random's."""
    out = {}
    for learner, ratio in ratio_by_learner.items():
        for seed in range(3):
            base = 10.0 + seed
            for criterion, factor in ((ACTIVE, ratio), (RANDOM, 1.0), ("grid_random", 1.0)):
                out[(learner, criterion, seed, 3)] = RunMetrics(base * factor, 100, 4.0, 2.0)
    return out


def test_a_rule_holds_only_where_it_holds_for_every_posterior_learner() -> None:
    plan = shipped_plan()
    learners = dict.fromkeys(plan.learners.posterior, 0.6)
    (a1, *_) = judge_ratios(plan, table(learners))
    assert a1.held is True
    learners[plan.learners.posterior[-1]] = 0.75
    (a1, *_) = judge_ratios(plan, table(learners))
    assert a1.held is False
    assert "did not hold" in a1.details[-1]


def test_the_rig_rule_needs_every_run_to_meet_and_the_queries_p99_within_bound(
    tmp_path: Path,
) -> None:
    plan = shipped_plan()
    records = [
        {"run_phase": "train", "ok": True, "whisker": w, "placement": {"whisker": a},
         "placement_query_s": 0.004}
        for w, a in [(1, 1)] * 9 + [(2, 3)]
    ] + [{"run_phase": "eval-after", "ok": True, "whisker": 4, "placement": None}]  # fmt: skip
    (tmp_path / "records.jsonl").write_text("\n".join(json.dumps(r) for r in records))
    figures = rig_figures(tmp_path)
    assert (figures["training"], figures["met"]) == (10, 9)
    assert judge_rig(plan, [{"seed": 1, **figures}], []).held is True
    slow = {**figures, "query_ms": [4.0] * 98 + [80.0, 90.0]}
    assert judge_rig(plan, [{"seed": 1, **slow}], []).held is False
    missed = {**figures, "met": 8}
    assert judge_rig(plan, [{"seed": 1, **missed}], []).held is False
    assert judge_rig(plan, [], ["seed 1: demo exited 1"]).held is None
