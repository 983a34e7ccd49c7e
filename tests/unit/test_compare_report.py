"""The calibration report states a verdict only where the rows bear it out: fed hand-made rows
where a claim holds, the report makes it; fed rows where it is false, the report does not, and
says what does hold instead."""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import pytest

from bellabot.common.offline.scenarios import SCENARIO_NAMES
from bellabot.common.science.learners import LEARNER_NAMES
from bellabot.services.study.report import render_markdown
from bellabot.services.study.runs import ABLATION, ABLATION_SCENARIOS

FIGURES = {"curves": "c.png", "finals": "f.png", "recovery": "r.png"}
SEEDS = (0, 1)
FLOOR_MM = 4.0
NOISE_FLOOR_MM = 20.0
# Final map error (mm) per learner where every verdict of the report holds.
FINALS = {"paper": 15.0, "polar": 9.0, "rbf": 9.0, "nlms": 15.1, "affine": 20.0, "geometry": 4.2}
NOISE_FINALS = {"paper": 22, "polar": 19, "rbf": 19, "nlms": 22, "affine": 28, "geometry": 20.5}
DRIFT_FINALS = {"paper": 13, "polar": 11, "rbf": 11, "nlms": 13, "affine": 15, "geometry": 9}
MILESTONES = {"paper": (30, 100), "affine": (3, None), "geometry": (2, 5)}
ABLATION_FINALS = (13.0, 11.0)


def row(learner: str, scenario: str, seed: int) -> dict[str, Any]:
    finals = {"noise": NOISE_FINALS, "drift": DRIFT_FINALS}.get(scenario, FINALS)
    floor = NOISE_FLOOR_MM if scenario == "noise" else FLOOR_MM
    to_50, to_90 = MILESTONES.get(learner, (20, 60))
    fields: dict[str, Any] = {
        "learner": learner,
        "scenario": scenario,
        "seed": seed,
        "contacts": 300,
        "initial_rms_mm": 31.0 if learner == "geometry" else 30.0,
        "final_rms_mm": float(finals[learner]),
        "final_outer_mm": 1.1 * finals[learner],
        "spread_floor_mm": floor,
        "spread_floor_outer_mm": 1.2 * floor,
        "contacts_to_50pct": to_50,
        "contacts_to_90pct": to_90,
    }
    if learner == "geometry":
        fields["forgotten"] = 0
    if scenario == "replaced":
        recovered = 13 if learner == "geometry" else None
        fields.update(
            recovery_contacts=recovered,
            recovery_touches=1 if recovered else None,
            first_touch_after_change=13,
            whisker_error_before_mm=5.0,
            whisker_error_after_mm=20.0,
            whisker_error_final_mm=5.0 if recovered else 12.0,
        )
    return fields


def result() -> dict[str, Any]:
    """compare.json as the study writes it, from the hand-made rows above."""
    ablation = [
        {
            "variant": label,
            "scenario": scenario,
            "seed": seed,
            "final_rms_mm": final,
            "final_outer_mm": final,
        }
        for (label, _, _), final in zip(ABLATION[:-1], ABLATION_FINALS, strict=True)
        for scenario in ABLATION_SCENARIOS
        for seed in SEEDS
    ]
    return {
        "rows": [
            row(learner, scenario, seed)
            for scenario in SCENARIO_NAMES
            for seed in SEEDS
            for learner in LEARNER_NAMES
        ],
        "settings": {
            "learners": list(LEARNER_NAMES),
            "scenarios": list(SCENARIO_NAMES),
            "seeds": list(SEEDS),
            "contacts": 300,
            "beta": 0.5,
            "array": "bellabot-20",
            "orient_depth_mm": 100.0,
            "seconds": 1.0,
        },
        "ablation": ablation,
        "orient_gain": {"inner": 0.77, "outer": 0.43},
        "whiskers": 20,
        "outer_whiskers": list(range(9, 21)),
        "morph4_crossings": {"0": 3, "1": 2},
    }


Rows = list[dict[str, Any]]


def setting(field: str, value: Any, learner: str, *scenarios: str) -> Callable[[dict], None]:
    def change(study: dict[str, Any]) -> None:
        for fields in study["rows"]:
            if fields["learner"] == learner and fields["scenario"] in scenarios:
                fields[field] = value

    return change


def ablation_step_costs(study: dict[str, Any]) -> None:
    for fields in study["ablation"]:
        if fields["variant"] == ABLATION[1][0]:
            fields["final_rms_mm"] = 16.0


def outer_floor_below_all(study: dict[str, Any]) -> None:
    for fields in study["rows"]:
        fields["spread_floor_outer_mm"] = 0.9 * fields["spread_floor_mm"]


CLAIMS = [
    pytest.param(
        "NLMS changes nothing that matters",
        setting("final_rms_mm", 18.0, "nlms", "morph2"),
        "NLMS differs from the paper's filter",
        id="nlms-same",
    ),
    pytest.param(
        "Why the geometry learner wins",
        setting("final_rms_mm", 10.0, "geometry", "morph3"),
        "not on morph3",
        id="geometry-wins",
    ),
    pytest.param(
        "it ends near the spread floor wherever the head holds still",
        setting("final_rms_mm", 10.0, "geometry", "morph3"),
        "near the spread floor on morph1, morph2, morph4, bent",
        id="geometry-at-floor",
    ),
    pytest.param(
        "In the ablation each ingredient pays",
        ablation_step_costs,
        "In the ablation not every ingredient pays",
        id="ablation",
    ),
    pytest.param(
        "every learner lags the moving truth",
        setting("final_rms_mm", 4.1, "geometry", "drift"),
        "geometry ends near the drooped head's floor",
        id="drift-lag",
    ),
    pytest.param(
        "The affine baseline wins nowhere",
        setting("final_rms_mm", 3.0, "affine", "morph1"),
        "The affine baseline wins somewhere: morph1 final error 3.0 mm",
        id="affine-nowhere",
    ),
    pytest.param(
        "a likely reason why morph 4 stays well above its floor",
        setting("final_rms_mm", 4.3, "rbf", "morph4"),
        "rbf ends morph 4 within",
        id="morph4-above-floor",
    ),
    pytest.param(
        "so crossings cost it nothing",
        setting("final_rms_mm", 8.0, "geometry", "morph4"),
        "The geometry learner knows which whisker touched; it ends morph 4 at 8.0 mm",
        id="crossings-free",
    ),
    pytest.param(
        "Met by geometry",
        setting("recovery_contacts", None, "geometry", "replaced"),
        "No learner meets every part of the target",
        id="target-met",
    ),
    pytest.param(
        "most of it the outer circle's",
        outer_floor_below_all,
        "spread floor (all whiskers) is",
        id="outer-floor",
    ),
    pytest.param(
        "The learners of the estimate have shrunk their uncertainty",
        setting("recovery_contacts", 10, "rbf", "replaced"),
        "rbf recovers within 20 contacts",
        id="estimate-learners-slow",
    ),
]


@pytest.mark.parametrize(("claim", "falsify", "instead"), CLAIMS)
def test_a_verdict_is_stated_only_where_the_rows_bear_it_out(
    claim: str, falsify: Callable[[dict], None], instead: str
) -> None:
    study = result()
    assert claim in render_markdown(study, FIGURES), "the claim holds on the hand-made rows"
    false = copy.deepcopy(study)
    falsify(false)
    report = render_markdown(false, FIGURES)
    assert claim not in report
    assert instead in report
