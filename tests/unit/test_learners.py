"""The learner registry and every learner: the sign of learning, error falling on morph 3, state
files that round-trip, and the scenarios' changing truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bellabot.common.offline.experiment import ExperimentConfig, TrainingProtocol, run_experiment
from bellabot.common.offline.scenarios import (
    DROOP_END_MM,
    REPLACED_WHISKER,
    REPLACEMENT_BEND_MM,
    SCENARIO_NAMES,
    UnknownScenarioError,
    change_contact,
    get_scenario,
)
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.learners import (
    LEARNER_NAMES,
    NlmsFilter,
    UnknownLearnerError,
    make_learner,
)
from bellabot.common.science.learners.base import (
    LearnerStateError,
    read_state,
    save_state,
)
from bellabot.common.science.learners.paper import AdaptiveFilter
from bellabot.common.science.morph import MorphType
from bellabot.common.science.pointing import OrientModel, ideal_map_point, map_miss, orient_error
from bellabot.common.science.sensory_map import MapParams

TRUTH = WhiskerArray.from_spec(load_array_spec())
DEPTH = TRUTH.orient_depth_mm


# A whisker and whisk angle for learners that model each whisker (the others ignore them).
WHISKER, ANGLE = 4, 10.0


def build(name: str, beta: float = 0.5, config: ExperimentConfig | None = None):
    """The learner by name, believing what the map of `config`'s run believes (default: the
    true head)."""
    if config is None:
        assumed = TRUTH
    else:
        belief = Belief.of(TRUTH.spec, config.morph, config.morph_params, config.seed)
        assumed = belief.assumed()
    return make_learner(name, MapParams(), beta, orient_depth_mm=DEPTH, assumed=assumed)


def test_the_registry_knows_the_six_learners_and_paper_is_the_papers_filter() -> None:
    assert set(LEARNER_NAMES) == {"paper", "polar", "rbf", "nlms", "affine", "geometry"}
    paper = build("paper")
    assert isinstance(paper, AdaptiveFilter)
    config = ExperimentConfig(morph=MorphType.EXPAND_ROTATE, contacts=30, seed=3)
    default = run_experiment(config, TRUTH)
    registered = run_experiment(config, TRUTH, paper)
    assert np.array_equal(default.final_weights, registered.final_weights)


def test_an_unknown_learner_is_refused_naming_the_choices() -> None:
    with pytest.raises(UnknownLearnerError, match=r"'cerebellum'.*paper, polar, rbf, nlms"):
        make_learner("cerebellum", MapParams(), 0.5)


def test_an_unknown_option_is_refused_naming_it() -> None:
    with pytest.raises(UnknownLearnerError, match="fine_per_side"):
        make_learner("polar", MapParams(), 0.5, orient_depth_mm=DEPTH, fine_per_side=3)


def test_the_bayesian_learners_need_the_orient_depth() -> None:
    for name in ("rbf", "polar", "affine"):
        with pytest.raises(ValueError, match="orient_depth_mm"):
            make_learner(name, MapParams(), 0.5)


@pytest.mark.parametrize("name", LEARNER_NAMES)
def test_features_of_many_estimates_are_the_features_of_each(name: str) -> None:
    learner = build(name)
    points = np.array([[40.0, -12.0], [-95.0, 60.0], [0.0, 0.0]])
    whiskers, angles = np.array([0, 7, 19]), np.array([-20.0, 0.0, 15.0])
    many = learner.features(points, whiskers, angles)
    assert many.shape[0] == 3
    biases = learner.bias(many)
    assert biases.shape == (3, 2)
    for i, (point, whisker, angle) in enumerate(zip(points, whiskers, angles, strict=True)):
        one = learner.features(point, int(whisker), float(angle))
        assert np.allclose(one, many[i])
        assert np.allclose(learner.bias(one), biases[i])
    if name != "geometry":
        assert not biases.any(), "weights start at zero"


@pytest.mark.parametrize("name", LEARNER_NAMES)
def test_one_update_reduces_the_orient_error_at_that_spot(name: str) -> None:
    """e = image centre − ball; whatever the rule, a step must move the orient towards the ball."""
    learner = build(name)
    estimate = np.array([95.0, 40.0])
    ball = np.array([118.0, 22.0, 96.0])
    features = learner.features(estimate, WHISKER, ANGLE)
    before = orient_error(estimate + learner.bias(features), DEPTH, ball)
    learner.learn(features, before)
    after = orient_error(estimate + learner.bias(features), DEPTH, ball)
    assert np.linalg.norm(after) < 0.75 * np.linalg.norm(before)


@pytest.mark.parametrize("name", LEARNER_NAMES)
def test_every_learner_reduces_the_map_error_on_morph_3(name: str) -> None:
    for seed in (0, 1):
        config = ExperimentConfig(morph=MorphType.EXPAND_ROTATE, contacts=150, seed=seed)
        result = run_experiment(config, TRUTH, build(name, config=config))
        assert result.final_rms["all"] < 0.9 * result.initial_rms["all"]
        assert result.learner_name == name


@pytest.mark.parametrize("name", LEARNER_NAMES)
def test_state_round_trips_and_learning_continues_identically(name: str, tmp_path: Path) -> None:
    config = ExperimentConfig(morph=MorphType.RANDOM_TRANSLATE, contacts=25, seed=6)
    trained = build(name, config=config)
    run_experiment(config, TRUTH, trained)
    path = tmp_path / f"{name}.json"
    save_state(path, trained.state())
    stored = json.loads(path.read_text())
    assert (stored["learner"], stored["updates"]) == (name, 25)
    restored = build(name, config=config)
    restored.load_state(read_state(path))
    assert np.array_equal(restored.weights, trained.weights)
    features = trained.features(np.array([60.0, -70.0]), WHISKER, ANGLE)
    error = np.array([3.0, -2.0])
    trained.learn(features, error)
    restored.learn(features, error)
    assert np.array_equal(restored.weights, trained.weights), "the whole posterior came back"


@pytest.mark.parametrize("name", LEARNER_NAMES)
def test_a_state_of_another_learner_or_version_is_refused(name: str) -> None:
    learner = build(name)
    other = "rbf" if name != "rbf" else "polar"
    for change, field in (({"learner": other}, "learner"), ({"version": 99}, "version")):
        with pytest.raises(LearnerStateError, match=field):
            learner.load_state({**learner.state(), **change})


def test_nlms_corrects_beta_of_the_error_at_the_spot_whatever_the_fibre_power() -> None:
    learner = build("nlms", beta=0.4)
    assert isinstance(learner, NlmsFilter)
    for point in (np.array([10.0, 5.0]), np.array([175.0, -170.0])):
        learner.reset()
        features = learner.features(point)
        learner.learn(features, np.array([10.0, -5.0]))
        assert learner.bias(features) == pytest.approx([-4.0, 2.0], rel=1e-4)


def test_the_map_miss_of_a_small_error_lands_the_orient_on_the_ball() -> None:
    target = np.array([110.0, -35.0])
    ball = np.array([116.0, -31.0, 98.0])
    error = orient_error(target, DEPTH, ball)
    miss = map_miss(target, error, DEPTH, OrientModel.POINT)
    corrected = orient_error(target + miss, DEPTH, ball)
    assert np.linalg.norm(corrected) < 0.05 * np.linalg.norm(error)
    assert np.linalg.norm(target + miss - ideal_map_point(ball, DEPTH)) < 0.5


def test_the_map_miss_far_off_axis_is_bounded_and_a_ball_behind_teaches_nothing() -> None:
    target = np.array([170.0, 160.0])
    for ball in (np.array([-20.0, -10.0, 90.0]), np.array([150.0, -140.0, 60.0])):
        error = orient_error(target, DEPTH, ball)
        miss = map_miss(target, error, DEPTH, OrientModel.POINT)
        assert miss is not None
        assert np.linalg.norm(miss) <= np.linalg.norm(ideal_map_point(ball, DEPTH) - target) + 1e-9
    behind = orient_error(target, DEPTH, np.array([-60.0, -50.0, 80.0]))
    assert map_miss(target, behind, DEPTH, OrientModel.POINT) is None
    learner = build("rbf")
    learner.learn(learner.features(target), behind)
    assert not learner.weights.any()
    assert learner.updates == 1


def test_scenarios_are_named_and_an_unknown_one_is_refused() -> None:
    assert set(SCENARIO_NAMES) == {
        "morph1",
        "morph2",
        "morph3",
        "morph4",
        "bent",
        "replaced",
        "drift",
        "noise",
        "spread",
    }
    with pytest.raises(UnknownScenarioError, match=r"morph5.*morph1"):
        get_scenario("morph5")
    assert get_scenario("noise").config(10, 0).world.camera_noise_mm > 0.5
    assert get_scenario("morph2").config(10, 0).protocol is TrainingProtocol.RANDOM


def test_replacement_changes_only_that_whisker_at_half_the_run() -> None:
    schedule = get_scenario("replaced").truth_at(TRUTH, 300, seed=4)
    assert schedule is not None
    at = change_contact(300)
    assert schedule(at - 1) is TRUTH
    after = schedule(at)
    moved = np.linalg.norm(after.bends - TRUTH.bends, axis=1)
    assert moved[REPLACED_WHISKER - 1] == pytest.approx(REPLACEMENT_BEND_MM)
    assert np.count_nonzero(moved) == 1
    assert abs(float(after.bends[REPLACED_WHISKER - 1] @ after.rests[REPLACED_WHISKER - 1])) < 1e-9


def test_drift_droops_every_tip_downwards_linearly_to_the_end_value() -> None:
    schedule = get_scenario("drift").truth_at(TRUTH, 101, seed=0)
    assert schedule is not None
    straight = [w for w in range(TRUTH.count) if not TRUTH.bends[w].any()]
    for contact, share in ((0, 0.0), (50, 0.5), (100, 1.0)):
        head = schedule(contact)
        droop = head.bends[straight] - TRUTH.bends[straight]
        assert np.linalg.norm(droop, axis=1) == pytest.approx(DROOP_END_MM * share)
        if share:
            assert (droop[:, 1] > 0).all(), "down is +y in the head frame"


def test_map_error_follows_the_truth_in_force_at_each_contact() -> None:
    """With learning off, only the world moves: the replaced whisker's error jumps at the
    replacement and no other whisker's does; a droop raises the error contact by contact."""
    frozen = make_learner("paper", MapParams(), 0.0)
    result = get_scenario("replaced").run(TRUTH, frozen, 40, seed=1, beta=0.0)
    at = change_contact(40)
    before, after = result.trials[at - 1].whisker_error_mm, result.trials[at].whisker_error_mm
    changed = np.flatnonzero(~np.isclose(before, after))
    assert changed.tolist() == [REPLACED_WHISKER - 1]
    assert all(np.array_equal(t.whisker_error_mm, before) for t in result.trials[:at])
    drift = get_scenario("drift").run(TRUTH, make_learner("paper", MapParams(), 0.0), 40, 1, 0.0)
    series = [t.rms_mm["all"] for t in drift.trials]
    assert series[-1] > series[0]
    assert drift.final_rms["all"] == pytest.approx(series[-1])


@pytest.mark.parametrize("name", ["rbf", "polar", "affine"])
def test_the_blocked_posterior_update_is_the_textbook_recursion(name: str) -> None:
    """The Bayesian learners keep each contact's rank-one change to the covariance aside and fold
    many at once: at any count, folded or not, the posterior is the one-at-a-time recursive least
    squares (with its drift or forgetting), written out here in full."""
    learner = build(name)
    rng = np.random.default_rng(3)
    weights = np.zeros_like(learner.weights)
    covariance = np.diag(learner.prior_var)
    n = learner.n_basis
    for count in range(1, 151):
        features = learner.features(rng.uniform(-150.0, 150.0, 2), WHISKER, ANGLE)
        error = rng.normal(0.0, 6.0, 2)
        phi = features[:n]
        miss = map_miss(features[n:] + phi @ weights, error, learner.depth_mm, learner.orient)
        spread = covariance @ phi
        gain = spread / (phi @ spread + learner.noise_var)
        weights = weights + np.outer(gain, miss)
        covariance = (covariance - np.outer(gain, spread)) / learner.forgetting
        covariance[np.diag_indices(n)] += learner.drift_var
        learner.learn(features, error)
        if count in (1, 40, 64, 100, 150):
            assert np.allclose(learner.weights, weights, rtol=1e-9, atol=1e-9), count
            assert np.allclose(learner.covariance, covariance, rtol=1e-9, atol=1e-9), count
    assert learner.drift_var.any() or learner.forgetting < 1.0, "the drift or forgetting is tried"
