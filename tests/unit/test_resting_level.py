"""The Hall resting level the detector measures deflections from (common/science/contact.py)."""

from __future__ import annotations

import numpy as np
import pytest

from bellabot.common.science.contact import DetectorParams, RestingLevel, magnitude

PARAMS = DetectorParams(min_counts=300.0, margin=2.0, follow_samples=1000)


def resting(seed: int) -> tuple[RestingLevel, np.random.Generator]:
    rng = np.random.default_rng(seed)
    offsets = rng.integers(-400, 400, (20, 2))
    baseline = offsets + rng.integers(-20, 21, (500, 20, 2))
    return RestingLevel(baseline.astype(np.int16), PARAMS), rng


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_quiet_whiskers_levels_move_toward_the_frame_and_a_deflected_ones_stays(
    seed: int,
) -> None:
    level, rng = resting(seed)
    frame = np.round(level.level).astype(np.int16) + rng.integers(-30, 31, (20, 2)).astype(np.int16)
    pressed = int(rng.integers(20))
    frame[pressed] += np.int16(3000)
    before = level.level.copy()
    deflection = level.deflection(frame)
    assert deflection.dtype == np.float64
    np.testing.assert_array_equal(deflection, frame.astype(float) - before)
    level.follow(deflection, magnitude(deflection))
    quiet = np.arange(20) != pressed
    step = deflection[quiet] / PARAMS.follow_samples
    np.testing.assert_array_equal(level.level[quiet], before[quiet] + step)
    np.testing.assert_array_equal(level.level[pressed], before[pressed])


def test_a_drift_is_followed_while_a_held_press_never_moves_its_level() -> None:
    level, _ = resting(3)
    start = level.level.copy()
    drift = np.zeros((20, 2))
    drift[:, 0] = 40.0  # counts the board's warming adds, whisker by whisker
    for _ in range(5000):
        frame = np.round(start + drift).astype(np.int16)
        frame[7] = np.round(start[7] + 4000).astype(np.int16)
        deflection = level.deflection(frame)
        level.follow(deflection, magnitude(deflection))
    others = np.arange(20) != 7
    assert np.abs(level.level[others] - (start[others] + drift[others])).max() < 1.0
    np.testing.assert_array_equal(level.level[7], start[7])
