"""The paper's claims (Figs 6-9), reproduced by the offline experiment.

Each claim averages a few seeds so that it tests the science, not one lucky draw; thresholds are
the claims' own words (falls, less than, more uniform), not tuned constants.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from bellabot.common.offline.experiment import (
    ExperimentConfig,
    ExperimentResult,
    TrainingProtocol,
    WorldParams,
    run_experiment,
)
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.morph import MorphType
from bellabot.common.science.pointing import OrientModel, ideal_map_point

SEEDS = (0, 1, 2)
TRUTH = WhiskerArray.from_spec(load_array_spec())


@cache
def run(
    morph: MorphType | None,
    protocol: TrainingProtocol = TrainingProtocol.RANDOM,
    contacts: int = 300,
    seed: int = 0,
    orient: OrientModel = OrientModel.POINT,
    beta: float = 0.5,
) -> ExperimentResult:
    config = ExperimentConfig(
        morph=morph,
        protocol=protocol,
        contacts=contacts,
        seed=seed,
        beta=beta,
        world=WorldParams(orient=orient),
    )
    return run_experiment(config, TRUTH)


def mean_ratio(group: str, **kwargs) -> float:
    """Final / initial RMS map error of a group, averaged over seeds."""
    results = [run(seed=seed, **kwargs) for seed in SEEDS]
    return float(np.mean([r.final_rms[group] / r.initial_rms[group] for r in results]))


def mean_final(group: str, **kwargs) -> float:
    return float(np.mean([run(seed=seed, **kwargs).final_rms[group] for seed in SEEDS]))


@pytest.mark.parametrize("protocol", list(TrainingProtocol))
@pytest.mark.parametrize("morph", list(MorphType))
def test_map_error_falls_for_every_morph_and_protocol(
    morph: MorphType, protocol: TrainingProtocol
) -> None:
    for seed in SEEDS:
        result = run(morph, protocol, seed=seed)
        assert result.final_rms["all"] < result.initial_rms["all"]
    assert mean_ratio("all", morph=morph, protocol=protocol) < 0.9


@pytest.mark.parametrize("protocol", list(TrainingProtocol))
def test_random_translation_falls_less_than_uniform_morphs(protocol: TrainingProtocol) -> None:
    type4 = mean_ratio("all", morph=MorphType.RANDOM_TRANSLATE, protocol=protocol)
    for morph in (MorphType.EXPAND, MorphType.ROTATE, MorphType.EXPAND_ROTATE):
        assert type4 > mean_ratio("all", morph=morph, protocol=protocol)


def test_outer_circle_falls_less_than_inner_under_uniform_expansion() -> None:
    # Type 1 offsets every base by the same 30 mm, so both circles start alike.
    assert mean_ratio("outer", morph=MorphType.EXPAND) > mean_ratio("inner", morph=MorphType.EXPAND)


@pytest.mark.parametrize("morph", list(MorphType))
def test_outer_circle_keeps_more_residual_than_inner(morph: MorphType) -> None:
    assert mean_final("outer", morph=morph) > mean_final("inner", morph=morph)


@pytest.mark.parametrize("morph", list(MorphType))
def test_the_outer_residual_comes_from_pointing_at_a_fixed_depth(morph: MorphType) -> None:
    """Control: orienting by translation makes the fixed depth a mere rescaling. The outer
    circle's residual then shrinks markedly while the inner circle's barely moves: the
    depth-dependent pointing non-linearity, not the layout, is what the outer circle keeps."""
    pointed_outer = mean_final("outer", morph=morph, orient=OrientModel.POINT)
    translated_outer = mean_final("outer", morph=morph, orient=OrientModel.TRANSLATE)
    pointed_inner = mean_final("inner", morph=morph, orient=OrientModel.POINT)
    translated_inner = mean_final("inner", morph=morph, orient=OrientModel.TRANSLATE)
    assert translated_outer < 0.75 * pointed_outer
    assert abs(translated_inner - pointed_inner) < 0.15 * pointed_inner


def test_bent_whisker_is_learned_where_it_really_touches() -> None:
    """Fig 9: with no morph at all, whisker 8's estimate leaves the straight-shaft assumption
    and moves to where its bent shaft really is."""
    whisker = 7
    rest = np.zeros(1)
    bent_truth = ideal_map_point(TRUTH.true_tip(np.array([whisker]), rest), TRUTH.orient_depth_mm)[
        0
    ]
    straight = ideal_map_point(TRUTH.assumed_tip(np.array([whisker]), rest), TRUTH.orient_depth_mm)[
        0
    ]
    for seed in SEEDS:
        result = run(None, contacts=600, seed=seed)
        assert result.final_whisker_error[whisker] < 0.6 * result.initial_whisker_error[whisker]
        final = result.rest_estimates[-1, whisker]
        assert np.linalg.norm(final - bent_truth) < np.linalg.norm(final - straight)


def test_random_protocol_calibrates_more_uniformly_than_tapping() -> None:
    """Part-way through a run (150 contacts) tapping has left whole regions untouched."""

    def spread(protocol: TrainingProtocol) -> float:
        errors = [run(MorphType.EXPAND_ROTATE, protocol, contacts=150, seed=s) for s in SEEDS]
        return float(
            np.mean(
                [np.std(r.final_whisker_error) / np.mean(r.final_whisker_error) for r in errors]
            )
        )

    assert spread(TrainingProtocol.RANDOM) < spread(TrainingProtocol.TAPPING)


def test_zero_learning_rate_changes_nothing() -> None:
    result = run(MorphType.EXPAND_ROTATE, beta=0.0, contacts=50)
    assert not result.final_weights.any()
    assert np.array_equal(result.final_whisker_error, result.initial_whisker_error)
    assert all(t.rms_mm == result.initial_rms for t in result.trials)


def test_expanded_and_rotated_map_calibrates_to_a_quarter() -> None:
    """The bar the offline experiment was built to: morph 3, random, 300 contacts ends at most
    a quarter of the initial."""
    result = run(MorphType.EXPAND_ROTATE, TrainingProtocol.RANDOM, contacts=300, seed=0)
    assert result.final_rms["all"] <= 0.25 * result.initial_rms["all"]


def test_same_seed_same_run() -> None:
    config = ExperimentConfig(morph=MorphType.RANDOM_TRANSLATE, contacts=40, seed=9)
    first, second = run_experiment(config, TRUTH), run_experiment(config, TRUTH)
    assert np.array_equal(first.final_weights, second.final_weights)
