"""Geometry file validation, tips and shafts, morphs, the map code and the orient model."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from bellabot.common.config import ConfigError, validate
from bellabot.common.science.geometry import (
    DEFAULT_ARRAY_FILE,
    WhiskerArray,
    WhiskerArraySpec,
    ball_contact,
    load_array_spec,
)
from bellabot.common.science.morph import MorphParams, MorphType, morphed_bases
from bellabot.common.science.pointing import OrientModel, ideal_map_point, orient_error
from bellabot.common.science.sensory_map import CoarseCoder, MapParams, gaussian_raster


@pytest.fixture(scope="module")
def raw() -> dict:
    return tomllib.loads(DEFAULT_ARRAY_FILE.read_text())


@pytest.fixture(scope="module")
def truth() -> WhiskerArray:
    return WhiskerArray.from_spec(load_array_spec())


def test_default_rig_is_the_papers_head(truth: WhiskerArray) -> None:
    assert truth.count == 20
    assert truth.inner[:8].all() and not truth.inner[8:].any()
    assert np.allclose(truth.lengths, 110.0)
    bent = [w.id for w in truth.spec.whiskers if w.bend_mm > 0]
    assert bent == [8]
    inner_radius = np.hypot(*truth.bases[:8, :2].T)
    outer_radius = np.hypot(*truth.bases[8:, :2].T)
    assert inner_radius.max() < outer_radius.min()


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d.update(whisker_count=19), "whiskers"),
        (lambda d: d["whiskers"][3].update(id=3), "duplicate id 3"),
        (lambda d: d["whiskers"][5].update(length_mm=0), "whiskers.5.length_mm"),
        (lambda d: d["whiskers"][2].update(rest_direction=[0, 0, 0]), "whiskers.2.rest_direction"),
        (lambda d: d["whiskers"][1].update(whisk_axis=[0, 0, 1]), "whiskers.1"),
        (lambda d: d.update(orient_depth_mm=-1), "orient_depth_mm"),
        (lambda d: d["whiskers"][0].update(colour="red"), "whiskers.0.colour"),
    ],
)
def test_bad_geometry_gives_one_line_naming_the_field(raw: dict, mutate, field: str) -> None:
    data = {**raw, "whiskers": [dict(w) for w in raw["whiskers"]]}
    mutate(data)
    with pytest.raises(ConfigError) as excinfo:
        validate(WhiskerArraySpec, data, "array.toml")
    message = str(excinfo.value)
    assert "\n" not in message
    assert message.startswith("array.toml: ")
    assert field in message


def test_assumed_tip_is_rigid_straight_and_whisks_about_its_axis(truth: WhiskerArray) -> None:
    index = np.arange(truth.count)
    rest = truth.assumed_tip(index, np.zeros(truth.count))
    assert np.allclose(rest, truth.bases + 110.0 * truth.rests)
    swept = truth.assumed_tip(index, np.full(truth.count, 20.0))
    assert np.allclose(np.linalg.norm(swept - truth.bases, axis=1), 110.0)
    turned = np.degrees(np.arccos(np.sum((swept - truth.bases) * truth.rests, axis=1) / 110.0))
    assert np.allclose(turned, 20.0)
    along_axis = np.sum((swept - rest) * truth.axes, axis=1)
    assert np.allclose(along_axis, 0.0, atol=1e-9)


def test_true_shaft_differs_only_for_the_bent_whisker(truth: WhiskerArray) -> None:
    index = np.arange(truth.count)
    angles = np.full(truth.count, -7.0)
    offset = np.linalg.norm(
        truth.true_tip(index, angles) - truth.assumed_tip(index, angles), axis=1
    )
    assert offset[7] == pytest.approx(truth.spec.whiskers[7].bend_mm)
    assert np.allclose(np.delete(offset, 7), 0.0)


def test_ball_contact_on_the_real_shaft(truth: WhiskerArray) -> None:
    straight = truth.shaft_point(np.array(2), np.array(5.0), 0.6)
    beside = straight + truth.axes[2] * 4.0
    assert ball_contact(truth, 2, beside, 5.0, 5.0) == pytest.approx(straight, abs=1e-6)
    assert ball_contact(truth, 2, straight + truth.axes[2] * 8.0, 5.0, 5.0) is None
    bent = truth.shaft_point(np.array(7), np.array(5.0), 0.9)
    straight_tip_side = truth.bases[7] + 0.9 * 110.0 * truth.rests[7]
    found = ball_contact(truth, 7, bent, 1.0, 5.0)
    assert found is not None and np.linalg.norm(found - bent) < 1.0
    assert ball_contact(truth, 7, straight_tip_side, 1.0, 5.0) is None


def test_morph_types_distort_bases_as_the_paper_defines(truth: WhiskerArray) -> None:
    params = MorphParams()
    rng = np.random.default_rng(3)
    radius = np.hypot(truth.bases[:, 0], truth.bases[:, 1])
    angle = np.arctan2(truth.bases[:, 1], truth.bases[:, 0])
    expanded = morphed_bases(truth, MorphType.EXPAND, params, rng)
    assert np.allclose(np.hypot(expanded[:, 0], expanded[:, 1]) - radius, 30.0)
    rotated = morphed_bases(truth, MorphType.ROTATE, params, rng)
    turned = np.angle(np.exp(1j * (np.arctan2(rotated[:, 1], rotated[:, 0]) - angle)))
    assert np.allclose(turned, np.pi / 4)
    both = morphed_bases(truth, MorphType.EXPAND_ROTATE, params, rng)
    assert np.allclose(np.hypot(both[:, 0], both[:, 1]) - radius, 30.0)
    jittered = morphed_bases(truth, MorphType.RANDOM_TRANSLATE, params, np.random.default_rng(5))
    shift = jittered - truth.bases
    assert np.allclose(np.linalg.norm(shift, axis=1), 20.0)
    assert np.std(np.arctan2(shift[:, 1], shift[:, 0])) > 1.0
    again = morphed_bases(truth, MorphType.RANDOM_TRANSLATE, params, np.random.default_rng(5))
    assert np.array_equal(jittered, again)
    for bases in (expanded, rotated, both, jittered):
        assert np.array_equal(bases[:, 2], truth.bases[:, 2])


def test_coarse_code_is_normalised_and_local() -> None:
    params = MapParams()
    coder = CoarseCoder.uniform(params)
    assert coder.n_fibres == 64
    point = np.array([37.0, -81.0])
    p = coder.encode(point)
    assert np.linalg.norm(p) == pytest.approx(1.0)
    assert (p >= 0).all()
    strongest = coder.cell_centres()[int(np.argmax(p))]
    cell = 2 * params.extent_mm / params.grid
    assert np.all(np.abs(strongest - point) <= cell / 2)
    assert not coder.encode(np.array([5000.0, 0.0])).any()
    raster = gaussian_raster(params, point)
    axis = np.linspace(-params.extent_mm, params.extent_mm, params.raster)
    row, col = np.unravel_index(np.argmax(raster), raster.shape)
    assert abs(axis[col] - point[0]) <= axis[1] - axis[0]
    assert abs(axis[row] - point[1]) <= axis[1] - axis[0]


@pytest.mark.parametrize("model", list(OrientModel))
def test_orient_at_the_ideal_point_centres_the_ball(model: OrientModel) -> None:
    ball = np.array([60.0, -25.0, 70.0])
    ideal = ideal_map_point(ball, 100.0, model)
    assert np.allclose(orient_error(ideal, 100.0, ball, model), 0.0, atol=1e-9)
    aimed_right = orient_error(ideal + np.array([8.0, 0.0]), 100.0, ball, model)
    assert aimed_right[0] > 0, "aiming right of the ball must leave it left of centre: e_x > 0"
    assert abs(aimed_right[1]) < abs(aimed_right[0])


def test_pointing_target_depends_on_contact_depth() -> None:
    near = ideal_map_point(np.array([50.0, 0.0, 50.0]), 100.0)
    far = ideal_map_point(np.array([50.0, 0.0, 100.0]), 100.0)
    assert near[0] == pytest.approx(100.0)
    assert far[0] == pytest.approx(50.0)
