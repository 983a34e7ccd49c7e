"""Issue 16, the offline loop made fast without changing a figure: the map evaluated for many
contacts in one go (the same trials as contact by contact), each ball placed once, the orient
and its Jacobian in closed form (the same numbers as the rotation matrices), the coarse code
separable (the same code as its definition), and the bench's per-learner rates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bellabot.bench import offline as offline_bench
from bellabot.common.offline import experiment
from bellabot.common.offline.experiment import ExperimentConfig, run_experiment
from bellabot.common.offline.recorder import RunRecorder
from bellabot.common.offline.scenarios import get_scenario
from bellabot.common.science.belief import Belief
from bellabot.common.science.cycle import CalibrationCycle
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.learners import LEARNER_NAMES, make_learner
from bellabot.common.science.learners.base import Learner
from bellabot.common.science.orient import orient_pose, target_in_world
from bellabot.common.science.pointing import (
    OrientModel,
    map_miss,
    orient_error,
    pointing_rotation,
)
from bellabot.common.science.sensory_map import CoarseCoder, MapParams
from bellabot.common.science.transforms import quat_to_matrix
from bellabot.common.science.world import World

TRUTH = WhiskerArray.from_spec(load_array_spec())
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
# More contacts than the recorder evaluates at once, so that a run spans several evaluations.
CONTACTS = 300


def _learner(name: str, belief: Belief) -> Learner:
    return make_learner(
        name, MapParams(), 0.5, orient_depth_mm=belief.depth_mm, assumed=belief.assumed()
    )


@pytest.mark.parametrize("name", ["paper", "geometry", "rbf"])
def test_deferred_records_are_the_trials_recorded_contact_by_contact(name: str) -> None:
    """Two recorders follow one learner, one evaluating at every contact, the other deferring:
    every trial, rest estimate and weight is the same number, across a change of head."""
    config = ExperimentConfig(contacts=CONTACTS, seed=2)
    belief = Belief.of(TRUTH.spec, config.morph, config.morph_params, config.seed)
    learner = _learner(name, belief)
    cycle = CalibrationCycle(belief, learner)
    now, later = (
        RunRecorder(config, TRUTH, belief, learner),
        RunRecorder(config, TRUTH, belief, learner),
    )
    replaced = get_scenario("replaced").truth_at(TRUTH, CONTACTS, 2)
    assert replaced is not None
    rng = np.random.default_rng(5)
    for index in range(CONTACTS):
        if index == CONTACTS // 2:
            for recorder in (now, later):
                recorder.retarget(replaced(CONTACTS - 1))
        whisker, angle = int(rng.integers(TRUTH.count)), float(rng.uniform(-12.0, 12.0))
        proposal = cycle.propose(whisker, angle)
        error = rng.normal(0.0, 4.0, 2)
        cycle.learn(proposal, error)
        now.record(whisker + 1, True, error)
        later.defer_record(whisker + 1, True, error)
    ours, theirs = later.result(1.0), now.result(1.0)
    assert len(ours.trials) == len(theirs.trials) == CONTACTS
    for deferred, immediate in zip(ours.trials, theirs.trials, strict=True):
        assert deferred.rms_mm == immediate.rms_mm
        assert np.array_equal(deferred.whisker_error_mm, immediate.whisker_error_mm)
        assert deferred.error_mm == immediate.error_mm
    assert np.array_equal(ours.rest_estimates, theirs.rest_estimates)
    assert np.array_equal(ours.weights_history, theirs.weights_history)
    assert ours.final_rms == theirs.final_rms


def test_a_run_evaluates_the_map_in_batches_not_per_contact() -> None:
    """The recorder's evaluation of the map (the learner's bias at 20 whiskers × 5 angles)
    happened after every contact; now a run of 300 makes a few batched evaluations."""
    config = ExperimentConfig(contacts=CONTACTS, seed=0)
    belief = Belief.of(TRUTH.spec, config.morph, config.morph_params, config.seed)
    learner = _learner("paper", belief)
    evaluation_points = TRUTH.count * config.world.eval_angles
    calls = {"many": 0}
    for method in ("bias", "bias_with"):
        original = getattr(learner, method, None)
        if original is None:
            continue

        def counted(features: np.ndarray, *rest: np.ndarray, _original=original) -> np.ndarray:
            if features.ndim == 2 and len(features) == evaluation_points:
                calls["many"] += 1
            return _original(features, *rest)

        setattr(learner, method, counted)
    result = run_experiment(config, TRUTH, learner)
    assert len(result.trials) == CONTACTS
    assert calls["many"] <= 5, f"{calls['many']} evaluations of the map for {CONTACTS} contacts"


def test_a_changing_head_places_each_ball_once() -> None:
    """With a head that droops at every contact, each contact's ball was placed anew for every
    contact still to come (n²/2 placements); now once per contact (and once for the start)."""
    placed = {"balls": 0}
    original = experiment._balls

    def counting(head: WhiskerArray, world: World, spots: list) -> np.ndarray:
        placed["balls"] += len(spots)
        return original(head, world, spots)

    experiment._balls = counting
    try:
        get_scenario("drift").run(TRUTH, make_learner("paper", MapParams(), 0.5), 200, 1, 0.5)
    finally:
        experiment._balls = original
    assert placed["balls"] <= 2 * 200, f"{placed['balls']} balls placed for 200 contacts"


@pytest.mark.parametrize("name", LEARNER_NAMES)
def test_bias_with_a_stack_of_weights_is_the_bias_under_each(name: str) -> None:
    belief = Belief.of(TRUTH.spec, None)
    learner = _learner(name, belief)
    twin = _learner(name, belief)
    rng = np.random.default_rng(1)
    index = rng.integers(TRUTH.count, size=30)
    angles = rng.uniform(-12.0, 12.0, 30)
    estimates = belief.assumed().assumed_tip(index, angles)[:, :2]
    features = learner.features(estimates, index, angles)
    stack = rng.normal(0.0, 2.0, (4, *learner.weights.shape))
    many = learner.bias_with(features, stack)
    assert many.shape == (4, 30, 2)
    for weights, biases in zip(stack, many, strict=True):
        twin.weights = weights.copy()
        np.testing.assert_allclose(biases, twin.bias(features), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(
            learner.bias_with(features[3], weights), twin.bias(features[3]), rtol=1e-12, atol=1e-12
        )
    assert not learner.weights.any(), "bias_with must leave the learner's own weights alone"


def _cell_masses(coder: CoarseCoder, xy: np.ndarray) -> np.ndarray:
    """The coarse code by its definition: the Gaussian's mass in each cell, unit length."""
    width = coder.sigma_mm * math.sqrt(2.0)
    masses = np.array(
        [
            (math.erf((y1 - xy[1]) / width) - math.erf((y0 - xy[1]) / width))
            * (math.erf((x1 - xy[0]) / width) - math.erf((x0 - xy[0]) / width))
            for y0, y1 in zip(coder.y_edges[:-1], coder.y_edges[1:], strict=True)
            for x0, x1 in zip(coder.x_edges[:-1], coder.x_edges[1:], strict=True)
        ]
    )
    return masses / np.linalg.norm(masses)


@pytest.mark.parametrize("grid", [1, 8, 64])
def test_the_separable_code_is_the_normalised_cell_masses(grid: int) -> None:
    coder = CoarseCoder.uniform(MapParams(grid=grid))
    for xy in np.random.default_rng(grid).uniform(-250.0, 250.0, (40, 2)):
        np.testing.assert_allclose(coder.encode(xy), _cell_masses(coder, xy), atol=1e-14)
    for nowhere in ([1e5, 0.0], [np.nan, 0.0]):
        code = coder.encode(np.array(nowhere))
        assert code.shape == (grid * grid,) and not code.any()


def _observed_by_rotation(world: World, target: np.ndarray, depth: float, ball: np.ndarray):
    """World.observe as it was written: the recoiled camera turned by orient_pose, through its
    quaternion, towards (target, D) of the contact's head frame."""
    recoiled = np.array([0.0, 0.0, -world.recoil_mm])
    if world.orient is OrientModel.TRANSLATE:
        position = recoiled + np.array([target[0], target[1], 0.0])
        rotation, measured_at = np.eye(3), depth + world.recoil_mm
    else:
        aim = target_in_world(np.zeros(3), IDENTITY, target, depth)
        position, quat, measured_at = orient_pose(recoiled, IDENTITY, aim)
        rotation = quat_to_matrix(quat)
    in_camera = rotation.T @ (ball - position)
    if not world.view.sees(in_camera):
        return None
    return -measured_at * in_camera[:2] / in_camera[2]


@pytest.mark.parametrize("orient", list(OrientModel))
def test_the_closed_form_orient_sees_what_the_rotation_matrices_see(orient: OrientModel) -> None:
    world = World(orient=orient)
    rng = np.random.default_rng(7)
    seen = 0
    for _ in range(400):
        target = rng.uniform(-250.0, 250.0, 2) if rng.random() > 0.05 else np.zeros(2)
        ball = np.append(rng.uniform(-200.0, 200.0, 2), rng.uniform(20.0, 400.0))
        depth = float(rng.uniform(100.0, 400.0))
        expected = _observed_by_rotation(world, target, depth, ball)
        observed = world.observe(target, depth, ball)
        assert (observed is None) == (expected is None)
        if expected is not None:
            seen += 1
            np.testing.assert_allclose(observed, expected, rtol=1e-9, atol=1e-9)
    assert 50 < seen < 400, "both seen and unseen balls must be exercised"


def _miss_by_rotation(target: np.ndarray, error: np.ndarray, depth: float) -> np.ndarray | None:
    """map_miss as it was written, with the pointing rotation matrices."""
    ray = pointing_rotation(target, depth) @ np.array([-error[0], -error[1], depth])
    if ray[2] <= 0.0:
        return None
    onto_ray = depth * ray[:2] / ray[2] - target
    jacobian = np.empty((2, 2))
    for axis in range(2):
        nudged = target.copy()
        nudged[axis] += 0.5
        jacobian[:, axis] = (orient_error(nudged, depth, ray) - error) / 0.5
    linear = -np.linalg.lstsq(jacobian, error, rcond=None)[0]
    limit, length = float(np.linalg.norm(onto_ray)), float(np.linalg.norm(linear))
    return linear if length <= limit else linear * (limit / length)


def test_the_closed_form_map_miss_is_the_rotation_matrices_miss() -> None:
    rng = np.random.default_rng(3)
    behind = 0
    for _ in range(400):
        target = rng.uniform(-250.0, 250.0, 2) if rng.random() > 0.05 else np.zeros(2)
        error = rng.normal(0.0, 40.0, 2) if rng.random() > 0.1 else rng.normal(0.0, 900.0, 2)
        depth = float(rng.uniform(100.0, 400.0))
        expected = _miss_by_rotation(target, error, depth)
        miss = map_miss(target, error, depth, OrientModel.POINT)
        assert (miss is None) == (expected is None)
        if expected is None:
            behind += 1
        else:
            np.testing.assert_allclose(miss, expected, rtol=1e-8, atol=1e-9)
    assert behind < 400


def test_the_bench_reports_each_learner_median_with_its_repeats(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rates = iter([3.0, 1.0, 2.0, 9.0, 7.0, 8.0])
    monkeypatch.setattr(offline_bench, "learner_rate", lambda *_: next(rates))
    section = offline_bench.measure_by_learner(quick=True)
    assert section["offline_contacts_per_second_by_learner"] == {"paper": 2.0, "geometry": 8.0}
    detail = section["offline_by_learner_detail"]
    assert detail["rates"]["paper"] == {
        "median": 2.0,
        "min": 1.0,
        "max": 3.0,
        "repeats": [3.0, 1.0, 2.0],
    }
    assert detail["met"] == {"paper": False, "geometry": False}


@pytest.mark.parametrize("name", ["paper", "geometry"])
def test_a_learner_rate_is_a_real_run(name: str) -> None:
    rate = offline_bench.learner_rate(name, 30, 0, TRUTH)
    assert math.isfinite(rate) and rate > 0
