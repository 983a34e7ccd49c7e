"""The world step's vectorised shaft search (issue 16) against the plain geometry it replaces:
every whisker's polyline from WhiskerArray.shaft_polyline and distance_to_polyline."""

from __future__ import annotations

import numpy as np
import pytest

from bellabot.common.heads.drawn import head_truth
from bellabot.common.heads.kinds import HeadKind
from bellabot.common.offline.experiment import TrainingProtocol, placements
from bellabot.common.offline.experiment import WorldParams as PlacementParams
from bellabot.common.science.actuator import BOARD_MAX_V
from bellabot.common.science.geometry import (
    WhiskerArray,
    distance_to_polyline,
    load_array_spec,
)
from bellabot.common.science.whisking import pattern_voltages
from bellabot.services.sim.rig import SimConfig
from bellabot.services.sim.rig_world import (
    SHAFT_SAMPLES,
    Clearance,
    RigWorld,
    RigWorldParams,
    ShaftSamples,
    sensed_params,
)

# The printed head (whisker 8 bent) and two drawn about it (curved, tapered shafts of their own,
# their own sensing): the clearance must hold on heads no part of it was written for.
HEADS = [(HeadKind.DEFAULT, 0), (HeadKind.DRAWN, 3), (HeadKind.DRAWN, 17)]


def _head(kind: HeadKind, seed: int) -> tuple[WhiskerArray, RigWorldParams, np.ndarray | None]:
    """The head's truth, the sim's world with its sensing, and its shafts' tapers."""
    spec, draw = head_truth(kind, load_array_spec(), seed)
    params = SimConfig().world
    if draw is None:
        return WhiskerArray.from_spec(spec), params, None
    return WhiskerArray.from_spec(spec), sensed_params(params, draw.sensing), draw.taper_scales()


def test_the_nearest_shaft_points_are_the_polylines_nearest() -> None:
    truth = WhiskerArray.from_spec(load_array_spec())
    shafts = ShaftSamples(truth)
    rng = np.random.default_rng(7)
    for _ in range(20):
        angles = rng.uniform(-truth.whisk_range_deg, truth.whisk_range_deg, truth.count)
        ball = rng.uniform([-80.0, -80.0, 0.0], [80.0, 80.0, 150.0])
        gaps, closest, fractions = shafts.nearest(angles, ball)
        for whisker in range(truth.count):
            polyline = truth.shaft_polyline(whisker, float(angles[whisker]), SHAFT_SAMPLES)
            distance, point = distance_to_polyline(ball, polyline)
            assert abs(gaps[whisker] - distance) < 1e-9
            np.testing.assert_allclose(closest[whisker], point, atol=1e-9)
            along = truth.shaft_point(
                np.array(whisker), np.array(angles[whisker]), fractions[whisker]
            )
            # The fraction names a point of the shaft within its chord's sag of the nearest.
            assert np.linalg.norm(along - point) < 0.5


@pytest.mark.parametrize(("kind", "seed"), HEADS)
def test_while_the_clearance_holds_no_shaft_is_in_the_ball(kind: HeadKind, seed: int) -> None:
    """Whisk angles and the ball wander (steps of a whisk's and a fast arm's size per 2 ms, the
    whiskers still in every other stretch so that the ball's motion alone closes the gap, and now
    and then a jump); at every step the clearance says holds, the full search finds every shaft
    clear of the ball, and it holds on most steps (else it saves nothing)."""
    truth, _, _ = _head(kind, seed)
    shafts = ShaftSamples(truth)
    clearance = Clearance(shafts.radii_mm)
    radius = 8.0
    rng = np.random.default_rng(11)
    limit = truth.whisk_range_deg
    angles = np.zeros(truth.count)
    tip = truth.true_tip(np.array(0), np.array(0.0))
    ball = tip + np.array([0.0, 0.0, 25.0])
    held = near = 0
    for step in range(4000):
        if (step // 250) % 2:
            angles = np.clip(angles + rng.normal(0.0, 1.0, truth.count), -limit, limit)
        ball = ball + rng.normal(0.0, 0.4, 3)
        if step % 100 == 0:
            ball = tip + rng.uniform(-30.0, 30.0, 3)
        gaps, _, _ = shafts.nearest(angles, ball)
        near += bool(gaps.min() < radius + 5.0)
        if clearance.holds(ball, angles):
            held += 1
            assert np.all(gaps > radius), f"step {step}: a shaft in the ball while clear"
        else:
            clearance.searched(ball, angles, float(gaps.min()) - radius)
    assert held > 2000
    assert near > 200


@pytest.mark.parametrize(("kind", "seed"), HEADS)
def test_the_clearance_is_each_shafts_farthest_point_from_its_whisk_axis(
    kind: HeadKind, seed: int
) -> None:
    truth, _, _ = _head(kind, seed)
    shafts = ShaftSamples(truth)
    for whisker in range(truth.count):
        polyline = truth.shaft_polyline(whisker, 0.0, SHAFT_SAMPLES) - truth.bases[whisker]
        axis = truth.axes[whisker]
        across = polyline - np.outer(polyline @ axis, axis)
        assert abs(shafts.radii_mm[whisker] - np.linalg.norm(across, axis=1).max()) < 1e-9


def _explored(world: RigWorld, truth: WhiskerArray, balls: int, seed: int) -> tuple[list, list]:
    """Each step's Hall counts and every onset of `balls` explores: the whiskers whisk as the
    explore drives them while the head advances on the ball, and press on it for 100 steps once
    one touches it (a pinned shaft pushed on), then a new ball."""
    spots = placements(
        TrainingProtocol.RANDOM,
        balls,
        truth,
        PlacementParams(),
        SimConfig().taps,
        np.random.default_rng(seed),
    )
    counts, onsets = [], []
    step_s = 0.002
    steps = 0
    for spot in spots:
        world.set_head_pose(np.eye(3), np.zeros(3))
        world.place_ball(spot)
        advance, pressing = 0.0, 0
        while advance < 70.0 and pressing < 100:
            world.set_head_pose(np.eye(3), np.array([0.0, 0.0, advance]))
            volts = pattern_voltages(
                steps * step_s, truth.count, 2.0, 20.0, truth.whisk_range_deg, BOARD_MAX_V
            )
            sample, met = world.step(step_s, volts, hv_enabled=True)
            counts.append(sample.hall_counts.copy())
            onsets += [(steps, onset.whisker) for onset in met]
            pressing += bool(pressing or met)
            advance += 60.0 * step_s
            steps += 1
    return counts, onsets


@pytest.mark.parametrize(("kind", "seed"), HEADS)
def test_the_world_skipping_clear_searches_steps_as_the_one_searching_every_step(
    monkeypatch: pytest.MonkeyPatch, kind: HeadKind, seed: int
) -> None:
    """Same seed, same explores: the world that skips the shaft search while the clearance holds
    reads the same Hall counts and meets the same whiskers at the same steps as one that
    searches every step."""
    truth, params, tapers = _head(kind, seed)
    skipping = _explored(RigWorld(truth, params, 5, tapers), truth, balls=12, seed=6)
    monkeypatch.setattr(Clearance, "holds", lambda self, ball, angles: False)
    searching = _explored(RigWorld(truth, params, 5, tapers), truth, balls=12, seed=6)
    assert len(skipping[1]) >= 8
    assert skipping[1] == searching[1]
    assert len(skipping[0]) == len(searching[0])
    for ours, theirs in zip(skipping[0], searching[0], strict=True):
        np.testing.assert_array_equal(ours, theirs)
